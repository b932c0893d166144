#!/usr/bin/env python3
"""Independent reference for the Hugging Face BERT initialisation test.

Computes, with numpy in float64, all-MiniLM-L6-v2's embedding output and first-layer hidden
states for a fixed instruction, tokenized with a plain greedy WordPiece over the model's
vocab.txt. Writes tests/fixtures/minilm_layer0.json, which tests/minilm.rs compares against.

    pip install numpy safetensors
    scripts/fetch-minilm.sh           # from the repository root
    python3 crates/vln-model/scripts/minilm_reference.py
"""
import json
import math
import os
import re
import sys

import numpy as np
from safetensors.numpy import load_file

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, "..", "..", ".."))
MODEL_DIR = os.environ.get("VLN_MINILM_DIR", os.path.join(ROOT, ".cache", "all-MiniLM-L6-v2"))
OUT = os.path.join(HERE, "..", "tests", "fixtures", "minilm_layer0.json")
TEXT = "Walk past the dining table, turn left and stop beside the stairs."


def wordpiece(text, vocab):
    words = re.findall(r"\w+|[^\w\s]", text.lower())
    ids = [vocab["[CLS]"]]
    for w in words:
        start = 0
        while start < len(w):
            end = len(w)
            piece = None
            while end > start:
                sub = w[start:end] if start == 0 else "##" + w[start:end]
                if sub in vocab:
                    piece = sub
                    break
                end -= 1
            if piece is None:
                ids.append(vocab["[UNK]"])
                break
            ids.append(vocab[piece])
            start = end
    ids.append(vocab["[SEP]"])
    return ids


def layer_norm(x, w, b, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def linear(x, t, name):
    return x @ t[name + ".weight"].T + t[name + ".bias"]


def main():
    cfg = json.load(open(os.path.join(MODEL_DIR, "config.json")))
    vocab = {}
    for i, line in enumerate(open(os.path.join(MODEL_DIR, "vocab.txt"), encoding="utf-8")):
        vocab.setdefault(line.rstrip("\n"), i)
    t = {k: v.astype(np.float64) for k, v in load_file(os.path.join(MODEL_DIR, "model.safetensors")).items()}
    t = {k[5:] if k.startswith("bert.") else k: v for k, v in t.items()}
    eps = cfg["layer_norm_eps"]
    ids = wordpiece(TEXT, vocab)
    n = len(ids)
    e = (t["embeddings.word_embeddings.weight"][ids]
         + t["embeddings.position_embeddings.weight"][:n]
         + t["embeddings.token_type_embeddings.weight"][0])
    e = layer_norm(e, t["embeddings.LayerNorm.weight"], t["embeddings.LayerNorm.bias"], eps)

    p = "encoder.layer.0."
    heads = cfg["num_attention_heads"]
    hs = cfg["hidden_size"] // heads
    q = linear(e, t, p + "attention.self.query").reshape(n, heads, hs).transpose(1, 0, 2)
    k = linear(e, t, p + "attention.self.key").reshape(n, heads, hs).transpose(1, 0, 2)
    v = linear(e, t, p + "attention.self.value").reshape(n, heads, hs).transpose(1, 0, 2)
    s = q @ k.transpose(0, 2, 1) / math.sqrt(hs)
    s = np.exp(s - s.max(-1, keepdims=True))
    s = s / s.sum(-1, keepdims=True)
    ctx = (s @ v).transpose(1, 0, 2).reshape(n, heads * hs)
    a = layer_norm(linear(ctx, t, p + "attention.output.dense") + e,
                   t[p + "attention.output.LayerNorm.weight"], t[p + "attention.output.LayerNorm.bias"], eps)
    i = linear(a, t, p + "intermediate.dense")
    erf = np.vectorize(math.erf)
    i = 0.5 * i * (1.0 + erf(i / math.sqrt(2.0)))
    o = layer_norm(linear(i, t, p + "output.dense") + a,
                   t[p + "output.LayerNorm.weight"], t[p + "output.LayerNorm.bias"], eps)

    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as f:
        json.dump({
            "model": "sentence-transformers/all-MiniLM-L6-v2",
            "text": TEXT,
            "token_ids": ids,
            "embedding_output_row0": [round(float(x), 7) for x in e[0]],
            "layer0_output": [[round(float(x), 7) for x in row] for row in o],
        }, f)
        f.write("\n")
    print(f"wrote {os.path.relpath(OUT)}: {n} tokens x {o.shape[1]}")


if __name__ == "__main__":
    sys.exit(main())
