#!/usr/bin/env python3
"""Reference figure: upstream Recurrent VLN-BERT's single-stream (OSCAR) navigator at bert-base in PyTorch, CPU, bf16 and fp32.

Run by hand from a virtualenv with torch (and a C++ compiler for torch.compile), NEVER from CI
or the tests (cargo does not run .py files under benches/; the Rust counterpart is `cargo bench
-p vln-model --bench throughput -- bert-base`):

    /root/torchenv/bin/python crates/vln-model/benches/torch_single_stream.py --threads 2 --json /tmp/torch_single_stream.json

Flags: --threads N (torch.set_num_threads, default 2), --json FILE, --seconds S (timing budget
per configuration, default 2.5), --batches 1,8,32,64, --dtype bf16,fp32 (the eager runs; bf16 is
`model.to(torch.bfloat16)`: every weight and the inputs in bf16), --compile-dtype bf16 (the
torch.compile runs), --no-compile, --candidates 14, --state-update gru|direct.

The model is a plain-torch re-statement, written for this project, of what upstream
(github.com/YicongHong/Recurrent-VLN-BERT: r2r_src/vlnbert/vlnbert_OSCAR.py on Oscar's
pytorch_transformers modeling_bert, r2r_src/model_OSCAR.py, r2r_src/agent.py `rollout`) computes
in eval mode (no dropout), over a dict of tensors under upstream's state_dict names, with random
weights. Its ops are upstream's: every Linear is F.linear (what nn.Linear runs), GELU the
hand-written erf form, the backbone's LayerNorms torch's (Oscar's BertLayerNorm is
torch.nn.LayerNorm) and model_OSCAR's action/cand LayerNorms its hand-written BertLayerNorm,
queries picked with upstream's list index, scores divided by sqrt(head size) after the product.
Size as the Rust bench's `bert-base` (ModelConfig::bert_base): hidden 768, 12 heads, 12 layers,
intermediate 3072, vocabulary 30522, 512 positions, 2 token types, LayerNorm eps 1e-12,
D = 2048 + angle 128; 80 instruction tokens, 14 candidates + STOP (15 visual tokens; with the
state, 16 query rows), all valid. In a batch, the first instruction has all 80 tokens and the
others 20-80, padded to 80 (masked; the work is the same). Checked by hand in float64 at this
size: the step equals the cached-key/value formulation of the Rust model (one softmax over the
cached language keys and the own keys) to 1e-15, padded candidates included.

* language pass (mode 'language'): BERT embeddings (word + position + token type 0, LayerNorm),
  the 12 layers of full self-attention over the padded instruction (mask -10000), and the pooler
  of the [CLS] row, which BertImgModel always computes and the language mode discards. X = the
  sequence output; s_0 = X[:, 0].
* step (what agent.py runs per step): sentence = cat(h_t, X[:, 1:]), attention mask =
  cat(language mask, candidate mask), config.directions = candidates + STOP; model_OSCAR:
  state token = action_LayerNorm(tanh(action_state_project.0(cat(h_t, angle)))), candidates =
  cand_LayerNorm(img_projection([feature ; angle])), the STOP row all zero; then mode 'visual':
  every layer runs over the whole sequence [state ; X[1:] ; candidates] (95 rows): query, key
  and value projections of ALL rows, the queries of the state and candidate rows kept, their
  attention over all 95 keys in one softmax, the output and feed-forward blocks on those 16
  rows; the language rows are put back unchanged. So UPSTREAM RECOMPUTES THE LANGUAGE KEYS AND
  VALUES (and discarded queries) OF EVERY LAYER AT EVERY STEP; the Rust model caches the keys and
  values once per episode (`InstructionCache`) and projects only the 16 own rows. Of the last
  layer, the state row's scores (scaled, mask added, before softmax), averaged over heads: over
  the candidates they are the logits (masked -inf at padding), over the language rows the
  language attention; pooler(state row); attended language = softmax(language scores) . X[1:],
  attended visual = softmax(candidate scores) . candidate embeddings; s' = state_LayerNorm(
  state_proj(cat(pooled, vis_lang_LayerNorm(attended language * attended visual)))).
* state update: `gru` (default, as the Rust default config): s_{t+1} = GRUCell(input = s',
  hidden = h_t) with nn.GRUCell's layout (`state_gru.*`), the project's gated recurrent memory,
  which upstream does not have; `direct` (--state-update direct): s_{t+1} = s', upstream exactly.
* the float32 candidate features and angle arrive as agent.py builds them and are cast to the
  model's dtype inside the timed step (a no-op in fp32).

What is timed (median wall time of one call after warm-up, and the fastest call: on a shared
machine the median is noisy, the fastest call is the less disturbed figure), for each dtype:

* step: batch 1 (latency), 8, 32, 64; steps/s = batch / median. Eager under torch.no_grad() and
  torch.inference_mode() (the faster is marked), and torch.compile (inductor, default mode, and
  with inductor freezing: the weights folded as constants, which lets inductor pre-pack them for
  oneDNN) for --compile-dtype (batch 1 compiles static, the next batch recompiles with a dynamic
  batch dimension that the others reuse).
* language: the language pass over 80 tokens, batch 1 and 32, eager and compiled the same way.
* the fp32 and bf16 torch.mm peaks at 2048^3 on the same threads, for comparison with the FLOP
  counts (GFLOP/s and % of mm use the mm of the row's dtype).

FLOPs are counted analytically from the shapes: 2*in*out per row of every Linear, 2*Q*K*H for
the scores and for probabilities @ values, 2*K*H for the two attended sums; LayerNorm, softmax,
GELU and other elementwise work are not counted. The step's count is what upstream computes
(language rows' projections included); it is also printed without the language rows'
projections, which is the work the Rust model does (its bench's "step work ... GFLOP/episode",
which does not count the two attended sums).

Where the math differs from the Rust model (besides the recomputation): the Rust bf16 path keeps
activations, LayerNorms, softmaxes and accumulation in f32 and runs only the dense products in
bf16, with the last layer's query/key projections and img_projection in f32; torch bf16 runs
everything in bf16 (as `model.to(torch.bfloat16)` does). Torch projects the language rows'
queries and throws them away (upstream's code); the Rust model does not.
"""
import argparse
import json
import math
import platform
import statistics
import time
import traceback

