#!/usr/bin/env bash
# Soak: 64 concurrent episodes against a real release vln-server (the bundled model) for a set
# time, with good and bad requests and churn, via `vln-client soak` (client/src/soak.rs).
#
#   server/bench/soak.sh [SECONDS] [extra vln-client soak flags]   (or SOAK_SECONDS; default 600)
#
# The server gets a short idle TTL (4 s, reaper every 0.5 s), a small session cap (72) and a
# small session memory budget (8 MiB, about 60-80 sessions of the bundled model), so abandoned
# episodes are reaped or evicted to make room and some starts are refused while the server is
# full. Passes (exit 0) when no call broke the API's promises, the server's resident memory
# grew at most --max-rss-growth-mib (default 32) after the warm-up, every session was gone at
# the end (the vln_sessions_active gauge and GetModelInfo), and the server logged no ERROR.
# SOAK_CONCURRENCY changes the 64; SOAK_SERVER_ARGS adds server flags.
set -euo pipefail
cd "$(dirname "$0")/../.."
RUN_SECONDS="${SOAK_SECONDS:-600}"
if [[ $# -gt 0 && "$1" =~ ^[0-9.]+$ ]]; then
  RUN_SECONDS="$1"
  shift
fi
CONCURRENCY="${SOAK_CONCURRENCY:-64}"

# The whole workspace's binaries: the same feature set as `cargo test --workspace --release`,
# so after the tests this rebuilds nothing (a build of two packages alone would recompile the
# dependencies with fewer features).
cargo build --release --workspace --bins
TARGET_DIR="${CARGO_TARGET_DIR:-target}"
SERVER="$TARGET_DIR/release/vln-server"
CLIENT="$TARGET_DIR/release/vln-client"

LOG="$(mktemp -t vln-soak-server.XXXXXX.log)"
# shellcheck disable=SC2086
RUST_LOG=info "$SERVER" --listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 --log-format json \
  --idle-ttl 4 --reap-interval 0.5 --max-sessions 72 --max-session-memory 8MiB \
  ${SOAK_SERVER_ARGS:-} >"$LOG" 2>&1 &
SERVER_PID=$!
cleanup() {
  kill "$SERVER_PID" 2>/dev/null || true
  wait "$SERVER_PID" 2>/dev/null || true
}
trap cleanup EXIT

addr_of() { # the "addr" field of the first log line containing $1
  { grep -F "$1" "$LOG" || true; } | head -n 1 | sed -n 's/.*"addr":"\([0-9.:]*\)".*/\1/p'
}
GRPC="" METRICS=""
for _ in $(seq 1 600); do
  GRPC="$(addr_of 'serving vln.v1.Navigator')"
  METRICS="$(addr_of 'metrics on')"
  [[ -n "$GRPC" && -n "$METRICS" ]] && break
  kill -0 "$SERVER_PID" 2>/dev/null || { cat "$LOG"; echo "soak: the server exited" >&2; exit 1; }
  sleep 0.1
done
[[ -n "$GRPC" && -n "$METRICS" ]] || { cat "$LOG"; echo "soak: no addresses in the log" >&2; exit 1; }
echo "soak: server pid $SERVER_PID on $GRPC (metrics $METRICS), ${RUN_SECONDS} s, $CONCURRENCY episodes"

STATUS=0
"$CLIENT" soak --server "http://$GRPC" --metrics "http://$METRICS/metrics" \
  --server-pid "$SERVER_PID" --duration "$RUN_SECONDS" --concurrency "$CONCURRENCY" "$@" || STATUS=$?

ERRORS="$(grep -c '"level":"ERROR"' "$LOG" || true)"
if [[ "$ERRORS" != "0" ]]; then
  grep '"level":"ERROR"' "$LOG" | head -n 5
  echo "soak: the server logged $ERRORS ERROR lines" >&2
  STATUS=1
fi
rm -f "$LOG"
exit "$STATUS"
