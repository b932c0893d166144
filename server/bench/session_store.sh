#!/usr/bin/env bash
# What the failover machinery costs per step: `vln-client load` against a release vln-server
# with sessions in memory only, with resume tokens (--resume-secret), and with the Redis
# session store (--session-store), at 1 and 16 concurrent episodes.
#
#   server/bench/session_store.sh [SECONDS] [REDIS_URL]
#
# REDIS_URL defaults to redis://127.0.0.1:6379 (start one with
# `redis-server --port 6379 --save '' --appendonly no`). Uses the same world as loopback.sh.
set -euo pipefail
cd "$(dirname "$0")/../.."
SECONDS_PER_RUN="${1:-5}"
REDIS="${2:-redis://127.0.0.1:6379}"
PORT="${VLN_BENCH_PORT:-50152}"
WORLD=".cache/bench-2048"

cargo build --release -p vln-server -p vln-client
SERVER=target/release/vln-server
CLIENT=target/release/vln-client
if [ ! -f "$WORLD/features.f16.store" ]; then
  "$CLIENT" benchmark generate --small --dim 2048 --out "$WORLD"
fi

run() {
  local name="$1"; shift
  "$SERVER" --listen "127.0.0.1:$PORT" --metrics-listen off --log-format json "$@" \
    >"$WORLD/server-$name.log" 2>&1 &
  local pid=$!
  for _ in $(seq 1 100); do
    "$CLIENT" health --server "http://127.0.0.1:$PORT" >/dev/null 2>&1 && break
    sleep 0.2
  done
  for C in 1 16; do
    printf '%s c=%s ' "$name" "$C"
    "$CLIENT" load --server "http://127.0.0.1:$PORT" --episodes "$WORLD/R2R_val_unseen.json" \
      --features "$WORLD/features.f16.store" --concurrency "$C" --warmup $((C * 4)) \
      --duration "$SECONDS_PER_RUN" --json
  done
  kill "$pid"; wait "$pid" 2>/dev/null || true
}

run memory
run resume-tokens --resume-secret "bench-secret-0123456789abcdef"
run redis --session-store "$REDIS" --session-store-prefix "vln-bench-$$:"