import torch
import torch.nn.functional as F

H, HEADS, LAYERS, INTER, VOCAB, POS, TYPES, D, ANGLE = 768, 12, 12, 3072, 30522, 512, 2, 2048, 128
HD = H // HEADS
EPS, MASK_VALUE = 1e-12, -10000.0
TOKENS = 80  # instruction padded to 80: [CLS] .. [SEP]
DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}
BERT = "vln_bert.bert"


# ----------------------------------------------------------------------------------------
# Weights: upstream's state_dict names (model_OSCAR.VLNBERT), plus the project's state_gru
# ----------------------------------------------------------------------------------------


def shapes(gru):
    s = [
        (f"{BERT}.embeddings.word_embeddings.weight", (VOCAB, H)),
        (f"{BERT}.embeddings.position_embeddings.weight", (POS, H)),
        (f"{BERT}.embeddings.token_type_embeddings.weight", (TYPES, H)),
        (f"{BERT}.embeddings.LayerNorm.weight", (H,)),
        (f"{BERT}.embeddings.LayerNorm.bias", (H,)),
    ]

    def lin(name, i, o):
        s.extend([(f"{name}.weight", (o, i)), (f"{name}.bias", (o,))])

    def norm(name):
        s.extend([(f"{name}.weight", (H,)), (f"{name}.bias", (H,))])

    for l in range(LAYERS):
        n = f"{BERT}.encoder.layer.{l}"
        for proj in ("query", "key", "value"):
            lin(f"{n}.attention.self.{proj}", H, H)
        lin(f"{n}.attention.output.dense", H, H)
        norm(f"{n}.attention.output.LayerNorm")
        lin(f"{n}.intermediate.dense", H, INTER)
        lin(f"{n}.output.dense", INTER, H)
        norm(f"{n}.output.LayerNorm")
    lin(f"{BERT}.pooler.dense", H, H)
    norm("vln_bert.vis_lang_LayerNorm")
    lin("vln_bert.state_proj", 2 * H, H)
    norm("vln_bert.state_LayerNorm")
    lin("action_state_project.0", H + ANGLE, H)
    norm("action_LayerNorm")
    lin("img_projection", D + ANGLE, H)
    norm("cand_LayerNorm")
    if gru:
        s.extend([
            ("state_gru.weight_ih", (3 * H, H)), ("state_gru.weight_hh", (3 * H, H)),
            ("state_gru.bias_ih", (3 * H,)), ("state_gru.bias_hh", (3 * H,)),
        ])
    return s


