#!/usr/bin/env bash
# Phase 17's ablation: was it the mirrored half? The same step as phase 17 from the same start
# (phase 16's average), with 8 more plain variants (K = 89..96) in place of the 8 mirrored ones,
# averaged the same way; then paired against phase 17's average and phase 16's on every split.
# A diagnosis only: whatever it shows, models/default stays phase 17's average (the rule that
# kept that was set before phase 17 ran; this run decides nothing).
# Usage: crates/vln-train/scripts/phase17-ablation.sh PHASE16_AVERAGE [RUNS]
#   PHASE16_AVERAGE: phase 16's average (train-default.sh's OUT before phase 17, or
#   models/default at commit 97f42a5)
set -euo pipefail
cd "$(dirname "$0")/../../.."
START=${1:?usage: phase17-ablation.sh PHASE16_AVERAGE [RUNS]}
RUNS=${2:-.cache/runs}
BENCH=${VLN_BENCHMARK_DIR:-.cache}/benchmark
cargo build --release -p vln-train -p vln-client >/dev/null
names=()
for k in $(seq 81 96); do
  [ -f "$BENCH/R2R_train_relayout$k.json" ] ||
    target/release/vln-client benchmark relayout --variant "$k" --paths 10000 --out "$BENCH" >&2
  names+=("train_relayout$k")
done
FILES=$(IFS=,; echo "${names[*]}")
target/release/vln-train train --run-dir "$RUNS/p17plain" --out "$RUNS/p17plain/model-out" \
  --seed 0 --name grvln-bert-default --no-progress --log-every 100 --resume "$START" \
  --fresh-optimizer --train-files "train,$FILES" --aug-ratio 1.0 --selection-split val_relayout \
  --threads 2 --iterations 3500 --batch-size 16 --lr 1e-4 --warmup 50 --schedule cosine \
  --eval-every 500 --feature-dropout 0.4 --il-feedback mixed
target/release/vln-train average --model "$START" --model "$RUNS/p17plain/model-out" \
  --model "$RUNS/p17plain/last" --out "$RUNS/p17plain-average"
for split in val_relayout8 val_relayout7 val_mirror val_seen val_unseen; do
  target/release/vln-train compare --threads 2 --model "$RUNS/p17plain-average" \
    --against models/default --split "$split"
  target/release/vln-train compare --threads 2 --model "$RUNS/p17plain-average" \
    --against "$START" --split "$split"
done
