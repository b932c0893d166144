#!/usr/bin/env bash
# Steps/s of `python -m grvln replay --by-reference` against `vln-client replay --by-reference`
# on one server, both at 16 concurrent episodes over the benchmark's val_unseen split, in
# rounds (which client goes first alternates); prints each round, the medians, the ratio of the
# medians and the median of the per-round ratios (a pair of runs shares the machine's state,
# which on a shared VM drifts by 1.5x between rounds), and each client's CPU seconds per 1000
# steps (user + sys of the client process alone).
#
#   clients/python/bench/replay_throughput.sh [ROUNDS] [EPISODES]     (defaults 5 and 900)
#
# PYTHON: the interpreter with grvln installed (default: python3). The release binaries must be
# built (cargo build --release --workspace --bins). Stop other jobs first: client and server
# share the machine's cores.
set -euo pipefail
cd "$(dirname "$0")/../../.."
ROUNDS="${1:-5}"
EPISODES="${2:-900}"
PYTHON="${PYTHON:-python3}"
BIN="${CARGO_TARGET_DIR:-target}/release"
"$BIN/vln-client" benchmark generate >/dev/null
WORLD="${VLN_BENCHMARK_DIR:-.cache}/benchmark"
LOG="$(mktemp -t grvln-bench-server.XXXXXX.log)"
RUST_LOG=info "$BIN/vln-server" --listen 127.0.0.1:0 --metrics-listen off --log-format json \
  --features "$WORLD/features.f16.store" >"$LOG" 2>&1 &
SERVER_PID=$!
trap 'kill $SERVER_PID 2>/dev/null || true; rm -f "$LOG"' EXIT
ADDR=""
for _ in $(seq 1 300); do
  ADDR="$(grep -F 'serving vln.v1.Navigator' "$LOG" | sed -n 's/.*"addr":"\([0-9.:]*\)".*/\1/p' | head -n 1 || true)"
  [[ -n "$ADDR" ]] && break
  sleep 0.1
done
[[ -n "$ADDR" ]] || { cat "$LOG"; exit 1; }
echo "server $ADDR; $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores; $EPISODES episodes, 16 in flight"

COMMON=(--episodes "$WORLD/R2R_val_unseen.json" --connectivity data/r2r/connectivity --by-reference
  --limit "$EPISODES" --concurrency 16 --json)
# One JSON line -> "steps/s cpu_s_per_1000_steps"; CPU from /proc of the finished child via time.
measure() {
  local out cpu
  out="$( { TIMEFORMAT='%U %S'; time "$@" >/tmp/grvln-bench.json; } 2>&1 | tail -n 1)"
  cpu="$(echo "$out" | awk '{print $1 + $2}')"
  "$PYTHON" -c 'import json,sys; d=json.load(open("/tmp/grvln-bench.json")); c=float(sys.argv[1]); print("%.1f %.3f %.4f" % (d["steps"] / d["seconds"], 1000 * c / d["steps"], d["sr"]))' "$cpu"
}
"$BIN/vln-client" replay --server "http://$ADDR" "${COMMON[@]}" >/dev/null # warm-up
RUST=() PY=() RUST_CPU=() PY_CPU=()
for r in $(seq 1 "$ROUNDS"); do
  if ((r % 2)); then
    read -r rs rc rsr < <(measure "$BIN/vln-client" replay --server "http://$ADDR" "${COMMON[@]}")
    read -r ps pc psr < <(measure "$PYTHON" -m grvln replay --server "$ADDR" "${COMMON[@]}")
  else
    read -r ps pc psr < <(measure "$PYTHON" -m grvln replay --server "$ADDR" "${COMMON[@]}")
    read -r rs rc rsr < <(measure "$BIN/vln-client" replay --server "http://$ADDR" "${COMMON[@]}")
  fi
  [[ "$rsr" == "$psr" ]] || { echo "SR differs: vln-client $rsr, grvln $psr" >&2; exit 1; }
  echo "round $r: vln-client $rs steps/s ($rc CPU s/1000 steps), grvln $ps steps/s ($pc CPU s/1000 steps), SR $rsr"
  RUST+=("$rs") PY+=("$ps") RUST_CPU+=("$rc") PY_CPU+=("$pc")
done
"$PYTHON" - "${RUST[*]}" "${PY[*]}" "${RUST_CPU[*]}" "${PY_CPU[*]}" <<'PY'
import statistics, sys
rust, py, rc, pc = ([float(x) for x in a.split()] for a in sys.argv[1:5])
mr, mp = statistics.median(rust), statistics.median(py)
ratios = [p / r for p, r in zip(py, rust)]
print(f"median: vln-client {mr:.1f} steps/s, grvln {mp:.1f} steps/s, ratio of the medians {mp / mr:.3f}")
print(f"per-round ratios {' '.join(f'{x:.3f}' for x in ratios)}; median {statistics.median(ratios):.3f}")
print(f"median client CPU per 1000 steps: vln-client {statistics.median(rc):.3f} s, grvln {statistics.median(pc):.3f} s")
PY
