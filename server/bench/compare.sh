#!/usr/bin/env bash
# Loopback gRPC figures next to the in-process figures of the same model, in ONE run:
#
#   server/bench/compare.sh [MODEL_DIR] [SECONDS]
#
# 1. in-process: `cargo bench -p vln-server --bench inprocess` runs the server's own model
#    adapter (Backend::step_batch, one batched call per round, no gRPC, no sessions, no
#    batcher) on MODEL_DIR and the same episodes and 2048-d features as the load client, at
#    the batch sizes in VLN_BENCH_BATCHES (default 1,4,16,64);
# 2. gRPC: a release `vln-server` on MODEL_DIR and `vln-client load` at 1, 16 and 64
#    concurrent episodes (the same as server/bench/loopback.sh);
# 3. a table with the ratios, and the two checks of the issue's targets.
#
# MODEL_DIR defaults to the bundled model (models/default); SECONDS (default 5) is the time per
# concurrency level and per batch size. The benchmark world is generated once into
# .cache/bench-2048. VLN_BENCH_WARMUP (default 4) is the unmeasured steps per episode at the
# start of each gRPC level (the warm-up counts against SECONDS: lower it for a large model).
# VLN_BENCH_IGNORE_STOP=1 passes --ignore-stop to both halves (an untrained model STOPs at
# once; with it every episode runs its 15 steps); VLN_PRECISION (f32, bf16, auto) applies to
# both halves too. VLN_BENCH_CONCURRENCY (default "1 16 64") sets the gRPC levels.
# Client and server share the machine's cores, as they would in any
# single-machine loopback run; read the figures with that in mind.
set -euo pipefail
cd "$(dirname "$0")/../.."
. server/bench/wait-ready.sh
MODEL="${1:-models/default}"
SECS="${2:-5}"
PORT="${VLN_BENCH_PORT:-50152}"
BATCHES="${VLN_BENCH_BATCHES:-1,4,16,64}"
WARMUP_PER_EPISODE="${VLN_BENCH_WARMUP:-4}"
WORLD=".cache/bench-2048"
LEVELS="${VLN_BENCH_CONCURRENCY:-1 16 64}" # gRPC levels; must include 1 and 64
IGNORE_STOP=""
if [ "${VLN_BENCH_IGNORE_STOP:-0}" = 1 ]; then IGNORE_STOP="--ignore-stop"; fi
case "$MODEL" in /*) MODEL_ABS="$MODEL" ;; *) MODEL_ABS="$PWD/$MODEL" ;; esac

cargo build --release -p vln-server -p vln-client
cargo bench -p vln-server --bench inprocess --no-run
SERVER=target/release/vln-server
CLIENT=target/release/vln-client

if [ ! -f "$WORLD/features.f16.store" ]; then
  "$CLIENT" benchmark generate --small --dim 2048 --out "$WORLD"
fi
OUTDIR="$(mktemp -d)"
trap 'rm -rf "$OUTDIR"' EXIT

echo "== load average before: $(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null || echo n/a)"
echo "== in-process, batches $BATCHES, ${SECS}s each"
cargo bench -q -p vln-server --bench inprocess -- --model "$MODEL_ABS" --world "$PWD/$WORLD" \
  --batches "$BATCHES" --seconds "$SECS" --json $IGNORE_STOP | grep '^{' | tee "$OUTDIR/inproc.jsonl"

"$SERVER" --model "$MODEL" --listen "127.0.0.1:$PORT" --metrics-listen off --log-format json \
  >"$OUTDIR/server.log" 2>&1 &
SERVER_PID=$!
trap 'kill "$SERVER_PID" 2>/dev/null || true; rm -rf "$OUTDIR"' EXIT
wait_ready "$CLIENT" "$PORT" "$WORLD" || true
for C in $LEVELS; do
  echo "== gRPC, concurrency $C, ${SECS}s"
  "$CLIENT" load --server "http://127.0.0.1:$PORT" --episodes "$WORLD/R2R_val_unseen.json" \
    --features "$WORLD/features.f16.store" --concurrency "$C" --warmup $((C * WARMUP_PER_EPISODE)) \
    --duration "$SECS" --json $IGNORE_STOP | tee "$OUTDIR/grpc-$C.json"
done
kill "$SERVER_PID" 2>/dev/null || true
echo "== load average after: $(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null || echo n/a)"

# Flat JSON field: num FILE KEY
num() { grep -o "\"$2\":[-0-9.eE+]*" "$1" | head -1 | cut -d: -f2; }
inproc() { # inproc BATCH KEY
  grep "\"batch\":$1," "$OUTDIR/inproc.jsonl" | grep -o "\"$2\":[-0-9.eE+]*" | cut -d: -f2
}
best=0; best_b=0; best_lang=0; best_lang_b=0
while read -r line; do
  b=$(echo "$line" | grep -o '"batch":[0-9]*' | cut -d: -f2)
  s=$(echo "$line" | grep -o '"steps_per_s":[0-9.]*' | cut -d: -f2)
  l=$(echo "$line" | grep -o '"steps_per_s_with_language":[0-9.]*' | cut -d: -f2)
  if awk "BEGIN{exit !($s > $best)}"; then best=$s; best_b=$b; fi
  if awk "BEGIN{exit !($l > $best_lang)}"; then best_lang=$l; best_lang_b=$b; fi
done <"$OUTDIR/inproc.jsonl"

echo
echo "model: $MODEL, ${SECS}s per level; in-process = Backend::step_batch at batch B (step calls only / incl. language passes)"
echo
echo "| episodes | gRPC steps/s | gRPC p50 | gRPC p99 | in-process B=episodes steps/s | in-process per-call p50 | gRPC / in-process (same B) | gRPC / best in-process |"
echo "|---:|---:|---:|---:|---:|---:|---:|---:|"
for C in $LEVELS; do
  f="$OUTDIR/grpc-$C.json"
  g=$(num "$f" requests_per_s); p50=$(num "$f" p50); p99=$(num "$f" p99)
  s=$(inproc "$C" steps_per_s); sl=$(inproc "$C" steps_per_s_with_language); ip50=$(inproc "$C" p50_ms)
  if [ -n "$s" ]; then
    awk -v c="$C" -v g="$g" -v p50="$p50" -v p99="$p99" -v s="$s" -v sl="$sl" -v ip="$ip50" -v best="$best" \
      'BEGIN{printf "| %d | %.1f | %.2f ms | %.2f ms | %.1f / %.1f | %.2f ms | %.0f%% / %.0f%% | %.0f%% |\n", c, g, p50, p99, s, sl, ip, 100*g/s, 100*g/sl, 100*g/best}'
  else
    awk -v c="$C" -v g="$g" -v p50="$p50" -v p99="$p99" -v best="$best" \
      'BEGIN{printf "| %d | %.1f | %.2f ms | %.2f ms | - | - | - | %.0f%% |\n", c, g, p50, p99, 100*g/best}'
  fi
done
echo
g1p50=$(num "$OUTDIR/grpc-1.json" p50); i1p50=$(inproc 1 p50_ms)
g64=$(num "$OUTDIR/grpc-64.json" requests_per_s)
if [ -n "$i1p50" ]; then
  awk -v g="$g1p50" -v i="$i1p50" 'BEGIN{o=g-i; printf "overhead at 1 episode (gRPC p50 - in-process p50): %.2f ms (target <= 0.3 ms: %s)\n", o, (o<=0.3)?"met":"NOT met"}'
fi
awk -v g="$g64" -v b="$best" -v bb="$best_b" -v l="$best_lang" -v lb="$best_lang_b" \
  'BEGIN{printf "64 episodes: %.1f steps/s = %.0f%% of the best in-process %.1f steps/s (batch %d; target >= 90%%: %s); %.0f%% of the best incl. language passes, %.1f (batch %d)\n", g, 100*g/b, b, bb, (g>=0.9*b)?"met":"NOT met", 100*g/l, l, lb}'