def random_tensor(name, shape, gen):
    if "LayerNorm" in name:
        if name.endswith("weight"):
            return 1.0 + 0.5 * (torch.rand(shape, generator=gen) - 0.5)
        return 0.2 * torch.randn(shape, generator=gen)
    if "embeddings" in name:
        return torch.randn(shape, generator=gen) * (1.0 if "word" in name else 0.5)
    if name.endswith(("bias", "bias_ih", "bias_hh")):
        return 0.1 * torch.randn(shape, generator=gen)
    return torch.randn(shape, generator=gen) / math.sqrt(shape[1])


# ----------------------------------------------------------------------------------------
# The forward pass, over a dict of named tensors
# ----------------------------------------------------------------------------------------


def linear(p, name, x):  # nn.Linear
    return F.linear(x, p[f"{name}.weight"], p[f"{name}.bias"])


def layer_norm(p, name, x):  # Oscar's BertLayerNorm = torch.nn.LayerNorm
    return F.layer_norm(x, (H,), p[f"{name}.weight"], p[f"{name}.bias"], EPS)


def hand_layer_norm(p, name, x):  # model_OSCAR.BertLayerNorm (action_LayerNorm, cand_LayerNorm)
    u = x.mean(-1, keepdim=True)
    s = (x - u).pow(2).mean(-1, keepdim=True)
    x = (x - u) / torch.sqrt(s + EPS)
    return p[f"{name}.weight"] * x + p[f"{name}.bias"]


def gelu(x):  # pytorch_transformers' gelu
    return x * 0.5 * (1.0 + torch.erf(x / math.sqrt(2.0)))


def transpose_for_scores(x):
    return x.view(*x.size()[:-1], HEADS, HD).permute(0, 2, 1, 3)


def extended_mask(mask01, dtype):  # BertImgModel: [B, K] of 1/0 -> [B, 1, 1, K] of 0/-10000
    m = mask01.unsqueeze(1).unsqueeze(2).to(dtype=dtype)
    return (1.0 - m) * MASK_VALUE


def caption_layer(p, l, hidden, mask, directions=None):
    """CaptionBertLayer: mode 'language' (directions None) or 'visual' (queries = row 0 and the
    last `directions` rows; keys/values = every row). Returns (output rows, scores)."""
    n = f"{BERT}.encoder.layer.{l}"
    q = linear(p, f"{n}.attention.self.query", hidden)
    k = linear(p, f"{n}.attention.self.key", hidden)
    v = linear(p, f"{n}.attention.self.value", hidden)
    if directions is not None:
        rows = [0] + list(range(-directions, 0))
        q = q[:, rows, :]
        residual = hidden[:, rows, :]
    else:
        residual = hidden
    scores = torch.matmul(transpose_for_scores(q), transpose_for_scores(k).transpose(-1, -2))
    scores = scores / math.sqrt(HD)
    scores = scores + mask
    probs = torch.softmax(scores, dim=-1)
    ctx = torch.matmul(probs, transpose_for_scores(v)).permute(0, 2, 1, 3).contiguous()
    ctx = ctx.view(*ctx.size()[:-2], H)
    a = layer_norm(p, f"{n}.attention.output.LayerNorm", linear(p, f"{n}.attention.output.dense", ctx) + residual)
    i = gelu(linear(p, f"{n}.intermediate.dense", a))
    o = layer_norm(p, f"{n}.output.LayerNorm", linear(p, f"{n}.output.dense", i) + a)
    return o, scores


