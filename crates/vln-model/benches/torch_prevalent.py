#!/usr/bin/env python3
"""Reference figure: upstream Recurrent VLN-BERT's PREVALENT navigator in PyTorch, CPU, fp32.

Run by hand from a virtualenv with torch, NEVER from CI or the tests (cargo does not run .py
files under benches/; the Rust counterpart is `cargo bench -p vln-model --bench throughput --
prevalent`):

    /root/torchenv/bin/python crates/vln-model/benches/torch_prevalent.py --threads 2 --json /tmp/torch_prevalent.json

Flags: --threads N (torch.set_num_threads, default 2), --json FILE, --seconds S (timing budget
per configuration, default 2.5), --batches 1,8,32,64, --no-compile.

The model code is that of ../scripts/make_prevalent_fixture.py (a plain-torch re-statement of
upstream's r2r_src/vlnbert/vlnbert_PREVALENT.py, model_PREVALENT.py and agent.py rollout),
imported from its path (it has no import-time side effects) and resized here to PREVALENT:
hidden 768, 12 heads, 9 language + 4 cross-modal (LXRTX) layers, intermediate 3072, vocabulary
30522, D = 2048 + angle 128. Two of its helpers are swapped for upstream's exact ops: every
Linear is F.linear (what nn.Linear runs: one fused addmm, not matmul + add), and the wrapper's
action/vis_lang/state LayerNorms are model_PREVALENT's hand-written BertLayerNorm. Random
weights, eval semantics (no dropout), fp32.

What is timed (median wall time of one call after warm-up, and the fastest call: on a shared
machine the median is noisy, the fastest call is the less disturbed figure):

* step: what agent.py runs per step for PREVALENT: sentence = cat(h_t, X[:, 1:]), the 'visual'
  forward (state token projection, the vision encoder on the 36 candidates + STOP, the 4 LXRTX
  layers, which recompute every cross layer's language keys/values from the 79 language rows
  at every step, as upstream does), pooler, state_proj update, logits masked at padding. 80
  instruction tokens (padded), 37 visual tokens; batch 1, 8, 32, 64; steps/s = batch / median.
  Under torch.no_grad() and torch.inference_mode() (the faster is marked), and torch.compile
  (inductor, default mode, and with inductor freezing: the weights folded as constants) when
  that compiles here (needs a C++ compiler; batch 1 compiles static, batch 8 recompiles with a
  dynamic batch dimension that 32 and 64 reuse).
* language: embeddings + 9 layers + pooler over 80 tokens, batch 1 and 32.
* the fp32 torch.mm peak at 2048^3 on the same threads, for comparison with the FLOP counts.

FLOPs are counted analytically from the shapes: 2*in*out per row of every Linear, 2*Q*K*H for
the scores and for probabilities @ values, 2*K*H for the two attended sums; LayerNorm, softmax,
GELU and other elementwise work are not counted.
"""
import argparse
import importlib.util
import json
import os
import platform
import statistics
import sys
import time
import traceback

import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURE = os.path.join(HERE, "..", "scripts", "make_prevalent_fixture.py")

H, HEADS, LA, VL, INTER, VOCAB, POS, D, ANGLE = 768, 12, 9, 4, 3072, 30522, 512, 2048, 128
TOKENS, CANDS = 80, 36  # instruction padded to 80; 36 candidates + STOP
VIS = CANDS + 1
WRAPPER_LN = ("action_LayerNorm", "vis_lang_LayerNorm", "state_LayerNorm")


def load_model_code():
    sys.dont_write_bytecode = True  # no __pycache__ left in scripts/
    spec = importlib.util.spec_from_file_location("prevalent_fixture", FIXTURE)
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    # The fixture's functions read these module globals at call time: resize to PREVALENT.
    m.H, m.HEADS, m.LA_LAYERS, m.VL_LAYERS, m.INTER = H, HEADS, LA, VL, INTER
    m.VOCAB, m.POS, m.TYPES, m.D, m.ANGLE, m.IMG_DIM = VOCAB, POS, 2, D, ANGLE, D + ANGLE
    m.linear = lambda p, name, x: F.linear(x, p[f"{name}.weight"], p[f"{name}.bias"])
    fixture_ln = m.layer_norm

    def layer_norm(p, name, x):  # model_PREVALENT.BertLayerNorm for the wrapper's three
        if name not in WRAPPER_LN:
            return fixture_ln(p, name, x)
        u = x.mean(-1, keepdim=True)
        s = (x - u).pow(2).mean(-1, keepdim=True)
        return p[f"{name}.weight"] * ((x - u) / torch.sqrt(s + m.EPS)) + p[f"{name}.bias"]

    m.layer_norm = layer_norm
    return m


