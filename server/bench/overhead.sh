#!/usr/bin/env bash
# The service's own overhead: gRPC through a real vln-server against the server's model adapter
# in-process, observations by value and by reference, in interleaved rounds:
#
#   server/bench/overhead.sh [MODEL_DIR] [ROUNDS] [SECONDS]
#
# Each round runs, one after the other:
# 1. in-process: `cargo bench -p vln-server --bench inprocess` (Backend::step_batch, the one
#    call the compute thread makes per batch) at batches 1, 4, 16 and 64 (VLN_BENCH_BATCHES);
# 2. gRPC: `vln-client load` against ONE `vln-server --features` at 1 episode by value, 1 by
#    reference, 64 by reference and 64 by value (the small benchmark world at D = 2048,
#    generated once into .cache/bench-2048; the client and the server share the machine).
# Then it prints the median of every figure over the rounds and the issue's three checks:
# - 1 episode: gRPC p50 minus the in-process batch-1 p50 <= 0.3 ms by reference, <= 0.8 ms by
#   value;
# - 64 episodes by reference: gRPC steps/s >= 90% of the best in-process steps/s (the batch
#   size with the highest median).
# MODEL_DIR defaults to models/default, ROUNDS to 3, SECONDS (per run) to 4. VLN_BENCH_WARMUP
# (default 4) is the unmeasured steps per episode at the start of each gRPC run;
# VLN_BENCH_NO_BUILD=1 uses the binaries already in target/release; VLN_BENCH_SERVER=BIN runs
# another server binary (a build copied aside, for an A/B).
set -euo pipefail
cd "$(dirname "$0")/../.."
. server/bench/wait-ready.sh
MODEL="${1:-models/default}"
ROUNDS="${2:-3}"
SECS="${3:-4}"
PORT="${VLN_BENCH_PORT:-50153}"
BATCHES="${VLN_BENCH_BATCHES:-1,4,16,64}"
WARMUP="${VLN_BENCH_WARMUP:-4}"
WORLD=".cache/bench-2048"
case "$MODEL" in /*) MODEL_ABS="$MODEL" ;; *) MODEL_ABS="$PWD/$MODEL" ;; esac

if [ "${VLN_BENCH_NO_BUILD:-0}" != 1 ]; then
  cargo build --release -p vln-server -p vln-client
fi
# Built once; every round runs the same binary.
INPROC=$(cargo bench -p vln-server --bench inprocess --no-run 2>&1 | grep -o '(target/[^)]*inprocess-[^)]*)' | tr -d '()' | tail -1)
if [ "${VLN_BENCH_NO_BUILD:-0}" = 1 ] && [ -z "$INPROC" ]; then
  INPROC=$(ls -t target/release/deps/inprocess-* | grep -v '\.d$' | head -1)
fi
[ -x "$INPROC" ] || { echo "the inprocess bench did not build" >&2; exit 1; }
SERVER="${VLN_BENCH_SERVER:-target/release/vln-server}"
CLIENT=target/release/vln-client
if [ ! -f "$WORLD/features.f16.store" ]; then
  "$CLIENT" benchmark generate --small --dim 2048 --out "$WORLD"
fi
OUT="$(mktemp -d)"
trap 'rm -rf "$OUT"' EXIT

"$SERVER" --model "$MODEL" --listen "127.0.0.1:$PORT" --metrics-listen off \
  --features "$WORLD/features.f16.store" --log-format json >"$OUT/server.log" 2>&1 &
SERVER_PID=$!
trap 'kill "$SERVER_PID" 2>/dev/null || true; rm -rf "$OUT"' EXIT
load() { # load CONCURRENCY [--by-reference]
  "$CLIENT" load --server "http://127.0.0.1:$PORT" --episodes "$WORLD/R2R_val_unseen.json" \
    --features "$WORLD/features.f16.store" --concurrency "$1" --warmup $(($1 * WARMUP)) \
    --duration "$SECS" --json "${@:2}"
}
wait_ready "$CLIENT" "$PORT" "$WORLD" || true

echo "== load average before: $(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null || echo n/a)"
for r in $(seq 1 "$ROUNDS"); do
  echo "== round $r: in-process, batches $BATCHES, ${SECS}s each"
  "$INPROC" --model "$MODEL_ABS" --world "$PWD/$WORLD" \
    --batches "$BATCHES" --seconds "$SECS" --json | grep '^{' | tee -a "$OUT/inproc.jsonl"
  for run in "1 value" "1 reference" "64 reference" "64 value"; do
    set -- $run
    flag=""; if [ "$2" = reference ]; then flag="--by-reference"; fi
    echo "== round $r: gRPC, $1 episodes by $2, ${SECS}s"
    load "$1" $flag | tee -a "$OUT/grpc-$1-$2.jsonl"
  done
done
kill "$SERVER_PID" 2>/dev/null || true
echo "== load average after: $(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null || echo n/a)"

# median of the numbers on stdin
median() { sort -g | awk '{v[NR]=$1} END{if(NR==0){print "nan"} else if(NR%2){print v[(NR+1)/2]} else {print (v[NR/2]+v[NR/2+1])/2}}'; }
# field FILE KEY [FILTER]: the KEY of every JSON line of FILE (matching FILTER)
field() { grep -e "${3:-.}" "$1" | grep -o "\"$2\":[-0-9.eE+]*" | cut -d: -f2; }

echo
echo "model: $MODEL; median of $ROUNDS rounds, ${SECS}s per run"
echo
echo "| in-process batch | steps/s | p50 per call |"
echo "|---:|---:|---:|"
best=0; best_b=0
for b in ${BATCHES//,/ }; do
  s=$(field "$OUT/inproc.jsonl" steps_per_s "\"batch\":$b," | median)
  p=$(field "$OUT/inproc.jsonl" p50_ms "\"batch\":$b," | median)
  printf '| %s | %.1f | %.3f ms |\n' "$b" "$s" "$p"
  if awk "BEGIN{exit !($s > $best)}"; then best=$s; best_b=$b; fi
done
echo
echo "| gRPC | steps/s | p50 | p99 |"
echo "|---|---:|---:|---:|"
for run in "1 value" "1 reference" "64 reference" "64 value"; do
  set -- $run
  f="$OUT/grpc-$1-$2.jsonl"
  printf '| %s episodes by %s | %.1f | %.3f ms | %.3f ms |\n' "$1" "$2" \
    "$(field "$f" requests_per_s | median)" "$(field "$f" p50 | median)" "$(field "$f" p99 | median)"
done
echo
i1=$(field "$OUT/inproc.jsonl" p50_ms '"batch":1,' | median)
for form in "reference 0.3" "value 0.8"; do
  set -- $form
  g=$(field "$OUT/grpc-1-$1.jsonl" p50 | median)
  awk -v g="$g" -v i="$i1" -v f="$1" -v t="$2" 'BEGIN{o=g-i; printf "1 episode by %s: gRPC p50 %.3f ms - in-process batch-1 p50 %.3f ms = %.3f ms (target <= %s ms: %s)\n", f, g, i, o, t, (o<=t)?"met":"NOT met"}'
done
g64=$(field "$OUT/grpc-64-reference.jsonl" requests_per_s | median)
awk -v g="$g64" -v b="$best" -v bb="$best_b" 'BEGIN{printf "64 episodes by reference: %.1f steps/s = %.0f%% of the best in-process %.1f steps/s (batch %d; target >= 90%%: %s)\n", g, 100*g/b, b, bb, (g>=0.9*b)?"met":"NOT met"}'
