#!/usr/bin/env python3
"""Parity fixture for the PREVALENT (two-stream) Recurrent VLN-BERT navigator.

A plain-torch re-statement, written for this project, of what upstream Recurrent-VLN-BERT
(github.com/YicongHong/Recurrent-VLN-BERT: r2r_src/vlnbert/vlnbert_PREVALENT.py,
r2r_src/model_PREVALENT.py, r2r_src/agent.py `rollout`) computes when agent.py drives the
PREVALENT model in eval mode (no dropout), at a small size with seeded random weights (every
LayerNorm's weight and bias randomised too), under upstream's state_dict names. Torch is not
used by CI or the Rust tests: this script was run by hand and its outputs are committed.

Run (from the repository root; written with torch 2.15.0, Python 3.11, CPU, one thread):

    /root/torchenv/bin/python crates/vln-model/scripts/make_prevalent_fixture.py

It re-runs to the same bytes (every file; checked by running it twice).

Size: hidden 32, 4 heads (head size 8), la_layers 2, vl_layers 2, intermediate 64, vocabulary
120, 40 positions, 2 token types, D = 16 visual + angle 8 (img_feature_dim 24), LayerNorm eps
1e-12, exact-erf GELU, -10000 on masked attention scores, critic H -> 16 -> 1.

What is computed (upstream's semantics, restated):

* language pass, once per episode: BERT embeddings (word + position + token type 0, LayerNorm)
  then `lalayer` (BERT layers with the padding mask); X = the sequence output; the initial
  state h_0 = pooled [CLS] = tanh(pooler.dense(X[:, 0])).
* every step t (PREVALENT feeds the pooled state from t = 0):
  sentence = cat(h_t, X[:, 1:]); s = action_LayerNorm(tanh(action_state_project.0(
  cat(h_t, angle(heading, elevation))))); text = cat(s, X[:, 1:]) with the language mask;
  V0 = vision_encoder: visn_layer_norm(visn_fc(cand)), cand = [feature ; angle(cand heading,
  cand elevation)] per candidate, then the STOP row (all D + 8 zeros), padded with zero rows
  to the batch's largest count (vis_mask 0). Per `addlayer` (LXRTXLayer): q = cat(text[:, 0],
  V); q = visual_attention(q over the language rows text[:, 1:], language mask) (BertXAttention:
  att.{query,key,value}, output.dense + residual + LayerNorm); q = visn_self_att(q over q,
  mask cat(lang_mask[0], vis_mask)); q = visn_output(visn_inter(q), q); the state row
  becomes text[:, 0], the rest V. The language rows never change; `lang_self_att`,
  `lang_inter` and `lang_output` are in the state_dict but not used. Of the last layer:
  language scores = the cross-attention scores of the state query over the language keys,
  visual scores = the self-attention scores of the state query over the candidate keys (both
  with the mask added, before softmax), each averaged over heads. logit = visual scores;
  h = pooler(text[:, 0]) (tanh(pooler.dense)); attended_language = softmax(language scores) .
  X[:, 1:]; attended_visual = softmax(visual scores) . V0; state' = state_LayerNorm(
  state_proj(cat(h, vis_lang_LayerNorm(attended_language * attended_visual)))).
  Logits at padding -> -inf, probabilities = softmax over candidates + STOP.
* `direct` (upstream): h_{t+1} = state'. `gru` (GRVLN-BERT): h_{t+1} = state_gru(input =
  state', hidden = h_t), torch.nn.GRUCell(H, H) at the wrapper's top level (`state_gru.*`).
* the wrapper's `img_projection` and `cand_LayerNorm` exist in upstream's PREVALENT wrapper
  but its forward never uses them (the vision encoder projects the candidates): they are in
  the checkpoint, random, and must not affect the result.
* critic (`state2value.{0,3}`, Linear(32, 16) / ReLU / Linear(16, 1)): its value of the
  state after each step is recorded as `critic_value`.

The 3 episodes run as one batch, as upstream batches them: instructions of different lengths
padded with id 0 to a common length (mask 0), candidate counts that differ per episode and step
(0 to 5 candidates + STOP), padded to the batch max. Every episode runs all 4 steps (STOP or
not); the inputs of every step come from a seeded generator and do not depend on the action,
which is recorded (argmax) only. All inputs (features, headings, elevations) are float32
values, so the Rust side sees exactly the same numbers.

Precision: the weights are float32 (as upstream); the model is run in float32 AND in float64
(the float32 weights widened), and the FLOAT64 results are the expected values (the float32
run's largest differences are printed). The batched float64 result is also checked against
each episode run alone (padding must not change anything).

The optimizer states in the checkpoints are real torch.optim.AdamW state_dicts after one
step (gradient of a loss over the rollout) taken on a copy of the parameters: the saved
weights are the ones before that step, so both variants share every weight but `state_gru`,
and the pre-training file holds the same backbone. Parameters the forward does not use have
no optimizer state, as in upstream training; in `gru` the backbone (`vln_bert.*`) was frozen
for that step (only the wrapper's layers and `state_gru` have state), which keeps it small.

Writes, under crates/vln-model/tests/fixtures/prevalent/:

  direct/best_val_unseen, gru/best_val_unseen   upstream agent checkpoint (agent.py
      Seq2SeqAgent.save), torch.save ZIP: {'vln_bert': {'epoch': 12, 'state_dict': ...,
      'optimizer': ...}, 'critic': {'epoch': 12, 'state_dict': {'state2value.0.weight', ...},
      'optimizer': ...}}
  direct/expected.json, gru/expected.json       the inputs and the float64 results (schema
      in the JSON's "schema" entry and in the project notes)
  pretrained/pytorch_model.bin                 the PREVALENT pre-training layout upstream
      loads with from_pretrained, torch.save ZIP of a flat dict: `bert.`-prefixed backbone
      (`bert.embeddings.*`, `bert.lalayer.N.*`, `bert.addlayer.N.*`, `bert.vision_encoder.*`,
      `bert.pooler.*`) with the same weights, plus pre-training heads to ignore
      (`cls.predictions.transform.dense`, `cls.predictions.transform.LayerNorm`,
      `cls.predictions.bias`, `cls.seq_relationship`)
"""
import collections
import copy
import json
import math
import os
import struct