def step_flops_per_row():
    q, k = VIS + 1, TOKENS - 1  # queries: state + visual tokens; keys: language rows
    lin = lambda i, o, rows: 2 * i * o * rows
    kv = VL * lin(H, H, k) * 2
    per_layer = (
        lin(H, H, q) * 2 + 2 * 2 * q * k * H  # cross: query, output dense; scores, @V
        + lin(H, H, q) * 4 + 2 * 2 * q * q * H  # self: q, k, v, output dense; scores, @V
        + lin(H, INTER, q) + lin(INTER, H, q)  # feed-forward
    )
    total = (
        lin(H + ANGLE, H, 1) + lin(D + ANGLE, H, VIS) + VL * per_layer + kv
        + lin(H, H, 1) + 2 * k * H + 2 * VIS * H + lin(2 * H, H, 1)  # pooler, attended, state_proj
    )
    return total, kv


def language_flops_per_row():
    t = TOKENS
    layer = 4 * 2 * H * H * t + 2 * 2 * t * t * H + 2 * 2 * H * INTER * t
    return LA * layer + 2 * H * H


def bench(fn, seconds, min_iters=3):
    """Median seconds per call of fn, after a warm-up of >= 2 calls (or ~0.3 s)."""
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


def inputs(m, batch, gen):
    lengths = [TOKENS] + torch.randint(20, TOKENS + 1, (batch - 1,), generator=gen).tolist()
    ids = torch.zeros(batch, TOKENS, dtype=torch.long)  # [CLS] words [SEP], padded with 0
    mask = torch.zeros(batch, TOKENS, dtype=torch.long)
    for i, n in enumerate(lengths):
        ids[i, :n] = torch.tensor([101] + torch.randint(1000, VOCAB, (n - 2,), generator=gen).tolist() + [102])
        mask[i, :n] = 1
    cand = torch.zeros(batch, VIS, D + ANGLE)  # the STOP row (last) stays all zero
    cand[:, :CANDS] = torch.rand(batch, CANDS, D + ANGLE, generator=gen)
    return dict(
        ids=ids, lang_mask=mask, cand=cand, vis_mask=torch.ones(batch, VIS, dtype=torch.long),
        angle=torch.rand(batch, ANGLE, generator=gen) * 2 - 1,
    )


def make_step(m, p):
    def step(h_t, X, lang_mask, angle, cand, vis_mask):
        sentence = torch.cat([h_t[:, None], X[:, 1:]], 1)  # agent.py: h_t into the [CLS] slot
        cand[..., :-ANGLE] = F.dropout(cand[..., :-ANGLE], training=False)  # drop_env (eval)
        new, logit = m.visual_pass(p, sentence[:, 0], sentence, lang_mask, angle, cand, vis_mask)
        return new, logit.masked_fill(vis_mask == 0, -float("inf"))

    return step


