#!/usr/bin/env bash
# Lays the 80,000 augmented paths that the default model's phases 7-8 and the full-world
# ablations train on (R2R_train_aug80k.json beside the standard splits), once: the generator's
# --aug-paths 80000 in a scratch world, its R2R_train_aug.json copied into the benchmark folder.
# Usage (from the repository root): crates/vln-train/scripts/aug80k.sh SCRATCH_DIR
set -euo pipefail
SCRATCH=$1
mkdir -p "$(dirname "$SCRATCH")"
BENCH=${VLN_BENCHMARK_DIR:-.cache}/benchmark
if [ ! -f "$BENCH/R2R_train_aug80k.json" ]; then
  cargo build --release -p vln-client >/dev/null
  target/release/vln-client benchmark generate --aug-paths 80000 --out "$SCRATCH" >&2
  cp "$SCRATCH/R2R_train_aug.json" "$BENCH/R2R_train_aug80k.json"
  rm -rf "$SCRATCH"
fi