import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "tests", "fixtures", "prevalent")

H, HEADS, LA_LAYERS, VL_LAYERS, INTER = 32, 4, 2, 2, 64
VOCAB, POS, TYPES, D, ANGLE = 120, 40, 2, 16, 8
IMG_DIM = D + ANGLE
EPS, MASK_VALUE, CRITIC_HIDDEN = 1e-12, -10000.0, 16
CLS, SEP, PAD = 101, 102, 0
EPOCH = 12

# Instruction lengths with [CLS] and [SEP]; candidate counts [step][episode].
LENGTHS = [12, 7, 19]
CANDIDATES = [[3, 5, 2], [0, 1, 4], [5, 4, 0], [2, 0, 3]]


# ----------------------------------------------------------------------------------------
# Names and shapes, in upstream's module registration order
# ----------------------------------------------------------------------------------------


def backbone_shapes():
    """VLNBert (vlnbert_PREVALENT.py) parameters, without a prefix."""
    v = []

    def lin(p, i, o):
        v.append((f"{p}.weight", (o, i)))
        v.append((f"{p}.bias", (o,)))

    def ln(p):
        v.append((f"{p}.weight", (H,)))
        v.append((f"{p}.bias", (H,)))

    def attention(p):  # BertAttention: self.{query,key,value} + output.{dense,LayerNorm}
        for n in ("query", "key", "value"):
            lin(f"{p}.self.{n}", H, H)
        lin(f"{p}.output.dense", H, H)
        ln(f"{p}.output.LayerNorm")

    v.append(("embeddings.word_embeddings.weight", (VOCAB, H)))
    v.append(("embeddings.position_embeddings.weight", (POS, H)))
    v.append(("embeddings.token_type_embeddings.weight", (TYPES, H)))
    ln("embeddings.LayerNorm")
    lin("pooler.dense", H, H)
    for l in range(LA_LAYERS):
        p = f"lalayer.{l}"
        attention(f"{p}.attention")
        lin(f"{p}.intermediate.dense", H, INTER)
        lin(f"{p}.output.dense", INTER, H)
        ln(f"{p}.output.LayerNorm")
    for l in range(VL_LAYERS):
        p = f"addlayer.{l}"
        for side in ("lang", "visn"):
            attention(f"{p}.{side}_self_att")
            lin(f"{p}.{side}_inter.dense", H, INTER)
            lin(f"{p}.{side}_output.dense", INTER, H)
            ln(f"{p}.{side}_output.LayerNorm")
        for n in ("query", "key", "value"):
            lin(f"{p}.visual_attention.att.{n}", H, H)
        lin(f"{p}.visual_attention.output.dense", H, H)
        ln(f"{p}.visual_attention.output.LayerNorm")
    lin("vision_encoder.visn_fc", IMG_DIM, H)
    v.append(("vision_encoder.visn_layer_norm.weight", (H,)))
    v.append(("vision_encoder.visn_layer_norm.bias", (H,)))
    return v