def language_pass(p, ids, mask):
    """Mode 'language': ids, mask [B, T] -> X [B, T, H] (the pooled [CLS] is computed, unused)."""
    e = f"{BERT}.embeddings"
    dtype = p[f"{e}.word_embeddings.weight"].dtype
    positions = torch.arange(ids.size(1), dtype=torch.long).unsqueeze(0).expand_as(ids)
    x = (
        F.embedding(ids, p[f"{e}.word_embeddings.weight"], padding_idx=0)
        + F.embedding(positions, p[f"{e}.position_embeddings.weight"])
        + F.embedding(torch.zeros_like(ids), p[f"{e}.token_type_embeddings.weight"])
    )
    x = layer_norm(p, f"{e}.LayerNorm", x)
    m = extended_mask(mask, dtype)
    for l in range(LAYERS):
        x, _ = caption_layer(p, l, x, m)
    torch.tanh(linear(p, f"{BERT}.pooler.dense", x[:, 0]))  # BertImgModel's pooled_output
    return x


def gru_cell(p, x, h):  # torch.nn.GRUCell(H, H), gates r, z, n
    gi = F.linear(x, p["state_gru.weight_ih"], p["state_gru.bias_ih"])
    gh = F.linear(h, p["state_gru.weight_hh"], p["state_gru.bias_hh"])
    ir, iz, inn = gi.chunk(3, -1)
    hr, hz, hn = gh.chunk(3, -1)
    r = torch.sigmoid(ir + hr)
    z = torch.sigmoid(iz + hz)
    n = torch.tanh(inn + r * hn)
    return (1 - z) * n + z * h


def step(p, h_t, X, lang_mask, angle, cand, vis_mask):
    """One navigation step: (s_{t+1} [B, H], logit [B, C]) as agent.py + model_OSCAR 'visual'."""
    dtype = p["img_projection.weight"].dtype
    # agent.py
    sentence = torch.cat((h_t.unsqueeze(1), X[:, 1:, :]), dim=1)
    attention_mask = torch.cat((lang_mask, vis_mask), dim=-1)
    directions = cand.size(1)  # config.directions = max(candidate_leng)
    angle, cand = angle.to(dtype), cand.to(dtype)  # float32 from numpy in agent.py
    # model_OSCAR.VLNBERT, mode 'visual'
    s = torch.tanh(linear(p, "action_state_project.0", torch.cat((sentence[:, 0, :], angle), 1)))
    s = hand_layer_norm(p, "action_LayerNorm", s)
    state_feats = torch.cat((s.unsqueeze(1), sentence[:, 1:, :]), dim=1)
    cand[..., :-ANGLE] = F.dropout(cand[..., :-ANGLE], training=False)  # drop_env (eval)
    cand_emb = hand_layer_norm(p, "cand_LayerNorm", linear(p, "img_projection", cand))
    # vlnbert_OSCAR: BertImgModel, CaptionBertEncoder, mode 'visual'
    m = extended_mask(attention_mask, dtype)
    hidden = torch.cat((state_feats, cand_emb), 1)
    for l in range(LAYERS):
        out, scores = caption_layer(p, l, hidden, m, directions)
        hidden = torch.cat((out[:, 0:1, :], hidden[:, 1:-directions, :], out[:, 1:directions + 1, :]), 1)
    state_scores = scores[:, :, 0, :]
    pooled = torch.tanh(linear(p, f"{BERT}.pooler.dense", hidden[:, 0]))
    # VLNBert, mode 'visual'
    language_scores = state_scores[:, :, 1:-directions].mean(dim=1)
    visual_scores = state_scores[:, :, -directions:].mean(dim=1)
    language_probs = torch.softmax(language_scores.clone(), dim=-1).unsqueeze(-1)
    visual_probs = torch.softmax(visual_scores.clone(), dim=-1).unsqueeze(-1)
    attended_language = (language_probs * state_feats[:, 1:, :]).sum(1)
    attended_visual = (visual_probs * cand_emb).sum(1)
    vis_lang = layer_norm(p, "vln_bert.vis_lang_LayerNorm", attended_language * attended_visual)
    new = linear(p, "vln_bert.state_proj", torch.cat((pooled, vis_lang), dim=-1))
    new = layer_norm(p, "vln_bert.state_LayerNorm", new)
    if "state_gru.weight_ih" in p:  # the project's gated recurrent memory
        new = gru_cell(p, new, h_t)
    # agent.py: mask the logits where the agent cannot move
    return new, visual_scores.masked_fill(vis_mask == 0, -float("inf"))


