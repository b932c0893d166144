#!/usr/bin/env bash
# Lays an augmented training file beside the standard splits, once: the generator's
# --aug-paths PATHS in a scratch world, its R2R_train_aug.json copied into the benchmark folder
# as R2R_<NAME>.json (trained on with --train-files train,<NAME>). The generator stops early
# when the 60 training houses run out of distinct paths (240000 asked gives 231180).
# Usage (from the repository root): crates/vln-train/scripts/aug-paths.sh SCRATCH_DIR PATHS NAME
set -euo pipefail
SCRATCH=$1
PATHS=$2
NAME=$3
mkdir -p "$(dirname "$SCRATCH")"
BENCH=${VLN_BENCHMARK_DIR:-.cache}/benchmark
if [ ! -f "$BENCH/R2R_$NAME.json" ]; then
  cargo build --release -p vln-client >/dev/null
  target/release/vln-client benchmark generate --aug-paths "$PATHS" --out "$SCRATCH" >&2
  cp "$SCRATCH/R2R_train_aug.json" "$BENCH/R2R_$NAME.json"
  rm -rf "$SCRATCH"
fi