def wrapper_shapes(gru):
    """model_PREVALENT.py VLNBERT.state_dict() names (+ state_gru for GRVLN-BERT)."""
    v = [(f"vln_bert.{n}", s) for n, s in backbone_shapes()]
    v += [
        ("action_state_project.0.weight", (H, H + ANGLE)),
        ("action_state_project.0.bias", (H,)),
        ("action_LayerNorm.weight", (H,)),
        ("action_LayerNorm.bias", (H,)),
        ("img_projection.weight", (H, IMG_DIM)),
        ("img_projection.bias", (H,)),
        ("cand_LayerNorm.weight", (H,)),
        ("cand_LayerNorm.bias", (H,)),
        ("vis_lang_LayerNorm.weight", (H,)),
        ("vis_lang_LayerNorm.bias", (H,)),
        ("state_proj.weight", (H, 2 * H)),
        ("state_proj.bias", (H,)),
        ("state_LayerNorm.weight", (H,)),
        ("state_LayerNorm.bias", (H,)),
    ]
    if gru:
        v += [
            ("state_gru.weight_ih", (3 * H, H)),
            ("state_gru.weight_hh", (3 * H, H)),
            ("state_gru.bias_ih", (3 * H,)),
            ("state_gru.bias_hh", (3 * H,)),
        ]
    return v


CRITIC_SHAPES = [
    ("state2value.0.weight", (CRITIC_HIDDEN, H)),
    ("state2value.0.bias", (CRITIC_HIDDEN,)),
    ("state2value.3.weight", (1, CRITIC_HIDDEN)),
    ("state2value.3.bias", (1,)),
]


def random_tensor(name, shape, gen):
    if "LayerNorm" in name or "layer_norm" in name:
        if name.endswith("weight"):
            return 1.0 + 0.5 * (torch.rand(shape, generator=gen) - 0.5)
        return 0.2 * torch.randn(shape, generator=gen)
    if "embeddings" in name:
        return torch.randn(shape, generator=gen) * (1.0 if "word" in name else 0.5)
    if name.endswith("bias") or name.endswith("bias_ih") or name.endswith("bias_hh"):
        return 0.1 * torch.randn(shape, generator=gen)
    scale = 2.5 if name.endswith(("query.weight", "key.weight")) else 1.0  # livelier softmaxes
    return torch.randn(shape, generator=gen) * scale / math.sqrt(shape[1])


# ----------------------------------------------------------------------------------------
# The forward pass, written over a dict of named tensors (any float dtype)
# ----------------------------------------------------------------------------------------


def linear(p, name, x):
    return x @ p[f"{name}.weight"].T + p[f"{name}.bias"]


def layer_norm(p, name, x):
    return F.layer_norm(x, (H,), p[f"{name}.weight"], p[f"{name}.bias"], EPS)


def gelu(x):
    return x * 0.5 * (1.0 + torch.erf(x / math.sqrt(2.0)))


def additive_mask(mask01, dtype):
    """[B, K] of 1 (keep) / 0 (pad) -> [B, 1, 1, K] of 0 / -10000."""
    return ((1.0 - mask01.to(dtype)) * MASK_VALUE)[:, None, None, :]


