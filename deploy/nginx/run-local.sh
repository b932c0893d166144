#!/usr/bin/env bash
# Three vln-server replicas sharing a local Redis behind nginx, on one machine (loopback
# only): nginx on 127.0.0.1:8080, replicas on 127.0.0.1:50061-50063, Redis on 127.0.0.1:6379.
# Needs redis-server and nginx (Debian: apt-get install redis-server nginx) and a release
# build (cargo build --release -p vln-server -p vln-client). Ctrl-C stops everything.
#   deploy/nginx/run-local.sh
#   target/release/vln-client replay --server http://127.0.0.1:8080 --transport unary
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
prefix="$root/.cache/nginx"
mkdir -p "$prefix/logs" "$prefix/tmp"
cp "$root/deploy/nginx/nginx.conf" "$prefix/nginx.conf"
# One resume secret for every replica, so a broken Episode stream reopens on another.
secret="$(head -c 24 /dev/urandom | base64)"
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; }
trap cleanup EXIT INT TERM
if ! redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1; then
  redis-server --bind 127.0.0.1 --port 6379 --save '' --appendonly no &
  pids+=($!)
  for _ in $(seq 1 50); do redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1 && break; sleep 0.1; done
fi
for port in 50061 50062 50063; do
  "$root/target/release/vln-server" --listen "127.0.0.1:$port" --metrics-listen off \
    --session-store redis://127.0.0.1:6379 --resume-secret "$secret" --drain-delay 2 &
  pids+=($!)
done
nginx -p "$prefix" -c nginx.conf -e stderr -g 'daemon off;' &
pids+=($!)
echo "nginx on 127.0.0.1:8080 in front of 127.0.0.1:50061-50063 (Redis 127.0.0.1:6379); Ctrl-C stops"
wait