class Frozen(torch.nn.Module):
    """The weights as parameters of a module, so inductor freezing can fold them."""

    def __init__(self, fn, p):
        super().__init__()
        self.fn, self.names = fn, list(p)
        self.w = torch.nn.ParameterList([torch.nn.Parameter(v, requires_grad=False) for v in p.values()])

    def forward(self, *a):
        return self.fn(dict(zip(self.names, self.w)), *a)


# ----------------------------------------------------------------------------------------
# FLOPs, inputs, timing
# ----------------------------------------------------------------------------------------


def step_flops_per_row(vis, gru):
    """(upstream's step FLOPs, of which the language rows' q/k/v projections), per episode."""
    t, q = TOKENS - 1, 1 + vis  # language rows after [CLS]; state + candidates + STOP
    n = t + q  # every row of the visual sequence: keys and values (and upstream's queries)
    lin = lambda i, o, rows: 2 * i * o * rows
    recompute = LAYERS * 3 * lin(H, H, t)  # query, key, value of the 79 language rows
    per_layer = 3 * lin(H, H, n) + 2 * 2 * q * n * H + lin(H, H, q) + lin(H, INTER, q) + lin(INTER, H, q)
    total = (
        lin(H + ANGLE, H, 1) + lin(D + ANGLE, H, vis) + LAYERS * per_layer
        + lin(H, H, 1) + 2 * t * H + 2 * vis * H + lin(2 * H, H, 1)  # pooler, attended, state_proj
        + (2 * lin(H, 3 * H, 1) if gru else 0)
    )
    return total, recompute


def language_flops_per_row():
    t = TOKENS
    layer = 4 * 2 * H * H * t + 2 * 2 * t * t * H + 2 * 2 * H * INTER * t
    return LAYERS * layer + 2 * H * H  # + pooler


def bench(fn, seconds, min_iters=3):
    """Median and fastest seconds per call of fn, after a warm-up of >= 2 calls (or ~0.3 s)."""
    t0, n = time.perf_counter(), 0
    while n < 2 or (n < 50 and time.perf_counter() - t0 < 0.3):
        fn()
        n += 1
    times, start = [], time.perf_counter()
    while len(times) < min_iters or time.perf_counter() - start < seconds:
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), min(times), len(times)


