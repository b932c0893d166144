#!/usr/bin/env bash
# The seed's ablation tables on the FULL benchmark world (90 scans, D = 2048; 900 val_seen and
# 900 val_unseen episodes) at the default model's shape (hidden 192, 4 layers, 6 heads), every
# run from the same random start (seed 0) on the same episodes in the same order (train +
# the 80k augmented paths, half and half), for the same number of episodes:
#   Table 4: insKV (the default) against non-insKV (--language-update), with wall time;
#   Table 5: state update gru / direct / none (the history-dependent columns);
#   Table 6: IL / RL / IL+RL (PPO);
#   and the two-stream backbone at about the single-stream's cost per episode.
# The base run (insKV, gru, IL, single-stream) is each table's reference row.
# Usage: crates/vln-train/scripts/ablations-full.sh [RUN...]   (default: all runs)
# with RUN among base noninskv direct none rl il-rl two-stream. Two runs go side by side, one
# thread each (ABLATION_JOBS), so every run sees the same kind of machine: the wall times of a
# table are comparable only between runs of one invocation on an otherwise idle machine.
# Results: .cache/ablations-full/<run>/ and the table printed at the end (vln-train table).
set -euo pipefail
cd "$(dirname "$0")/../../.."
BIN=target/release/vln-train
cargo build --release -p vln-train >/dev/null
OUT=${ABLATION_OUT:-.cache/ablations-full}
ITER=${ABLATION_ITERATIONS:-600}
JOBS=${ABLATION_JOBS:-2}
crates/vln-train/scripts/aug80k.sh "$OUT/aug80k-world"
COMMON=(--threads 1 --seed 0 --iterations "$ITER" --batch-size 16 --lr 5e-4 --warmup 50
  --schedule cosine --eval-every 200 --feature-dropout 0.3 --il-feedback mixed
  --train-files train,train_aug80k --aug-ratio 0.5 --no-progress --log-every 50
  --hidden-size 192 --heads 6 --intermediate-size 768)
SINGLE=(--layers 4)
# Two-stream near the single-stream's cost: 2 language layers (once per episode) and 3
# cross-modal layers (each step; on the small world 2 cross layers cost about 1.25x 2
# single-stream layers). The table's s / 1000 episodes column gives the measured cost.
TWO=(--architecture two-stream --layers 2 --cross-layers 3)
flags() {
  case $1 in
    base) echo "${SINGLE[*]}" ;;
    noninskv) echo "${SINGLE[*]} --language-update" ;;
    direct) echo "${SINGLE[*]} --state-update direct" ;;
    none) echo "${SINGLE[*]} --state-update none" ;;
    rl) echo "${SINGLE[*]} --mode rl" ;;
    il-rl) echo "${SINGLE[*]} --mode il+rl" ;;
    two-stream) echo "${TWO[*]}" ;;
    *) echo "unknown run $1 (base noninskv direct none rl il-rl two-stream)" >&2; return 2 ;;
  esac
}
runs=("$@"); [ ${#runs[@]} -eq 0 ] && runs=(noninskv base direct none rl il-rl two-stream)
mkdir -p "$OUT"
for r in "${runs[@]}"; do flags "$r" >/dev/null; done
for r in "${runs[@]}"; do
  while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n || true; done
  # shellcheck disable=SC2046
  echo "== $r: $BIN train $(flags "$r") ${COMMON[*]}" >&2
  # shellcheck disable=SC2046
  "$BIN" train --out "$OUT/$r/model" --run-dir "$OUT/$r" "${COMMON[@]}" $(flags "$r") \
    > "$OUT/$r.log" 2>&1 &
done
wait
"$BIN" table "${runs[@]/#/$OUT/}"
