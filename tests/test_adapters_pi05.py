"""pi0.5 adapter: sites (incl. the last backbone layer's K/V-only site and the adaRMS
modulation), calibration over all 10 Euler steps, the consistent fold with the (1 + w) gain
convention on the whole policy, every preset, checkpoints, and the command line on a
checkpoint saved to a local folder. Offline, CPU, tiny lerobot build.
"""
from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import collections
import dataclasses
import copy
import importlib
import json

import pytest
import torch
from torch import nn

from fq.adapters.base import LoadedPolicy
from fq.adapters.pi05 import BACKBONE, EXPERT, PI05Adapter, pi05_sites
from fq.adapters.registry import get_adapter
from fq.fidelity import fidelity_metrics
from fq.model import calibrate, fold_model
from fq.policies import PI05_TINY, CheckpointLoadError, build_pi05, save_checkpoint
from fq.presets import load_preset
from fq.qlinear import FoldedLinear

from adapter_fixtures import _one_thread, adapter, policy, reference, specs, stats  # noqa: F401
from adapter_fixtures import Float64Torch, check_build_summary, check_deployment_layout_save_reload, fold_only_max_diff, quantized  # noqa: F401

N_CAL, N_HELD, RESERVOIR = 8, 8, 64
S = PI05_TINY
STEPS = 10                                     # num_inference_steps
PREFIX = len(S.cameras) * (S.image_size // S.patch_size) ** 2 + S.tokenizer_max_length
ADAPTER = PI05Adapter


def _outputs(adapter, policy, model, source=None):
    return adapter.heldout_outputs(LoadedPolicy(model, policy.source_id, None, policy.handle), source)


# ------------------------------------------------------------------------------ sites

def test_every_site_with_its_channels_and_consumers(policy, specs):
    model = policy.model
    last = f"{BACKBONE}.layers.{S.depth - 1}"
    kinds = collections.Counter((s.group, s.role, s.channels, len(s.consumers)) for s in specs)
    n = S.depth
    assert kinds == {("language", "qkv", S.width, 3): n - 1, ("language", "o", 256, 1): n - 1,
                     ("language", "gateup", S.width, 2): n - 1, ("language", "down", S.mlp, 1): n - 1,
                     ("language", "qkv", S.width, 2): 1,
                     ("expert", "qkv", S.expert_width, 3): n, ("expert", "o", S.num_heads * S.head_dim, 1): n,
                     ("expert", "gateup", S.expert_width, 2): n, ("expert", "down", S.expert_mlp, 1): n,
                     ("expert", "adaln", S.expert_width, 2 * n + 1): 1}
    for s in specs:
        s.resolve(model)
    (kv,) = [s for s in specs if s.name == f"{last}.kv"]
    assert kv.consumers == [f"{last}.self_attn.k_proj", f"{last}.self_attn.v_proj"]
    assert kv.norm == f"{last}.input_layernorm" and "cannot affect actions" in kv.note
    for s in specs:
        if s.group == "language" and s.role in ("qkv", "gateup"):
            assert s.norm and s.norm_convention == "one_plus_weight", s.name
        if s.group == "expert":
            assert s.norm is None, f"{s.name}: adaRMS norms are modulated, nothing to absorb"
    (ada,) = [s for s in specs if s.role == "adaln"]
    assert ada.consumers == [f"{EXPERT}.layers.{i}.{k}.dense" for i in range(n)
                             for k in ("input_layernorm", "post_attention_layernorm")] + [f"{EXPERT}.norm.dense"]
    consumers = [c for s in specs for c in s.consumers]
    assert len(consumers) == len(set(consumers))
    off_path = {f"{last}.self_attn.q_proj", f"{last}.self_attn.o_proj", f"{last}.mlp.gate_proj",
                f"{last}.mlp.up_proj", f"{last}.mlp.down_proj"}
    covered = {nm for nm, m in model.named_modules() if isinstance(m, nn.Linear)
               and nm.startswith((f"{BACKBONE}.layers.", f"{EXPERT}.layers.", f"{EXPERT}.norm"))}
    assert covered - set(consumers) == off_path and set(consumers) <= covered
    assert isinstance(get_adapter("pi05:tiny")[0], PI05Adapter)


def test_full_size_sites_on_meta():
    specs = pi05_sites(build_pi05("full", device="meta"))
    kinds = collections.Counter((s.group, s.role, s.channels, len(s.consumers)) for s in specs)
    assert len(specs) == 142
    assert kinds[("language", "qkv", 2048, 3)] == 17 and kinds[("language", "qkv", 2048, 2)] == 1
    assert kinds[("language", "down", 16384, 1)] == 17 and kinds[("expert", "o", 2048, 1)] == 18
    assert kinds[("expert", "adaln", 1024, 37)] == 1


def test_the_skipped_parts_of_the_last_backbone_layer_cannot_affect_actions(adapter, policy):
    """What the kv-only site leaves out is off the action path (and k_proj is not)."""
    base = _outputs(adapter, policy, policy.model, "synthetic:2")
    last = f"{BACKBONE}.layers.{S.depth - 1}"
    skipped = copy.deepcopy(policy.model)
    with torch.no_grad():
        for n in ("self_attn.q_proj", "self_attn.o_proj", "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj",
                  "post_attention_layernorm"):
            for p in skipped.get_submodule(f"{last}.{n}").parameters():
                p.add_(torch.randn_like(p))
    assert torch.equal(base, _outputs(adapter, policy, skipped, "synthetic:2"))
    kept = copy.deepcopy(policy.model)
    with torch.no_grad():
        kept.get_submodule(f"{last}.self_attn.k_proj").weight.mul_(1.5)
    assert not torch.equal(base, _outputs(adapter, policy, kept, "synthetic:2"))


# ------------------------------------------------------------------------------ calibration

def test_calibration_sees_all_ten_steps(stats, specs):
    for s in specs:
        st = stats[s.name]
        if s.group == "language":
            assert st.tokens == N_CAL * PREFIX, s.name          # the prefix runs once per call
        elif s.role == "adaln":
            assert st.tokens == N_CAL * STEPS                    # cond: one row per sample and step
        else:
            assert st.tokens == N_CAL * STEPS * S.chunk_size, s.name


def test_calibration_is_deterministic_and_its_memory_does_not_grow(adapter, policy, specs, stats):
    again = calibrate(policy.model, specs, adapter.run(policy), adapter.calibration_batches(policy, None),
                      reservoir=RESERVOIR)
    assert all(torch.equal(stats[k].G, again[k].G) and torch.equal(stats[k].reservoir, again[k].reservoir)
               for k in stats)
    small = calibrate(policy.model, specs, adapter.run(policy),
                      PI05Adapter(calibration_count=8).calibration_batches(policy, None), reservoir=16)
    big = calibrate(policy.model, specs, adapter.run(policy),
                    PI05Adapter(calibration_count=64).calibration_batches(policy, None), reservoir=16)
    nb_small, nb_big = sum(v.nbytes() for v in small.values()), sum(v.nbytes() for v in big.values())
    print(f"\npi0.5 calibration statistics: {nb_small} bytes after 8 observations, {nb_big} after 64")
    assert all(big[k].tokens == 8 * small[k].tokens for k in small)
    assert nb_small == nb_big and all(small[k].nbytes() == big[k].nbytes() for k in small)


# ------------------------------------------------------------------------------ the fold (no rounding)

def test_fold_only_matches_the_float_policy_float32(adapter, policy, specs, stats, reference):
    folded = copy.deepcopy(policy.model)
    fold_model(folded, specs, stats, load_preset("fq_w4a4").config_for)
    assert sum(isinstance(m, FoldedLinear) for m in folded.modules()) == sum(len(s.consumers) for s in specs)
    norm = specs[0].norm
    assert not torch.equal(folded.get_submodule(norm).weight, policy.model.get_submodule(norm).weight)
    diff = (_outputs(adapter, policy, folded) - reference).abs().max().item()
    print(f"\npi0.5 tiny fold-only max |diff| float32: {diff:.3g} (|a| max {reference.abs().max():.3g})")
    assert diff <= 1e-5


def _pirms_norm(self, x):
    var = torch.mean(torch.square(x), dim=-1, keepdim=True)
    return x * torch.rsqrt(var + self.eps)


def _pirms_forward(self, x, cond=None):
    normed = self._norm(x)
    if cond is None or self.dense is None:
        return (normed * (1.0 + self.weight)).type_as(x), None
    modulation = self.dense(cond)
    if x.dim() == 3:
        modulation = modulation.unsqueeze(1)
    scale, shift, gate = modulation.chunk(3, dim=-1)
    return (normed * (1 + scale) + shift).to(x.dtype), gate.to(x.dtype)


def test_fold_only_matches_the_float_policy_float64(monkeypatch):
    """In float64 the fold is exact to rounding (<= 1e-10), (1 + w) gains included.

    lerobot's pi0.5 supports float32/bfloat16 only and hard-codes float32 in places; for this
    test only (the model is built in float32 and cast with ``.to(torch.float64)``):
    - ``PiGemmaRMSNorm`` computes its variance and gain in float32 (``x.float()``,
      ``weight.float()``): its ``_norm``/``forward`` are patched to the same formula in the input
      dtype;
    - lerobot's pi0.5 module (image and suffix-output casts), its Euler integrator (the time
      tensor) and transformers' Gemma module (eager softmax) see a ``torch`` whose ``float32``
      is float64.
    """
    for mod in ("lerobot.policies.pi05.modeling_pi05", "lerobot.policies.common.flow_matching",
                "transformers.models.gemma.modeling_gemma"):
        monkeypatch.setattr(importlib.import_module(mod), "torch", Float64Torch())
    from lerobot.policies.pi_gemma import PiGemmaRMSNorm

    monkeypatch.setattr(PiGemmaRMSNorm, "_norm", _pirms_norm)
    monkeypatch.setattr(PiGemmaRMSNorm, "forward", _pirms_forward)
    adapter = PI05Adapter(calibration_count=4, heldout_count=4)
    policy = adapter.load("tiny")
    policy.model.to(torch.float64)
    assert {p.dtype for p in policy.model.parameters()} == {torch.float64}
    diff = fold_only_max_diff(adapter, policy, RESERVOIR)
    print(f"\npi0.5 tiny fold-only max |diff| float64: {diff:.3g}")
    assert diff <= 1e-10


def test_a_one_plus_w_gain_absorbed_as_w_would_break_the_fold(adapter, policy, specs, stats, reference):
    """The convention matters: absorbing D into a (1 + w) gain as if it were w is visibly wrong."""
    wrong = [dataclasses.replace(s, norm_convention="weight") if s.norm else s for s in specs]
    folded = copy.deepcopy(policy.model)
    fold_model(folded, wrong, stats, load_preset("fq_w4a4").config_for)
    assert (_outputs(adapter, policy, folded) - reference).abs().max().item() > 1e-3


# ------------------------------------------------------------------------------ presets

def test_presets_run_finite_and_the_mismatched_fold_hurts(adapter, policy, specs, quantized, reference):
    results = {}
    for name in ("fq_w4a4", "fq_w4a4_od8", "fq_w8a8", "ablation_mismatched_fold"):
        model, sites = quantized(name)
        out = _outputs(adapter, policy, model)
        assert torch.isfinite(out).all(), name
        results[name] = fidelity_metrics(reference, out)
        check_build_summary(model, sites, specs, name)
        # pi0.5 reads q_proj.weight.dtype of the first layer on every call: still the float dtype
        assert model.get_submodule(f"{BACKBONE}.layers.0.self_attn.q_proj").weight.dtype == torch.float32
    print("\npi0.5 tiny, 8 held-out observations: " + ", ".join(
        f"{k} min cos {v['min_cosine']:.6f} (mean deficit {v['mean_deficit']:.3g})" for k, v in results.items()))
    fq, mm = results["fq_w4a4"], results["ablation_mismatched_fold"]
    assert mm["mean_deficit"] > 2 * fq["mean_deficit"] and mm["min_cosine"] < fq["min_cosine"]
    assert results["fq_w8a8"]["mean_deficit"] < results["fq_w4a4_od8"]["mean_deficit"]
    assert results["fq_w8a8"]["min_cosine"] > 0.999 and fq["min_cosine"] > 0.98


def test_train_and_eval_reach_every_module_of_a_fused_quantized_policy(adapter, policy, quantized):
    """fq's modules set their mode flag without nn.Module's walk (lerobot's pi0.5 calls eval() at
    every call); train() and eval() still reach every module, shared prologues included."""
    import copy
    from fq.qlinear import fuse_site_gemms
    model = copy.deepcopy(quantized("fq_w4a4")[0])
    assert fuse_site_gemms(model) > 0
    model.eval()
    ref = _outputs(adapter, policy, model)
    assert model.train() is model and all(m.training for m in model.modules())
    assert model.eval() is model and not any(m.training for m in model.modules())
    fq_modules = [m for m in model.modules() if type(m).__module__ == "fq.qlinear"]
    assert fq_modules and all(m.train(True).training for m in fq_modules)
    model.train()  # (sample_actions puts it back in eval mode) a round trip changes no output
    assert torch.equal(_outputs(adapter, policy, model), ref)
    with pytest.raises(ValueError, match="boolean"):
        fq_modules[0].train("yes")


def test_quantize_save_reload_gives_bit_identical_actions(adapter, policy, quantized, tmp_path):
    """Also through the deployment layout: one GEMM per multi-consumer site and one stacked
    W4A16 GEMV for the AdaLN site (fuse_site_gemms) give the same actions, a checkpoint saved
    from it reloads to them, and fusing the reloaded model keeps them."""
    model, sites = quantized("fq_w4a4")
    check_deployment_layout_save_reload(adapter, policy, model, sites, "fq_w4a4", tmp_path)


# ------------------------------------------------------------------------------ real-checkpoint path + CLI

def test_cli_on_a_checkpoint_saved_to_a_local_folder(policy, tmp_path, capsys):
    from fq.__main__ import main

    ckpt = save_checkpoint(policy.model, tmp_path / "ckpt")
    out = tmp_path / "q"
    assert main(["quantize", "--policy", f"pi05:{ckpt}", "--preset", "fq_w4a4_od8", "--calib", "synthetic:8",
                 "--out", str(out), "--quiet"]) == 0
    assert "22 sites quantized" in capsys.readouterr().out
    meta = json.loads((out / "quantized.json").read_text())
    assert meta["source_id"] == str(ckpt.resolve()) and meta["policy_arg"] == str(ckpt)
    assert main(["fidelity", "--quantized", str(out), "--heldout", "synthetic:4", "--out", str(tmp_path / "f.json")]) == 0
    m = json.loads((tmp_path / "f.json").read_text())
    print(f"\npi0.5 od8 from a local checkpoint folder: min cos {m['min_cosine']:.6f}")
    assert m["observations"] == 4 and m["min_cosine"] > 0.98


def test_manifest_ids_resolve_to_a_pinned_hub_checkpoint():
    """pi05_libero names lerobot/pi05_libero_finetuned: the real path tries the hub (offline here)."""
    with pytest.raises(CheckpointLoadError, match="cannot fetch checkpoint 'lerobot/pi05_libero_finetuned'"):
        PI05Adapter().load("pi05_libero")
