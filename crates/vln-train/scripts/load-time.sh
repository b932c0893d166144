#!/usr/bin/env bash
# Wall time of the trainer's data load: seconds from start to its `model:` line (the episodes
# tokenized and mapped), then the run is stopped.
# Usage: crates/vln-train/scripts/load-time.sh BIN TRAIN_FILES
#   e.g. load-time.sh target/release/vln-train train,train_relayout9,train_relayout10
set -euo pipefail
BIN=$1
FILES=$2
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
mkfifo "$TMP/log"
start=$(date +%s.%N)
"$BIN" train --run-dir "$TMP/run" --out "$TMP/out" --train-files "$FILES" --aug-ratio 1.0 \
  --iterations 1 --batch-size 2 --eval-every 0 --no-progress >"$TMP/log" 2>&1 &
pid=$!
while IFS= read -r line; do
  case "$line" in model:*)
    python3 -c "print(f'{$(date +%s.%N) - $start:.1f} s to load')"
    break ;;
  esac
done <"$TMP/log"
kill "$pid" 2>/dev/null || true
wait "$pid" 2>/dev/null || true
