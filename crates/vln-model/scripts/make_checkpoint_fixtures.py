#!/usr/bin/env python3
"""Checkpoint fixtures written by real torch.save, for tests/checkpoint_file.rs.

Builds a TINY single-stream Recurrent VLN-BERT (hidden 32, 2 layers, intermediate 64,
vocabulary 120, 40 positions, D = 16 visual, angle 8) out of real torch.nn modules named as
upstream's VLNBERT wrapper names them (so `state_dict()` gives exactly the reference names
of tests/import.rs `reference_shapes`, plus BERT's int64 `embeddings.position_ids` buffer
and torch's `_metadata`), with seeded random weights (LayerNorms included), takes one real
AdamW step on it and on a small critic, and saves it in every format and layout
src/checkpoint_file.rs reads. Torch is not used by CI or the Rust tests: this script was run
by hand, once, and its outputs are committed.

Run (from the repository root; written with torch 2.15.0 and safetensors 0.8.0, Python
3.11, CPU):

    /root/torchenv/bin/python crates/vln-model/scripts/make_checkpoint_fixtures.py

Writes crates/vln-model/tests/fixtures/checkpoints/:

  state_dict.pth                 bare state_dict, torch.save ZIP
  state_dict_legacy.pt           the same, legacy format (_use_new_zipfile_serialization=False)
  checkpoint.bin                 {'state_dict': sd, 'epoch': 3}, ZIP
  best_val_unseen                upstream agent checkpoint (agent.py Seq2SeqAgent.save), ZIP,
                                 no extension: {'vln_bert': {'epoch': 5, 'state_dict': sd,
                                 'optimizer': AdamW state_dict after one step}, 'critic':
                                 {'epoch': 5, 'state_dict': critic sd, 'optimizer': ...}}
  dataparallel.pth               bare state_dict of the model wrapped in nn.DataParallel
                                 (every tensor name starts with `module.`), ZIP
  best_val_unseen_legacy         the agent checkpoint in the legacy format
  mixed_dtypes.pt                bare state_dict whose float tensors are stored in
                                 float16 / bfloat16 (2-D) and float64 / float32 (1-D) in
                                 turn (values in values.json's `mixed_dtypes`), ZIP
  unknown_layout.pt              {'config': {'a': 1}, 'notes': 'x'}: none of the layouts
  weights.safetensors            sd's float tensors plus position_ids, safetensors
  values.json                    checksums computed here in float64, per tensor: shape,
                                 `sum`, `weighted_sum` = sum_i x_i * ((i % 13) + 1) / 13 over
                                 the row-major elements, `first` (first 3 values); and per
                                 file: format, layout, module prefix, critic presence, the
                                 non-tensor entries and the optimizer's tensor counts.

Re-running rewrites the same bytes for every file but the two legacy ones (their storage keys
are object addresses) and the same values.json.

The critic is upstream's `state2value = Sequential(Linear(H, 512), ReLU, Dropout,
Linear(512, 1))` shrunk to Linear(32, 16) / Linear(16, 1) (names state2value.0, .3).
"""
import collections
import json
import os

import torch
from torch import nn

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "tests", "fixtures", "checkpoints")

H, LAYERS, INTER, VOCAB, POS, TYPES, D, A = 32, 2, 64, 120, 40, 2, 16, 8
CRITIC_HIDDEN = 16


class Embeddings(nn.Module):
    def __init__(self):
        super().__init__()
        self.word_embeddings = nn.Embedding(VOCAB, H)
        self.position_embeddings = nn.Embedding(POS, H)
        self.token_type_embeddings = nn.Embedding(TYPES, H)
        self.LayerNorm = nn.LayerNorm(H, eps=1e-12)
        # As Hugging Face BERT: a persistent int64 buffer.
        self.register_buffer("position_ids", torch.arange(POS).expand((1, -1)).clone())


class SelfAttention(nn.Module):
    def __init__(self):
        super().__init__()
        self.query = nn.Linear(H, H)
        self.key = nn.Linear(H, H)
        self.value = nn.Linear(H, H)


class DenseNorm(nn.Module):
    def __init__(self, n_in):
        super().__init__()
        self.dense = nn.Linear(n_in, H)
        self.LayerNorm = nn.LayerNorm(H, eps=1e-12)


class Attention(nn.Module):
    def __init__(self):
        super().__init__()
        self.self = SelfAttention()
        self.output = DenseNorm(H)


class Intermediate(nn.Module):
    def __init__(self):
        super().__init__()
        self.dense = nn.Linear(H, INTER)


class Layer(nn.Module):
    def __init__(self):
        super().__init__()
        self.attention = Attention()
        self.intermediate = Intermediate()
        self.output = DenseNorm(INTER)


class Encoder(nn.Module):
    def __init__(self):
        super().__init__()
        self.layer = nn.ModuleList([Layer() for _ in range(LAYERS)])


class Pooler(nn.Module):
    def __init__(self):
        super().__init__()
        self.dense = nn.Linear(H, H)


