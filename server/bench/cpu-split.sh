#!/usr/bin/env bash
# Where the CPU goes when `vln-client load` drives ONE `vln-server` on the same cores: the
# CPU seconds of every thread of both processes over one load run, grouped by thread name,
# per step and as a share of the machine.
#
#   server/bench/cpu-split.sh [MODEL_DIR] [EPISODES] [SECONDS] [LOAD FLAGS...]
#
# (e.g. `--by-reference --connections 4`: the flags go to `vln-client load`).
#
# The server's threads: `tokio-runtime-w` (gRPC, validation, sessions), `vln-compute-0` (the
# batcher's compute thread, which runs the model) and the rayon pool's workers, which run the
# model's parallel loops (unnamed, so they carry the process name). The client's: its tokio
# workers (walkers, HTTP/2). It reads /proc/PID/task/*/stat (utime + stime, clock ticks) before
# at the start and the end of a window of SECONDS inside the run (which starts VLN_BENCH_SETTLE,
# default 3, seconds earlier and goes on 2 seconds after). Small benchmark world at D = 2048 (.cache/bench-2048), as overhead.sh.
# VLN_BENCH_NO_BUILD=1 uses the binaries already in target/release; VLN_BENCH_SERVER=BIN runs
# another server binary (an A/B against a build copied aside).
set -euo pipefail
cd "$(dirname "$0")/../.."
. server/bench/wait-ready.sh
MODEL="${1:-models/default}"
EPISODES="${2:-64}"
SECS="${3:-8}"
FLAG=("${@:4}")
PORT="${VLN_BENCH_PORT:-50157}"
WORLD=".cache/bench-2048"
if [ "${VLN_BENCH_NO_BUILD:-0}" != 1 ]; then
  cargo build --release -p vln-server -p vln-client
fi
SERVER="${VLN_BENCH_SERVER:-target/release/vln-server}"
CLIENT=target/release/vln-client
if [ ! -f "$WORLD/features.f16.store" ]; then
  "$CLIENT" benchmark generate --small --dim 2048 --out "$WORLD"
fi
OUT="$(mktemp -d)"
"$SERVER" --model "$MODEL" --listen "127.0.0.1:$PORT" --metrics-listen off \
  --features "$WORLD/features.f16.store" --log-format json >"$OUT/server.log" 2>&1 &
SERVER_PID=$!
trap 'kill "$SERVER_PID" 2>/dev/null || true; rm -rf "$OUT"' EXIT
wait_ready "$CLIENT" "$PORT" "$WORLD" || true

# "tid comm ticks" for every thread of a process
snap() {
  for t in /proc/"$1"/task/*; do
    [ -r "$t/stat" ] || continue
    # comm may hold spaces: take the fields after the last ')'
    awk -v tid="${t##*/}" '{
      line = $0; i = index(line, "("); j = 0
      for (k = length(line); k > 0; k--) if (substr(line, k, 1) == ")") { j = k; break }
      comm = substr(line, i + 1, j - i - 1); gsub(/ /, "_", comm)
      n = split(substr(line, j + 2), f, " ")
      print tid, comm, f[12] + f[13]
    }' "$t/stat" 2>/dev/null || true
  done
}

SETTLE="${VLN_BENCH_SETTLE:-3}"
# the client runs past both ends of the window: SETTLE seconds before it, 2 after
"$CLIENT" load --server "http://127.0.0.1:$PORT" --episodes "$WORLD/R2R_val_unseen.json" \
  --features "$WORLD/features.f16.store" --concurrency "$EPISODES" --warmup $((EPISODES * 4)) \
  --duration "$((SECS + SETTLE + 2))" --json "${FLAG[@]}" >"$OUT/load.json" &
CLIENT_PID=$!
sleep "$SETTLE"
snap "$SERVER_PID" >"$OUT/server.0"
snap "$CLIENT_PID" >"$OUT/client.0"
T0=$(date +%s.%N)
sleep "$SECS"
snap "$SERVER_PID" >"$OUT/server.1"
snap "$CLIENT_PID" >"$OUT/client.1"
T1=$(date +%s.%N)
wait "$CLIENT_PID"
TICK=$(getconf CLK_TCK)
CORES=$(nproc)
python3 - "$OUT" "$T0" "$T1" "$TICK" "$CORES" <<'EOF'
import json, sys, collections
out, t0, t1, tick, cores = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
load = json.loads([l for l in open(f"{out}/load.json") if l.startswith("{")][-1])
steps_per_s = load["requests_per_s"]
wall = t1 - t0
def delta(name):
    a = {l.split()[0]: (l.split()[1], int(l.split()[2])) for l in open(f"{out}/{name}.0")}
    b = {l.split()[0]: (l.split()[1], int(l.split()[2])) for l in open(f"{out}/{name}.1")}
    g = collections.Counter()
    for tid, (comm, ticks) in b.items():
        g[comm] += (ticks - a.get(tid, (comm, 0))[1]) / tick
    return g
rows = [("server " + k, v) for k, v in delta("server").items()] + \
       [("client " + k, v) for k, v in delta("client").items()]
rows = [r for r in rows if r[1] > 0]
total = sum(v for _, v in rows)
steps = steps_per_s * wall
print(f"load: {steps_per_s:.0f} steps/s, p50 {load['latency_ms']['p50']:.3f} ms; window {wall:.2f} s, {cores} cores = {wall * cores:.2f} CPU s; "
      f"used {total:.2f} CPU s ({100 * total / (wall * cores):.0f}%)")
print(f"{'threads':<34} {'CPU s':>7} {'share':>6} {'ms CPU / step':>14}")
for k, v in sorted(rows, key=lambda r: -r[1]):
    print(f"{k:<34} {v:7.2f} {100 * v / (wall * cores):5.1f}% {1000 * v / max(steps, 1):14.3f}")
print(json.dumps({"steps_per_s": steps_per_s, "p50_ms": load["latency_ms"]["p50"], "window_s": wall,
                  "cpu_s": {k: round(v, 3) for k, v in rows}}))
EOF
