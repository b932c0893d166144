# Sourced by the bench scripts: wait_ready CLIENT PORT WORLD [TRIES] waits until a vln-server
# on 127.0.0.1:PORT answers one Step of the world's val_unseen episodes (0.2 s between tries,
# TRIES default 300); returns non-zero if it never does.
wait_ready() {
  local client=$1 port=$2 world=$3 tries=${4:-300}
  for _ in $(seq 1 "$tries"); do
    if "$client" load --server "http://127.0.0.1:$port" --episodes "$world/R2R_val_unseen.json" \
         --features "$world/features.f16.store" --requests 1 --json >/dev/null 2>&1; then
      return 0
    fi
    sleep 0.2
  done
  return 1
}
