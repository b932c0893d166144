#!/usr/bin/env bash
# Through-gRPC benchmark on loopback: step latency at 1 episode and steps/s at 1, 16 and 64
# concurrent episodes, with `vln-client load` against a release `vln-server`.
#
#   server/bench/loopback.sh [MODEL_DIR] [SECONDS]
#
# MODEL_DIR defaults to the bundled model (models/default). The episodes and the 2048-d
# features come from the small benchmark world, generated once into .cache/bench-2048.
# server/bench/compare.sh runs the same levels next to the in-process figures of the model.
set -euo pipefail
cd "$(dirname "$0")/../.."
. server/bench/wait-ready.sh
MODEL="${1:-models/default}"
SECONDS_PER_RUN="${2:-10}"
PORT="${VLN_BENCH_PORT:-50151}"
WORLD=".cache/bench-2048"

cargo build --release -p vln-server -p vln-client
SERVER=target/release/vln-server
CLIENT=target/release/vln-client

if [ ! -f "$WORLD/features.f16.store" ]; then
  "$CLIENT" benchmark generate --small --dim 2048 --out "$WORLD"
fi

"$SERVER" --model "$MODEL" --listen "127.0.0.1:$PORT" --metrics-listen off --log-format json \
  >"$WORLD/server.log" 2>&1 &
SERVER_PID=$!
trap 'kill "$SERVER_PID" 2>/dev/null || true' EXIT
wait_ready "$CLIENT" "$PORT" "$WORLD" 100 || true

for C in 1 16 64; do
  echo "== concurrency $C, ${SECONDS_PER_RUN}s"
  "$CLIENT" load --server "http://127.0.0.1:$PORT" --episodes "$WORLD/R2R_val_unseen.json" \
    --features "$WORLD/features.f16.store" --concurrency "$C" --warmup $((C * 4)) \
    --duration "$SECONDS_PER_RUN" --json
done
