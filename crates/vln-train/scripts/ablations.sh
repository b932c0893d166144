#!/usr/bin/env bash
# The paper's ablations on the small benchmark world (6 scans, D = 64) with a small model, so
# that the whole set runs on a laptop CPU. Usage: crates/vln-train/scripts/ablations.sh [GROUP...]
# with GROUP among state, training, init, inskv, architecture (default: state, training, init).
# Results: .cache/ablations/<run>/, and a Markdown table printed at the end (vln-train table).
# ABLATION_ARCHITECTURE=two-stream runs the state and training groups on the two-stream
# (PREVALENT) backbone (ABLATION_CROSS_LAYERS cross-modal layers, default 2); the
# architecture group trains both backbones at the same settings on the same episodes.
set -euo pipefail
cd "$(dirname "$0")/../../.."
BIN=target/release/vln-train
cargo build --release -p vln-train >/dev/null
OUT=.cache/ablations
ITER=${ABLATION_ITERATIONS:-300}
SEED=${ABLATION_SEED:-0}
MINILM=${VLN_MINILM_DIR:-.cache/all-MiniLM-L6-v2}
COMMON=(--small --iterations "$ITER" --batch-size 16 --warmup 20 --eval-every 50
        --seed "$SEED" --no-progress --log-every 25)
LR=(--lr 1e-3)
# The init group also runs at 1e-4 (a pre-trained stream loses what it knows at 1e-3).
INIT_LRS=${ABLATION_INIT_LRS:-"1e-3 1e-4"}
ARCH=${ABLATION_ARCHITECTURE:-single-stream}
CROSS=${ABLATION_CROSS_LAYERS:-2}
SMALL_SHAPE=(--hidden-size 64 --layers 2 --heads 2 --intermediate-size 128)
SMALL_MODEL=("${SMALL_SHAPE[@]}" --architecture "$ARCH" --cross-layers "$CROSS")
TAG=""; [ "$ARCH" = single-stream ] || TAG="-$ARCH"
# The MiniLM shape (hidden 384, 6 layers, 12 heads), for init vs scratch at equal size.
MINILM_SHAPE=(--hidden-size 384 --layers 6 --heads 12 --intermediate-size 1536)
groups=("$@"); [ ${#groups[@]} -eq 0 ] && groups=(state training init)
runs=()
train() { # name, flags...
  local name=$1; shift
  echo "== $name: $BIN train $* ${COMMON[*]}" >&2
  "$BIN" train --out "$OUT/$name/model" --run-dir "$OUT/$name" "${COMMON[@]}" "$@" \
    > "$OUT/$name.log" 2>&1
  runs+=("$OUT/$name")
}
mkdir -p "$OUT"
for g in "${groups[@]}"; do
  case $g in
    state)
      for s in gru direct none; do
        train "state-$s$TAG" "${LR[@]}" "${SMALL_MODEL[@]}" --state-update "$s"
      done ;;
    training)
      for m in il rl il+rl; do train "mode-${m/+/-}$TAG" "${LR[@]}" "${SMALL_MODEL[@]}" --mode "$m"; done ;;
    inskv)
      # Table 4: the instruction as cached keys/values only, against the language rows updated
      # in every layer at every step (same start, same episodes); wall time in each run's log.
      train inskv "${LR[@]}" "${SMALL_MODEL[@]}"
      train noninskv "${LR[@]}" "${SMALL_MODEL[@]}" --language-update ;;
    architecture)
      train arch-single-stream "${LR[@]}" "${SMALL_SHAPE[@]}" --architecture single-stream
      train arch-two-stream "${LR[@]}" "${SMALL_SHAPE[@]}" --architecture two-stream \
        --cross-layers "$CROSS" ;;
    init)
      for lr in $INIT_LRS; do
        suffix=""; [ "$lr" = 1e-3 ] || suffix="-lr$lr"
        for f in 1.0 0.1; do
          train "init-minilm-$f$suffix" --lr "$lr" --init-language "$MINILM" --train-fraction "$f"
          train "scratch-minilm-shape-$f$suffix" --lr "$lr" "${MINILM_SHAPE[@]}" --train-fraction "$f"
        done
      done ;;
    *) echo "unknown group $g (state, training, init, inskv, architecture)" >&2; exit 2 ;;
  esac
done
"$BIN" table "${runs[@]}"
