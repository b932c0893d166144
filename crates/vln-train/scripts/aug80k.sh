#!/usr/bin/env bash
# Lays the 80,000 augmented paths that the default model's phases 7-8 and the full-world
# ablations train on (R2R_train_aug80k.json beside the standard splits), once.
# Usage (from the repository root): crates/vln-train/scripts/aug80k.sh SCRATCH_DIR
set -euo pipefail
exec "$(dirname "$0")/aug-paths.sh" "$1" 80000 train_aug80k