def heads(x):
    b, n, _ = x.shape
    return x.view(b, n, HEADS, H // HEADS).permute(0, 2, 1, 3)


def attend(p, qkv, queries, context, mask):
    """Multi-head attention; returns (context [B, Q, H], scores with the mask [B, h, Q, K])."""
    q = heads(linear(p, f"{qkv}.query", queries))
    k = heads(linear(p, f"{qkv}.key", context))
    v = heads(linear(p, f"{qkv}.value", context))
    scores = q @ k.transpose(-1, -2) / math.sqrt(H // HEADS) + mask
    out = torch.softmax(scores, dim=-1) @ v
    b, _, n, _ = out.shape
    return out.permute(0, 2, 1, 3).reshape(b, n, H), scores


def dense_residual_norm(p, name, x, residual):
    return layer_norm(p, f"{name}.LayerNorm", linear(p, f"{name}.dense", x) + residual)


def bert_attention(p, name, x, mask):
    ctx, scores = attend(p, f"{name}.self", x, x, mask)
    return dense_residual_norm(p, f"{name}.output", ctx, x), scores


def feed_forward(p, inter, output, x):
    return dense_residual_norm(p, output, gelu(linear(p, f"{inter}.dense", x)), x)


def language_pass(p, ids, mask):
    """ids, mask [B, T] -> (h_0 [B, H], X [B, T, H])."""
    b, t = ids.shape
    e = "vln_bert.embeddings"
    x = (
        p[f"{e}.word_embeddings.weight"][ids]
        + p[f"{e}.position_embeddings.weight"][torch.arange(t)][None]
        + p[f"{e}.token_type_embeddings.weight"][torch.zeros_like(ids)]
    )
    x = layer_norm(p, f"{e}.LayerNorm", x)
    m = additive_mask(mask, x.dtype)
    for l in range(LA_LAYERS):
        n = f"vln_bert.lalayer.{l}"
        x, _ = bert_attention(p, f"{n}.attention", x, m)
        x = feed_forward(p, f"{n}.intermediate", f"{n}.output", x)
    pooled = torch.tanh(linear(p, "vln_bert.pooler.dense", x[:, 0]))
    return pooled, x


def angle_feature(heading, elevation, dtype):
    h = torch.as_tensor(heading, dtype=dtype)
    e = torch.as_tensor(elevation, dtype=dtype)
    return torch.stack([torch.sin(h), torch.cos(h), torch.sin(e), torch.cos(e)], -1).repeat(
        *([1] * h.dim()), ANGLE // 4
    )


def visual_pass(p, h_t, X, lang_mask, agent_angle, cand, vis_mask):
    """One step: (state' [B, H], logit [B, C]) as model_PREVALENT.VLNBERT 'visual'."""
    s = torch.tanh(linear(p, "action_state_project.0", torch.cat([h_t, agent_angle], -1)))
    s = layer_norm(p, "action_LayerNorm", s)
    text = torch.cat([s[:, None], X[:, 1:]], 1)
    lang_rows = text[:, 1:]
    m_lang = additive_mask(lang_mask[:, 1:], text.dtype)
    m_state_vis = additive_mask(torch.cat([lang_mask[:, :1], vis_mask], -1), text.dtype)

    v0 = linear(p, "vln_bert.vision_encoder.visn_fc", cand)
    v0 = F.layer_norm(
        v0,
        (H,),
        p["vln_bert.vision_encoder.visn_layer_norm.weight"],
        p["vln_bert.vision_encoder.visn_layer_norm.bias"],
        EPS,
    )
    state, vis = text[:, 0], v0
    for l in range(VL_LAYERS):
        n = f"vln_bert.addlayer.{l}"
        q = torch.cat([state[:, None], vis], 1)
        ctx, lang_scores = attend(p, f"{n}.visual_attention.att", q, lang_rows, m_lang)
        q = dense_residual_norm(p, f"{n}.visual_attention.output", ctx, q)
        q, self_scores = bert_attention(p, f"{n}.visn_self_att", q, m_state_vis)
        q = feed_forward(p, f"{n}.visn_inter", f"{n}.visn_output", q)
        state, vis = q[:, 0], q[:, 1:]
    language_scores = lang_scores[:, :, 0, :].mean(1)  # [B, T-1]
    visual_scores = self_scores[:, :, 0, 1:].mean(1)  # [B, C]
    pooled = torch.tanh(linear(p, "vln_bert.pooler.dense", state))
    att_lang = (torch.softmax(language_scores, -1)[..., None] * X[:, 1:]).sum(1)
    att_vis = (torch.softmax(visual_scores, -1)[..., None] * v0).sum(1)
    vis_lang = layer_norm(p, "vis_lang_LayerNorm", att_lang * att_vis)
    new = layer_norm(p, "state_LayerNorm", linear(p, "state_proj", torch.cat([pooled, vis_lang], -1)))
    return new, visual_scores


def gru_cell(p, x, h):
    gi = x @ p["state_gru.weight_ih"].T + p["state_gru.bias_ih"]
    gh = h @ p["state_gru.weight_hh"].T + p["state_gru.bias_hh"]
    ir, iz, inn = gi.chunk(3, -1)
    hr, hz, hn = gh.chunk(3, -1)
    r = torch.sigmoid(ir + hr)
    z = torch.sigmoid(iz + hz)
    n = torch.tanh(inn + r * hn)
    return (1 - z) * n + z * h


def critic(c, x):
    return linear(c, "state2value.3", torch.relu(linear(c, "state2value.0", x))).squeeze(-1)


# ----------------------------------------------------------------------------------------
# Episodes
# ----------------------------------------------------------------------------------------


def f32(x):
    """A Python float that is exactly a float32 value."""
    return struct.unpack("<f", struct.pack("<f", float(x)))[0]


def make_episodes(gen):
    episodes = []
    for e, length in enumerate(LENGTHS):
        words = torch.randint(3, 100, (length - 2,), generator=gen).tolist()
        steps = []
        for t in range(len(CANDIDATES)):
            n = CANDIDATES[t][e]
            cands = []
            for _ in range(n):
                cands.append(
                    {
                        "feature": [f32(v) for v in torch.rand(D, generator=gen) * 2.0],
                        "heading": f32((torch.rand(1, generator=gen).item() - 0.5) * 2 * math.pi),
                        "elevation": f32((torch.rand(1, generator=gen).item() - 0.5) * 1.2),
                    }
                )
            steps.append(
                {
                    "heading": f32(torch.rand(1, generator=gen).item() * 2 * math.pi),
                    "elevation": f32((torch.rand(1, generator=gen).item() - 0.5) * 0.6),
                    "candidates": cands,
                }
            )
        episodes.append({"token_ids": [CLS] + words + [SEP], "steps": steps})
    return episodes


def rollout(p, c, episodes, variant, dtype):
    """Runs the episodes as one batch, as agent.py rollout does (eval). Returns per episode:
    initial state and per step logits, probabilities, action, state, critic value."""
    b = len(episodes)
    t_max = max(len(ep["token_ids"]) for ep in episodes)
    ids = torch.full((b, t_max), PAD, dtype=torch.long)
    lang_mask = torch.zeros((b, t_max), dtype=torch.long)
    for i, ep in enumerate(episodes):
        ids[i, : len(ep["token_ids"])] = torch.tensor(ep["token_ids"])
        lang_mask[i, : len(ep["token_ids"])] = 1
    h_t, X = language_pass(p, ids, lang_mask)
    out = [{"initial_state": h_t[i], "steps": []} for i in range(b)]
    for t in range(len(episodes[0]["steps"])):
        steps = [ep["steps"][t] for ep in episodes]
        lens = [len(s["candidates"]) + 1 for s in steps]  # + STOP
        cand = torch.zeros((b, max(lens), IMG_DIM), dtype=dtype)
        vis_mask = torch.zeros((b, max(lens)), dtype=torch.long)
        for i, s in enumerate(steps):
            for j, cc in enumerate(s["candidates"]):
                cand[i, j, :D] = torch.tensor(cc["feature"], dtype=dtype)
                cand[i, j, D:] = angle_feature(cc["heading"], cc["elevation"], dtype)
            vis_mask[i, : lens[i]] = 1  # the STOP row stays all zero
        agent_angle = torch.stack([angle_feature(s["heading"], s["elevation"], dtype) for s in steps])
        new, logit = visual_pass(p, h_t, X, lang_mask, agent_angle, cand, vis_mask)
        logit = logit.masked_fill(vis_mask == 0, -float("inf"))
        probs = torch.softmax(logit, -1)
        h_t = new if variant == "direct" else gru_cell(p, new, h_t)
        value = critic(c, h_t)
        for i in range(b):
            out[i]["steps"].append(
                {
                    "logits": logit[i, : lens[i]],
                    "probabilities": probs[i, : lens[i]],
                    "action": int(probs[i, : lens[i]].argmax()),
                    "state": h_t[i],
                    "critic_value": value[i],
                }
            )
    return out


def to_dtype(p, dtype):
    return {k: v.detach().to(dtype) for k, v in p.items()}


def max_diff(a, b):
    worst = 0.0
    for ea, eb in zip(a, b):
        worst = max(worst, (ea["initial_state"].double() - eb["initial_state"].double()).abs().max().item())
        for sa, sb in zip(ea["steps"], eb["steps"]):
            for k in ("logits", "probabilities", "state"):
                worst = max(worst, (sa[k].double() - sb[k].double()).abs().max().item())
    return worst


def adamw_state(named, loss_fn, trainable=lambda name: True):
    """A real AdamW state_dict after one step on copies of the parameters (those `trainable`
    rejects are frozen: no gradient, so no optimizer state)."""
    params = [torch.nn.Parameter(v.clone(), requires_grad=trainable(n)) for n, v in named.items()]
    live = dict(zip(named.keys(), params))
    opt = torch.optim.AdamW(params, lr=2e-5, weight_decay=0.01)
    loss_fn(live).backward()
    opt.step()
    return opt.state_dict()


def main():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(7)

    base = collections.OrderedDict(
        (n, random_tensor(n, s, gen)) for n, s in wrapper_shapes(gru=True)
    )
    critic_sd = collections.OrderedDict((n, random_tensor(n, s, gen)) for n, s in CRITIC_SHAPES)
    heads_sd = collections.OrderedDict(
        (n, random_tensor(n, s, gen))
        for n, s in [
            ("cls.predictions.transform.dense.weight", (H, H)),
            ("cls.predictions.transform.dense.bias", (H,)),
            ("cls.predictions.transform.LayerNorm.weight", (H,)),
            ("cls.predictions.transform.LayerNorm.bias", (H,)),
            ("cls.predictions.bias", (VOCAB,)),
            ("cls.seq_relationship.weight", (2, H)),
            ("cls.seq_relationship.bias", (2,)),
        ]
    )
    episodes = make_episodes(gen)

    # The GRU in gru_cell is torch.nn.GRUCell.
    cell = torch.nn.GRUCell(H, H).double()
    with torch.no_grad():
        for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(cell, k).copy_(base[f"state_gru.{k}"])
    x, h = torch.randn(3, H, generator=gen).double(), torch.randn(3, H, generator=gen).double()
    assert torch.allclose(cell(x, h), gru_cell(to_dtype(base, torch.float64), x, h), atol=1e-14)

    schema = {
        "config": "the model's sizes and constants",
        "checkpoint": "the agent checkpoint beside this file",
        "episodes[].token_ids": "the instruction, unpadded: [CLS] words [SEP] (padding id 0 in the batch)",
        "episodes[].initial_state": "h_0 = pooled [CLS] of the language pass (H floats)",
        "episodes[].steps[].heading, elevation": "the agent's, for the state token's angle feature",
        "episodes[].steps[].candidates[]": "feature (D floats), heading and elevation (fed to the "
        "candidate's angle feature as they are); STOP is not listed (all-zero row, last)",
        "episodes[].steps[].logits": "over candidates + STOP (STOP last), unpadded",
        "episodes[].steps[].probabilities": "softmax of logits",
        "episodes[].steps[].action": "argmax of probabilities (not fed back: inputs are fixed)",
        "episodes[].steps[].state": "h_{t+1}, the state after the step (H floats)",
        "episodes[].steps[].critic_value": "critic(h_{t+1})",
    }
    for variant in ("direct", "gru"):
        gru = variant == "gru"
        names = [n for n, _ in wrapper_shapes(gru)]
        sd32 = collections.OrderedDict((n, base[n].clone()) for n in names)
        p64, c64 = to_dtype(sd32, torch.float64), to_dtype(critic_sd, torch.float64)
        res64 = rollout(p64, c64, episodes, variant, torch.float64)
        res32 = rollout(sd32, critic_sd, episodes, variant, torch.float32)
        alone = [rollout(p64, c64, [ep], variant, torch.float64)[0] for ep in episodes]
        assert max_diff(res64, alone) < 1e-12, "padding changed the result"
        print(f"{variant}: float32 vs float64 max |diff| {max_diff(res32, res64):.3g}")

        def model_loss(live):
            r = rollout(live, critic_sd, episodes, variant, torch.float32)
            return sum(
                -torch.log(s["probabilities"][s["action"]]) for e in r for s in e["steps"]
            )

        def critic_loss(live):
            r = rollout(sd32, live, episodes, variant, torch.float32)
            return sum((s["critic_value"] - 1.0) ** 2 for e in r for s in e["steps"])

        checkpoint = {
            "vln_bert": {
                "epoch": EPOCH,
                "state_dict": sd32,
                # gru: the backbone frozen, only the wrapper's own layers trained (as when a
                # GRU is trained on top of an upstream model); keeps the fixture small.
                "optimizer": adamw_state(
                    sd32, model_loss, (lambda n: not n.startswith("vln_bert.")) if gru else (lambda n: True)
                ),
            },
            "critic": {
                "epoch": EPOCH,
                "state_dict": collections.OrderedDict((k, v.clone()) for k, v in critic_sd.items()),
                "optimizer": adamw_state(critic_sd, critic_loss),
            },
        }
        d = os.path.join(OUT, variant)
        os.makedirs(d, exist_ok=True)
        torch.save(checkpoint, os.path.join(d, "best_val_unseen"))

        floats = lambda t: [float(v) for v in t.reshape(-1)]
        expected = {
            "description": "PREVALENT Recurrent VLN-BERT parity fixture "
            "(scripts/make_prevalent_fixture.py): float64 forward of the float32 weights "
            "in best_val_unseen, as agent.py rollout drives the model in eval mode",
            "variant": variant,
            "precision": "float64 (weights are float32)",
            "checkpoint": "best_val_unseen",
            "schema": schema,
            "config": {
                "hidden_size": H,
                "num_attention_heads": HEADS,
                "la_layers": LA_LAYERS,
                "vl_layers": VL_LAYERS,
                "intermediate_size": INTER,
                "vocab_size": VOCAB,
                "max_position_embeddings": POS,
                "type_vocab_size": TYPES,
                "visual_feature_size": D,
                "angle_feature_size": ANGLE,
                "img_feature_dim": IMG_DIM,
                "critic_hidden_size": CRITIC_HIDDEN,
                "layer_norm_eps": EPS,
                "mask_value": MASK_VALUE,
                "hidden_act": "gelu (exact erf)",
                "state_update": variant,
                "cls_id": CLS,
                "sep_id": SEP,
                "pad_id": PAD,
            },
            "episodes": [
                {
                    "token_ids": ep["token_ids"],
                    "initial_state": floats(r["initial_state"]),
                    "steps": [
                        {
                            "heading": s["heading"],
                            "elevation": s["elevation"],
                            "candidates": s["candidates"],
                            "logits": floats(o["logits"]),
                            "probabilities": floats(o["probabilities"]),
                            "action": o["action"],
                            "state": floats(o["state"]),
                            "critic_value": float(o["critic_value"]),
                        }
                        for s, o in zip(ep["steps"], r["steps"])
                    ],
                }
                for ep, r in zip(episodes, res64)
            ],
        }
        with open(os.path.join(d, "expected.json"), "w") as f:
            json.dump(expected, f, indent=1)
            f.write("\n")

    pre = collections.OrderedDict()
    for n, _ in backbone_shapes():
        pre[f"bert.{n}"] = base[f"vln_bert.{n}"].clone()
    pre.update(heads_sd)
    d = os.path.join(OUT, "pretrained")
    os.makedirs(d, exist_ok=True)
    torch.save(pre, os.path.join(d, "pytorch_model.bin"))

    total = 0
    for root, _, files in sorted(os.walk(OUT)):
        for name in sorted(files):
            size = os.path.getsize(os.path.join(root, name))
            total += size
            print(f"{size:>9}  {os.path.relpath(os.path.join(root, name), OUT)}")
    print(f"{total:>9}  total")


if __name__ == "__main__":
    main()