class Frozen(torch.nn.Module):
    """The weights as parameters of a module, so inductor freezing can fold them."""

    def __init__(self, m, p):
        super().__init__()
        self.m, self.names = m, list(p)
        self.w = torch.nn.ParameterList([torch.nn.Parameter(v, requires_grad=False) for v in p.values()])

    def forward(self, *a):
        return make_step(self.m, dict(zip(self.names, self.w)))(*a)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json")
    ap.add_argument("--seconds", type=float, default=2.5)
    ap.add_argument("--batches", default="1,8,32,64")
    ap.add_argument("--no-compile", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batches.split(",")]

    m = load_model_code()
    gen = torch.Generator().manual_seed(0)
    p = {n: m.random_tensor(n, s, gen) for n, s in m.wrapper_shapes(gru=False)}
    step_flops, kv_flops = step_flops_per_row()
    lang_flops = language_flops_per_row()
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
    out = dict(
        torch=torch.__version__, cpu=cpu, threads=args.threads, seconds_per_config=args.seconds,
        shapes=dict(hidden=H, heads=HEADS, la_layers=LA, vl_layers=VL, intermediate=INTER, vocab=VOCAB,
                    tokens=TOKENS, visual_tokens=VIS, img_feature_dim=D + ANGLE),
        flops=dict(step_per_row=step_flops, step_language_kv_recompute_per_row=kv_flops,
                   language_pass_per_row=lang_flops),
        results=[], compile={},
    )
    print(f"torch {torch.__version__}, {cpu}, {args.threads} threads")

    a, b = torch.randn(2048, 2048, generator=gen), torch.randn(2048, 2048, generator=gen)
    with torch.inference_mode():
        s, fastest, _ = bench(lambda: torch.mm(a, b), args.seconds)
    out["matmul_peak_gflops"] = 2 * 2048**3 / s / 1e9  # at the median; best call below
    out["matmul_best_gflops"] = 2 * 2048**3 / fastest / 1e9
    print(f"fp32 torch.mm 2048^3: {out['matmul_peak_gflops']:.1f} GFLOP/s at the median ({s * 1e3:.1f} ms), "
          f"{out['matmul_best_gflops']:.1f} at the fastest call", flush=True)

    def record(kind, variant, batch, fn, flops_per_row):
        s, fastest, n = bench(fn, args.seconds)
        r = dict(kind=kind, variant=variant, batch=batch, median_ms=s * 1e3, min_ms=fastest * 1e3, iters=n,
                 per_s=batch / s, gflops=flops_per_row * batch / s / 1e9)
        out["results"].append(r)
        print(f"{kind:8} {variant:24} B={batch:<3} {r['median_ms']:9.2f} ms  {r['per_s']:8.1f} /s"
              f"  {r['gflops']:6.1f} GFLOP/s  ({n} iters)", flush=True)

    modes = {"eager no_grad": torch.no_grad, "eager inference_mode": torch.inference_mode}
    data = {bt: inputs(m, bt, gen) for bt in batches}
    enc = {}
    for bt in batches:
        with torch.no_grad():
            enc[bt] = m.language_pass(p, data[bt]["ids"], data[bt]["lang_mask"])
    for bt in [b for b in (1, 32) if b in batches] or batches[:1]:
        for name, ctx in modes.items():
            with ctx():
                record("language", name, bt, lambda: m.language_pass(p, data[bt]["ids"], data[bt]["lang_mask"]), lang_flops)

    step = make_step(m, p)
    args_of = lambda bt: (enc[bt][0], enc[bt][1], data[bt]["lang_mask"], data[bt]["angle"], data[bt]["cand"], data[bt]["vis_mask"])
    for bt in batches:
        for name, ctx in modes.items():
            with ctx():
                record("step", name, bt, lambda: step(*args_of(bt)), step_flops)

    if not args.no_compile:
        import torch._inductor.config as inductor_config

        for variant, freezing in (("compile", False), ("compile+freezing", True)):
            inductor_config.freezing = freezing
            torch._dynamo.reset()
            # Default dynamic: B=1 compiles static, B=8 recompiles with a dynamic batch that
            # B=32, 64 reuse (2 compiles per variant; the whole run stays ~5 min).
            fn = torch.compile(Frozen(m, p) if freezing else step)
            info = out["compile"][variant] = dict(ok=True, compile_s={})
            try:
                for bt in batches:
                    with torch.no_grad():
                        t = time.perf_counter()
                        ref, got = step(*args_of(bt)), fn(*args_of(bt))
                        info["compile_s"][bt] = time.perf_counter() - t
                        err = (ref[0] - got[0]).abs().max().item()
                        info.setdefault("max_abs_diff_state", {})[bt] = err
                        print(f"{variant}: B={bt} first call (compiles if new) {info['compile_s'][bt]:.1f} s, "
                              f"max |state diff| vs eager {err:.2g}", flush=True)
                        record("step", variant + " no_grad", bt, lambda: fn(*args_of(bt)), step_flops)
            except Exception as e:  # report, keep the eager figures
                info.update(ok=False, error=f"{type(e).__name__}: {e}"[:2000])
                print(f"{variant} failed: {info['error'][:500]}")
                traceback.print_exc()

    print(f"\nFLOPs per step per episode: {step_flops / 1e9:.3f} G (of which {kv_flops / 1e9:.3f} G recompute "
          f"the language keys/values); language pass per instruction: {lang_flops / 1e9:.3f} G")
    print(f"{'':8} {'variant':28} {'batch':>5} {'median ms':>10} {'min ms':>9} {'per s':>9} {'GFLOP/s':>8} {'% of mm':>7}")
    for kind in ("language", "step"):
        for bt in sorted({r["batch"] for r in out["results"] if r["kind"] == kind}):
            rows = [r for r in out["results"] if r["kind"] == kind and r["batch"] == bt]
            best_eager = min((r for r in rows if r["variant"].startswith("eager")), key=lambda r: r["median_ms"])
            best_eager["fastest_eager"] = True
            for r in rows:
                star = " *" if r.get("fastest_eager") else ""
                print(f"{kind:8} {r['variant'] + star:28} {bt:5} {r['median_ms']:10.2f} {r['min_ms']:9.2f} {r['per_s']:9.1f}"
                      f" {r['gflops']:8.1f} {100 * r['gflops'] / out['matmul_peak_gflops']:6.0f}%")
    print("(* = the faster eager grad mode at the median; per s = steps/s or instructions/s = batch / median;\n"
          " GFLOP/s and % of mm (the 2048^3 torch.mm at its median) at the median)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
            f.write("\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
