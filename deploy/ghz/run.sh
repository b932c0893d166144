#!/usr/bin/env bash
# ghz load tests of a vln-server (or of Envoy in front of several):
#
#   deploy/ghz/run.sh [HOST:PORT] [--by-reference]        default 127.0.0.1:50051
#
# 1. `vln-client ghz-data` writes binary call data (-B) from the bundled benchmark into
#    .cache/ghz: one episode's Episode-stream messages, one Step, the StartEpisode data.
# 2. Episode stream: one ghz call = one whole episode (start + every step,
#    --stream-call-count = the number of messages), the server assigning the episode ids.
# 3. Unary: StartEpisode once per ghz worker with the id `ghz-<worker id>`, then Steps with that
#    id in the x-episode-id metadata (one episode per worker, so one step at a time each;
#    1440 steps over 16 workers stays under the default --max-steps 100 per episode).
#
# --by-reference: the same runs with observations by reference (each names its scan and
# viewpoint, a few dozen bytes instead of 295 KB of features), from .cache/ghz/by-reference
# and step-by-reference.json. The server must be started with --features on the bundled
# benchmark's store (.cache/benchmark/features.f16.store).
#
# The client's own `vln-client load` remains the load test that CI runs; this is for ghz users.
set -euo pipefail
cd "$(dirname "$0")/../.."
HOST="${1:-127.0.0.1:50051}"
DATA=.cache/ghz
STEP=step-unary
GHZ_DATA_FLAGS=""
if [ "${2:-}" = "--by-reference" ]; then
  DATA=.cache/ghz/by-reference
  STEP=step-by-reference
  GHZ_DATA_FLAGS="--by-reference"
elif [ -n "${2:-}" ]; then
  echo "usage: deploy/ghz/run.sh [HOST:PORT] [--by-reference]" >&2
  exit 2
fi

if ! command -v ghz >/dev/null 2>&1; then
  cat >&2 <<MSG
ghz is not installed, so nothing was run.
Get it from https://ghz.sh/docs/install (a single static binary from the bojand/ghz GitHub
releases), or with Go: go install github.com/bojand/ghz/cmd/ghz@latest
Then rerun: deploy/ghz/run.sh $HOST
The built-in load generator measures the same thing without ghz:
  cargo run --release --bin vln-client -- load --server http://$HOST --concurrency 16
MSG
  exit 2
fi

if [ ! -x target/release/vln-client ]; then
  cargo build --release -p vln-client
fi
target/release/vln-client ghz-data --out "$DATA" $GHZ_DATA_FLAGS >/dev/null
MESSAGES=$(sed -n 's/.*"stream_messages": *\([0-9]*\).*/\1/p' "$DATA/manifest.json")
RUN="$DATA/run-$$"
mkdir -p "$RUN"
trap 'rm -rf "$RUN"' EXIT
for c in episode-stream start-unary "$STEP"; do
  sed -e "s/\"host\": \"[^\"]*\"/\"host\": \"$HOST\"/" \
      -e "s/\"stream-call-count\": [0-9]*/\"stream-call-count\": $MESSAGES/" \
      -e "s|\"binary-file\": \".cache/ghz/episode.bin\"|\"binary-file\": \"$DATA/episode.bin\"|" \
      "deploy/ghz/$c.json" >"$RUN/$c.json"
done

echo "== Episode stream: one call = one episode of $MESSAGES messages (start + steps)"
ghz --config "$RUN/episode-stream.json"
echo "== StartEpisode: one episode per ghz worker (ids ghz-<worker>)"
ghz --config "$RUN/start-unary.json"
echo "== Step (unary) on those episodes, the id in the x-episode-id metadata"
ghz --config "$RUN/$STEP.json"