class Bert(nn.Module):
    def __init__(self):
        super().__init__()
        self.embeddings = Embeddings()
        self.encoder = Encoder()
        self.pooler = Pooler()


class VLNBert(nn.Module):
    """The OSCAR VLNBert: bert + the state projection of the recurrent state."""

    def __init__(self):
        super().__init__()
        self.bert = Bert()
        self.state_proj = nn.Linear(2 * H, H)
        self.vis_lang_LayerNorm = nn.LayerNorm(H, eps=1e-12)
        self.state_LayerNorm = nn.LayerNorm(H, eps=1e-12)


class VLNBERTWrapper(nn.Module):
    """model_OSCAR.py VLNBERT: the names its state_dict() gives."""

    def __init__(self):
        super().__init__()
        self.vln_bert = VLNBert()
        self.action_state_project = nn.Sequential(nn.Linear(H + A, H), nn.Tanh())
        self.action_LayerNorm = nn.LayerNorm(H, eps=1e-12)
        self.img_projection = nn.Linear(D + A, H, bias=True)
        self.cand_LayerNorm = nn.LayerNorm(H, eps=1e-12)


class Critic(nn.Module):
    def __init__(self):
        super().__init__()
        self.state2value = nn.Sequential(
            nn.Linear(H, CRITIC_HIDDEN), nn.ReLU(), nn.Dropout(0.5), nn.Linear(CRITIC_HIDDEN, 1)
        )


def reference_names():
    """tests/import.rs reference_shapes(false), restated."""
    v = []

    def lin(p, i, o):
        v.append((f"{p}.weight", [o, i]))
        v.append((f"{p}.bias", [o]))

    def ln(p):
        v.append((f"{p}.weight", [H]))
        v.append((f"{p}.bias", [H]))

    e = "vln_bert.bert.embeddings"
    v.append((f"{e}.word_embeddings.weight", [VOCAB, H]))
    v.append((f"{e}.position_embeddings.weight", [POS, H]))
    v.append((f"{e}.token_type_embeddings.weight", [2, H]))
    ln(f"{e}.LayerNorm")
    for l in range(LAYERS):
        p = f"vln_bert.bert.encoder.layer.{l}"
        for n in ["query", "key", "value"]:
            lin(f"{p}.attention.self.{n}", H, H)
        lin(f"{p}.attention.output.dense", H, H)
        ln(f"{p}.attention.output.LayerNorm")
        lin(f"{p}.intermediate.dense", H, INTER)
        lin(f"{p}.output.dense", INTER, H)
        ln(f"{p}.output.LayerNorm")
    lin("vln_bert.bert.pooler.dense", H, H)
    lin("vln_bert.state_proj", 2 * H, H)
    ln("vln_bert.vis_lang_LayerNorm")
    ln("vln_bert.state_LayerNorm")
    lin("action_state_project.0", H + A, H)
    ln("action_LayerNorm")
    lin("img_projection", D + A, H)
    ln("cand_LayerNorm")
    return dict(v)


def randomise(module, gen):
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith("LayerNorm.weight"):
                p.copy_(1.0 + 0.2 * (torch.rand(p.shape, generator=gen) - 0.5))
            else:
                fan_in = p.shape[1] if p.dim() == 2 else H
                p.copy_(torch.randn(p.shape, generator=gen) / fan_in**0.5)


def one_adamw_step(module, gen):
    """A real AdamW state_dict: one step on a quadratic loss touching every parameter."""
    params = list(module.parameters())
    opt = torch.optim.AdamW(params, lr=1e-5, weight_decay=0.01)
    targets = [torch.randn(p.shape, generator=gen) for p in params]
    loss = sum(((p - t) ** 2).sum() for p, t in zip(params, targets))
    loss.backward()
    opt.step()
    opt.zero_grad()
    return opt


