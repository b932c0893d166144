#!/usr/bin/env bash
# Session memory: the bytes the server accounts per session (what --max-session-memory is
# checked against) against the growth of its resident memory, for the bundled model and the
# bert-base config, plus the sizing table of server/README.md.
#
#   server/bench/session_memory.sh [BERT_SESSIONS] [BUNDLED_SESSIONS]
#
# The bert-base model (random weights, hidden 768, 12 layers) is written once into
# .cache/bert-base-model from server/bench/bert-base.json. Each measurement starts a server in
# one process (benches/session_memory.rs), opens the sessions through gRPC with instructions
# of the model's longest length (80 tokens) and reads VmRSS before and after. bert-base needs
# about 6 MB per session (1.2 GB for 200) on top of its ~1.2 GB of weights.
set -euo pipefail
cd "$(dirname "$0")/../.."
# (absolute paths: cargo bench runs the binary in server/)
BERT_SESSIONS="${1:-200}"
BUNDLED_SESSIONS="${2:-1000}"
BERT="$PWD/.cache/bert-base-model"

if [ ! -f "$BERT/model.safetensors" ]; then
  cargo run --release -p vln-model --bin vln-model -- init --config server/bench/bert-base.json \
    --out "$BERT" --name grvln-bert-base
fi
bench() { cargo bench -q -p vln-server --bench session_memory -- "$@"; }

echo "== sizing (bytes per session, no sessions started)"
bench --sizing
bench --sizing --model "$BERT" | tail -n +3
echo
echo "== resident memory against the accounting"
bench --model "$BERT" --sessions "$BERT_SESSIONS"
bench --sessions "$BUNDLED_SESSIONS"
bench --sessions "$((BUNDLED_SESSIONS * 2))" --tokens 12