def inputs(batch, vis, gen):
    lengths = [TOKENS] + torch.randint(20, TOKENS + 1, (batch - 1,), generator=gen).tolist()
    ids = torch.zeros(batch, TOKENS, dtype=torch.long)  # [CLS] words [SEP], padded with 0
    mask = torch.zeros(batch, TOKENS, dtype=torch.long)
    for i, n in enumerate(lengths):
        ids[i, :n] = torch.tensor([101] + torch.randint(1000, VOCAB, (n - 2,), generator=gen).tolist() + [102])
        mask[i, :n] = 1
    cand = torch.zeros(batch, vis, D + ANGLE)  # the STOP row (last) stays all zero
    cand[:, : vis - 1, :D] = torch.rand(batch, vis - 1, D, generator=gen)
    heading = torch.rand(batch, vis - 1, 1, generator=gen) * 2 * math.pi - math.pi
    cand[:, : vis - 1, D:] = torch.cat([heading.sin(), heading.cos(), torch.zeros_like(heading), torch.ones_like(heading)], -1).repeat(1, 1, ANGLE // 4)
    return dict(
        ids=ids, lang_mask=mask, cand=cand, vis_mask=torch.ones(batch, vis, dtype=torch.long),
        angle=torch.rand(batch, ANGLE, generator=gen) * 2 - 1,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json")
    ap.add_argument("--seconds", type=float, default=2.5)
    ap.add_argument("--batches", default="1,8,32,64")
    ap.add_argument("--dtype", default="bf16,fp32", help="eager runs: bf16, fp32 or both (comma-separated)")
    ap.add_argument("--compile-dtype", default="bf16", help="torch.compile runs: bf16, fp32 or both")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--candidates", type=int, default=14, help="candidates per step, STOP added")
    ap.add_argument("--state-update", choices=("gru", "direct"), default="gru")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",")]
    eager_dtypes = [d for d in args.dtype.split(",") if d]
    compile_dtypes = [] if args.no_compile else [d for d in args.compile_dtype.split(",") if d]
    for d in eager_dtypes + compile_dtypes:
        if d not in DTYPES:
            ap.error(f"dtype {d!r}: expected bf16 or fp32")
    vis, gru = args.candidates + 1, args.state_update == "gru"

    gen = torch.Generator().manual_seed(0)
    p32 = {n: random_tensor(n, s, gen) for n, s in shapes(gru)}
    params = {"fp32": p32}
    if "bf16" in eager_dtypes + compile_dtypes:
        params["bf16"] = {n: v.to(torch.bfloat16) for n, v in p32.items()}  # model.to(bfloat16)
    step_flops, recompute_flops = step_flops_per_row(vis, gru)
    lang_flops = language_flops_per_row()
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
    config = dict(hidden=H, heads=HEADS, layers=LAYERS, intermediate=INTER, vocab=VOCAB, positions=POS,
                  tokens=TOKENS, candidates=args.candidates, visual_tokens=vis, query_rows=1 + vis,
                  img_feature_dim=D + ANGLE, state_update=args.state_update,
                  parameters=sum(v.numel() for v in p32.values()))
    out = dict(
        torch=torch.__version__, cpu=cpu, threads=args.threads, seconds_per_config=args.seconds,
        shapes=config,
        flops=dict(step_per_row=step_flops, step_language_recompute_per_row=recompute_flops,
                   step_without_recompute_per_row=step_flops - recompute_flops,
                   language_pass_per_row=lang_flops),
        results=[], compile={}, matmul={},
    )
    print(f"torch {torch.__version__}, {cpu}, {args.threads} threads")
    print("config: " + ", ".join(f"{k} {v}" for k, v in config.items()))
    print(f"FLOPs per step per episode: {step_flops / 1e9:.3f} G as upstream computes it, of which "
          f"{recompute_flops / 1e9:.3f} G project the {TOKENS - 1} language rows (q/k/v of every layer); "
          f"{(step_flops - recompute_flops) / 1e9:.3f} G without them (the Rust model's work); "
          f"language pass per instruction: {lang_flops / 1e9:.3f} G", flush=True)

    for name in sorted({*eager_dtypes, *compile_dtypes, "fp32", "bf16"}, reverse=True):
        dt = DTYPES[name]
        a = torch.randn(2048, 2048, generator=gen).to(dt)
        b = torch.randn(2048, 2048, generator=gen).to(dt)
        with torch.inference_mode():
            s, fastest, _ = bench(lambda: torch.mm(a, b), args.seconds)
        out["matmul"][name] = dict(median_gflops=2 * 2048**3 / s / 1e9, best_gflops=2 * 2048**3 / fastest / 1e9)
        print(f"{name} torch.mm 2048^3: {out['matmul'][name]['median_gflops']:.1f} GFLOP/s at the median "
              f"({s * 1e3:.1f} ms), {out['matmul'][name]['best_gflops']:.1f} at the fastest call", flush=True)

    def record(dtype, kind, variant, batch, fn, flops_per_row):
        s, fastest, n = bench(fn, args.seconds)
        r = dict(dtype=dtype, kind=kind, variant=variant, batch=batch, median_ms=s * 1e3, min_ms=fastest * 1e3,
                 iters=n, per_s=batch / s, gflops=flops_per_row * batch / s / 1e9)
        out["results"].append(r)
        print(f"{dtype:4} {kind:8} {variant:24} B={batch:<3} {r['median_ms']:9.2f} ms  {r['per_s']:8.1f} /s"
              f"  {r['gflops']:6.1f} GFLOP/s  ({n} iters)", flush=True)

    data = {bt: inputs(bt, vis, gen) for bt in batches}
    lang_batches = [b for b in (1, 32) if b in batches] or batches[:1]
    modes = {"eager no_grad": torch.no_grad, "eager inference_mode": torch.inference_mode}
    enc = {}
    for name in params:
        p = params[name]
        for bt in batches:
            with torch.no_grad():
                enc[name, bt] = language_pass(p, data[bt]["ids"], data[bt]["lang_mask"])
    step_args = lambda name, bt: (enc[name, bt][:, 0], enc[name, bt], data[bt]["lang_mask"], data[bt]["angle"],
                                  data[bt]["cand"], data[bt]["vis_mask"])
    lang_args = lambda bt: (data[bt]["ids"], data[bt]["lang_mask"])

    for name in eager_dtypes:
        p = params[name]
        for bt in lang_batches:
            for mode, ctx in modes.items():
                with ctx():
                    record(name, "language", mode, bt, lambda: language_pass(p, *lang_args(bt)), lang_flops)
        for bt in batches:
            for mode, ctx in modes.items():
                with ctx():
                    record(name, "step", mode, bt, lambda: step(p, *step_args(name, bt)), step_flops)

    if compile_dtypes:
        import torch._inductor.config as inductor_config

    for name in compile_dtypes:
        p = params[name]
        for variant, freezing in (("compile", False), ("compile+freezing", True)):
            for kind, fn, argf, batch_list, flops in (
                ("language", language_pass, lang_args, lang_batches, lang_flops),
                ("step", step, lambda bt: step_args(name, bt), batches, step_flops),
            ):
                inductor_config.freezing = freezing
                torch._dynamo.reset()
                # Default dynamic: the first batch compiles static, the second recompiles with
                # a dynamic batch that the others reuse (2 compiles per variant and kind).
                compiled = torch.compile(Frozen(fn, p) if freezing else (lambda *a, fn=fn: fn(p, *a)))
                info = out["compile"][f"{name} {kind} {variant}"] = dict(ok=True, compile_s={})
                try:
                    for bt in batch_list:
                        with torch.no_grad():
                            t = time.perf_counter()
                            got = compiled(*argf(bt))
                            info["compile_s"][bt] = time.perf_counter() - t
                            ref = fn(p, *argf(bt))
                            got, ref = (got, ref) if kind == "step" else ((got,), (ref,))
                            err = (ref[0].float() - got[0].float()).abs().max().item()
                            info.setdefault("max_abs_diff", {})[bt] = err
                            what = "state" if kind == "step" else "X"
                            print(f"{name} {kind} {variant}: B={bt} first call (compiles if new) "
                                  f"{info['compile_s'][bt]:.1f} s, max |{what} diff| vs eager {err:.2g}", flush=True)
                            record(name, kind, variant + " no_grad", bt, lambda: compiled(*argf(bt)), flops)
                except Exception as e:  # report, keep the other figures
                    info.update(ok=False, error=f"{type(e).__name__}: {e}"[:2000])
                    print(f"{name} {kind} {variant} failed: {info['error'][:500]}")
                    traceback.print_exc()
    if compile_dtypes:
        inductor_config.freezing = False

    print(f"\nFLOPs per step per episode: {step_flops / 1e9:.3f} G (of which {recompute_flops / 1e9:.3f} G project "
          f"the language rows; {(step_flops - recompute_flops) / 1e9:.3f} G without); language pass per instruction: "
          f"{lang_flops / 1e9:.3f} G")
    print(f"{'':4} {'':8} {'variant':28} {'batch':>5} {'median ms':>10} {'min ms':>9} {'per s':>9} {'GFLOP/s':>8} {'% of mm':>7}")
    for name in DTYPES:
        for kind in ("language", "step"):
            for bt in sorted({r["batch"] for r in out["results"] if r["kind"] == kind and r["dtype"] == name}):
                rows = [r for r in out["results"] if r["kind"] == kind and r["batch"] == bt and r["dtype"] == name]
                eager = [r for r in rows if r["variant"].startswith("eager")]
                if eager:
                    min(eager, key=lambda r: r["median_ms"])["fastest_eager"] = True
                peak = out["matmul"][name]["median_gflops"]
                for r in rows:
                    star = " *" if r.get("fastest_eager") else ""
                    print(f"{name:4} {kind:8} {r['variant'] + star:28} {bt:5} {r['median_ms']:10.2f} {r['min_ms']:9.2f}"
                          f" {r['per_s']:9.1f} {r['gflops']:8.1f} {100 * r['gflops'] / peak:6.0f}%")
    print("(* = the faster eager grad mode at the median; per s = steps/s or instructions/s = batch / median;\n"
          " GFLOP/s and % of mm (the 2048^3 torch.mm of the row's dtype, at its median) at the median)")

    # The peer figures: the best eager and the best compiled variant of each dtype, at the median.
    def best(name, kind, bt, compiled):
        rows = [r for r in out["results"] if r["dtype"] == name and r["kind"] == kind and r["batch"] == bt
                and r["variant"].startswith("compile") == compiled]
        return min(rows, key=lambda r: r["median_ms"]) if rows else None

    columns = [(n, False) for n in eager_dtypes] + [(n, True) for n in compile_dtypes]
    figures = [("step, batch 1 (ms)", "step", 1, "median_ms")] * (1 in batches) + [
        (f"steps/s, batch {bt}", "step", bt, "per_s") for bt in batches if bt != 1
    ] + [(f"language pass, batch {bt} (ms)", "language", bt, "median_ms") for bt in lang_batches if bt == 1]
    head = ["eager " + n if not c else "torch.compile " + n for n, c in columns]
    print("\n| | " + " | ".join(head) + " |\n|---|" + "---:|" * len(head))
    out["summary"] = {}
    for label, kind, bt, key in figures:
        cells = []
        for n, c in columns:
            r = best(n, kind, bt, c)
            cells.append("-" if r is None else f"{r[key]:.1f}")
            if r is not None:
                out["summary"][f"{label} | {head[len(cells) - 1]}"] = dict(value=r[key], variant=r["variant"])
        print(f"| {label} | " + " | ".join(cells) + " |")
    print("(best variant of each column at the median: eager = the faster of no_grad / inference_mode,\n"
          " torch.compile = the faster of default / freezing; the variants are in the table above)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
            f.write("\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