def count_tensors(obj):
    if isinstance(obj, torch.Tensor):
        return 1
    if isinstance(obj, dict):
        return sum(count_tensors(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(count_tensors(v) for v in obj)
    return 0


def checksums(t):
    x = t.detach().to(torch.float64).reshape(-1)
    w = (torch.arange(x.numel(), dtype=torch.float64) % 13 + 1) / 13
    return {
        "shape": list(t.shape),
        "sum": float(x.sum()),
        "weighted_sum": float((x * w).sum()),
        "first": [float(v) for v in x[:3]],
    }


def main():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(20240521)
    model = VLNBERTWrapper()
    critic = Critic()
    randomise(model, gen)
    randomise(critic, gen)
    model_opt = one_adamw_step(model, gen)
    critic_opt = one_adamw_step(critic, gen)
    model.eval()
    critic.eval()

    sd = model.state_dict()
    csd = critic.state_dict()
    ref = reference_names()
    floats = {k: v for k, v in sd.items() if v.is_floating_point()}
    assert {k: list(v.shape) for k, v in floats.items()} == ref, "names differ from reference_shapes"
    assert set(sd) - set(floats) == {"vln_bert.bert.embeddings.position_ids"}
    assert sd["vln_bert.bert.embeddings.position_ids"].dtype == torch.int64
    assert hasattr(sd, "_metadata")

    os.makedirs(OUT, exist_ok=True)
    for f in os.listdir(OUT):
        os.remove(os.path.join(OUT, f))

    def agent(model_sd, critic_sd, mo, co):
        return {
            "vln_bert": {"epoch": 5, "state_dict": model_sd, "optimizer": mo.state_dict()},
            "critic": {"epoch": 5, "state_dict": critic_sd, "optimizer": co.state_dict()},
        }

    def save(obj, name, legacy=False):
        path = os.path.join(OUT, name)
        if legacy:
            torch.save(obj, path, _use_new_zipfile_serialization=False)
        else:
            torch.save(obj, path)

    save(sd, "state_dict.pth")
    save(sd, "state_dict_legacy.pt", legacy=True)
    save({"state_dict": sd, "epoch": 3}, "checkpoint.bin")
    save(agent(sd, csd, model_opt, critic_opt), "best_val_unseen")
    save(agent(sd, csd, model_opt, critic_opt), "best_val_unseen_legacy", legacy=True)

    # DataParallel on CPU (no device ids) only adds the `module.` level to the names; the
    # common save of a DataParallel model is its bare state_dict.
    dp_sd = nn.DataParallel(model).state_dict()
    assert all(k.startswith("module.") for k in dp_sd)
    save(dp_sd, "dataparallel.pth")

    # 2-D tensors alternate float16 / bfloat16, 1-D ones float64 / float32 (keeps it small).
    mixed = collections.OrderedDict()
    for i, name in enumerate(sorted(floats)):
        t = floats[name]
        pair = (torch.float16, torch.bfloat16) if t.dim() == 2 else (torch.float64, torch.float32)
        mixed[name] = t.to(pair[i % 2])
    mixed["vln_bert.bert.embeddings.position_ids"] = sd["vln_bert.bert.embeddings.position_ids"]
    save(mixed, "mixed_dtypes.pt")

    save({"config": {"a": 1}, "notes": "x"}, "unknown_layout.pt")

    try:
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in sd.items()}, os.path.join(OUT, "weights.safetensors"))
        wrote_safetensors = True
    except ImportError:
        print("safetensors is not installed: weights.safetensors not written")
        wrote_safetensors = False

    n_opt = count_tensors(model_opt.state_dict())
    n_copt = count_tensors(critic_opt.state_dict())
    agent_info = {
        "layout": "AgentCheckpoint",
        "module_prefix": False,
        "values": "model",
        "critic": True,
        "entries": {"vln_bert.epoch": 5, "critic.epoch": 5},
        "optimizer_tensors": {"vln_bert.optimizer": n_opt, "critic.optimizer": n_copt},
    }
    bare = {"layout": "BareStateDict", "module_prefix": False, "values": "model", "critic": False,
            "entries": {}, "optimizer_tensors": {}}
    files = {
        "state_dict.pth": dict(bare, format="TorchZip"),
        "state_dict_legacy.pt": dict(bare, format="TorchLegacy"),
        "checkpoint.bin": dict(bare, format="TorchZip", layout="StateDictKey", entries={"epoch": 3}),
        "best_val_unseen": dict(agent_info, format="TorchZip"),
        "best_val_unseen_legacy": dict(agent_info, format="TorchLegacy"),
        "dataparallel.pth": dict(bare, format="TorchZip", module_prefix=True),
        "mixed_dtypes.pt": dict(bare, format="TorchZip", values="mixed_dtypes"),
    }
    if wrote_safetensors:
        files["weights.safetensors"] = dict(bare, format="Safetensors")
    values = {
        "torch_version": torch.__version__,
        "config": {"hidden": H, "layers": LAYERS, "intermediate": INTER, "vocab": VOCAB,
                   "positions": POS, "visual": D, "angle": A, "critic_hidden": CRITIC_HIDDEN},
        "int_tensors": {"vln_bert.bert.embeddings.position_ids": {"dtype": "int64", "shape": [1, POS]}},
        "model": {k: checksums(v) for k, v in sorted(floats.items())},
        "critic": {k: checksums(v) for k, v in sorted(csd.items())},
        "mixed_dtypes": {
            k: dict(checksums(v), dtype=str(v.dtype).replace("torch.", ""))
            for k, v in mixed.items() if v.is_floating_point()
        },
        "files": files,
    }
    with open(os.path.join(OUT, "values.json"), "w") as f:
        json.dump(values, f, indent=1, sort_keys=True)
        f.write("\n")
    total = 0
    for name in sorted(os.listdir(OUT)):
        size = os.path.getsize(os.path.join(OUT, name))
        total += size
        print(f"{size:>9}  {name}")
    print(f"{total:>9}  total")


if __name__ == "__main__":
    main()
