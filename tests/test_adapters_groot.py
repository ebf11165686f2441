"""GR00T N1.7 adapter: sites, calibration through the real forward pass, the consistent fold on
the whole policy, every preset, checkpoints and the command line, on the tiny lerobot build.

Everything runs offline on CPU (seeded random weights, synthetic observations); few
calibration observations (8) and small reservoirs keep the file around a minute and a half,
the end-to-end command-line run (128 observations, the default) included.
"""
from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import collections
import copy
import importlib
import time

import pytest
import torch
from torch import nn

from fq.adapters.base import LoadedPolicy
from fq.adapters.groot import GrootN17Adapter, groot_n17_sites
from fq.adapters.registry import get_adapter
from fq.checkpoint import model_fingerprint
from fq.fidelity import fidelity_metrics
from fq.model import calibrate, fold_model
from fq.policies import GROOT_TINY, CheckpointLoadError, build_groot_n17, save_checkpoint
from fq.policies.runtime import PolicyDataError
from fq.presets import load_preset
from fq.qlinear import FoldedLinear

from adapter_fixtures import _one_thread, adapter, policy, reference, specs, stats  # noqa: F401
from adapter_fixtures import Float64Torch, check_build_summary, check_deployment_layout_save_reload, fold_only_max_diff, quantized  # noqa: F401

N_CAL, N_HELD, RESERVOIR = 8, 8, 64
S = GROOT_TINY
DIT_TOKENS = 1 + S.action_horizon          # state token + action chunk, per denoising step
STEPS = 4                                  # num_inference_timesteps
ADAPTER = GrootN17Adapter


def _outputs(adapter, policy, model):
    return adapter.heldout_outputs(LoadedPolicy(model, policy.source_id, None, policy.handle), None)


# ------------------------------------------------------------------------------ sites

def _by(specs, **kw):
    return [s for s in specs if all(getattr(s, k) == v for k, v in kw.items())]


def test_every_site_with_its_channels_and_consumers(adapter, policy, specs):
    model = policy.model
    kinds = collections.Counter((s.group, s.role) for s in specs)
    n_lang, n_vlsa, n_dit = S.select_layer, S.vl_sa_layers, S.dit_layers
    assert kinds == {("language", "qkv"): n_lang, ("language", "o"): n_lang, ("language", "gateup"): n_lang,
                     ("language", "down"): n_lang, ("expert", "qkv"): n_vlsa + n_dit // 2,
                     ("expert", "cross_q"): n_dit // 2, ("expert", "o"): n_vlsa + n_dit,
                     ("expert", "ff_up"): n_vlsa + n_dit, ("expert", "ff_down"): n_vlsa + n_dit,
                     ("expert", "cross_kv"): 1, ("expert", "adaln"): 1}
    assert len(specs) == 42 and len({s.name for s in specs}) == len(specs)
    dit_w = S.dit_heads * S.dit_head_dim
    want_d = {("language", "qkv"): S.text_hidden, ("language", "o"): S.text_heads * S.text_head_dim,
              ("language", "gateup"): S.text_hidden, ("language", "down"): S.text_mlp,
              ("expert", "cross_q"): dit_w, ("expert", "cross_kv"): S.text_hidden, ("expert", "adaln"): dit_w}
    for s in specs:
        site = s.resolve(model)                      # every consumer is an nn.Linear reading d channels
        vlsa = "vl_self_attention" in s.name
        d = want_d.get((s.group, s.role))
        if d is None:
            d = (4 if s.role == "ff_down" else 1) * (S.text_hidden if vlsa else dit_w)
        assert site.channels == s.channels == d, s.name
    # norms: gains absorbed where the norm has a static gain (Qwen3 RMSNorm, affine LayerNorm)
    for s in _by(specs, group="language", role="qkv") + _by(specs, group="language", role="gateup"):
        assert s.norm.endswith(("input_layernorm", "post_attention_layernorm")) and s.norm_convention == "weight"
    for s in specs:
        if "vl_self_attention" in s.name and s.role in ("qkv", "ff_up"):
            assert s.norm.endswith(("norm1", "norm3")) and s.norm_bias == "bias"
        if "action_head.model." in s.name:
            assert s.norm is None, f"{s.name}: AdaLayerNorm / non-affine LayerNorm has no static gain"
    # the cross-attention k/v tensor: one site over every cross block; the AdaLN modulation: one site
    (kv,) = _by(specs, role="cross_kv")
    cross = [i for i in range(S.dit_layers) if i % 2 == 0]
    assert kv.consumers == [f"action_head.model.transformer_blocks.{i}.attn1.to_{w}" for i in cross for w in "kv"]
    assert kv.count_once
    (ada,) = _by(specs, role="adaln")
    assert ada.consumers == [f"action_head.model.transformer_blocks.{i}.norm1.linear" for i in range(S.dit_layers)] + [
        "action_head.model.proj_out_1"]
    # nothing off the action path or meant to stay float is a consumer; every projection is covered once
    consumers = [c for s in specs for c in s.consumers]
    assert len(consumers) == len(set(consumers))
    for c in consumers:
        assert not any(k in c for k in ("lm_head", "visual", "language_model.norm", "state_encoder",
                                        "action_encoder", "action_decoder", "timestep_encoder", "proj_out_2"))
    covered = {n for n, m in model.named_modules() if isinstance(m, nn.Linear)
               and n.startswith(("backbone.model.model.language_model.", "action_head.vl_self_attention.",
                                 "action_head.model.transformer_blocks.", "action_head.model.proj_out_1"))}
    assert covered == set(consumers)
    assert isinstance(get_adapter("groot_n17:tiny")[0], GrootN17Adapter)


def test_full_size_sites_on_meta():
    model = build_groot_n17("full", device="meta")
    specs = groot_n17_sites(model)
    kinds = collections.Counter((s.group, s.role, s.channels) for s in specs)
    assert len(specs) == 210
    assert kinds[("language", "qkv", 2048)] == kinds[("language", "down", 6144)] == 16
    assert kinds[("expert", "ff_down", 8192)] == 4 and kinds[("expert", "ff_down", 6144)] == 32
    assert kinds[("expert", "cross_q", 1536)] == 16 and kinds[("expert", "qkv", 1536)] == 16
    (kv,) = _by(specs, role="cross_kv")
    (ada,) = _by(specs, role="adaln")
    assert (kv.channels, len(kv.consumers), ada.channels, len(ada.consumers)) == (2048, 32, 1536, 33)
    assert all(s.channels % 64 == 0 for s in specs)


# ------------------------------------------------------------------------------ calibration

def test_calibration_sees_every_denoising_step_and_counts_the_context_once(stats, specs):
    text = 3 + 2 * (1 + (S.image_size // 32) ** 2 + 1) + 8      # make_observation's sequence length
    for s in specs:
        st = stats[s.name]
        if s.group == "language" or "vl_self_attention" in s.name:
            assert st.tokens == N_CAL * text, s.name             # backbone and vl_self_attention: once per call
        elif s.role == "cross_kv":
            assert st.tokens == N_CAL * text and st.calls == N_CAL   # vl_embeds: once per call, not per step
        elif s.role == "adaln":
            assert st.tokens == N_CAL * STEPS                    # silu(temb): one row per sample and step
        else:
            assert st.tokens == N_CAL * STEPS * DIT_TOKENS, s.name
        assert st.reservoir.shape[0] == min(RESERVOIR, st.tokens)


def test_calibration_is_deterministic_and_its_memory_does_not_grow(adapter, policy, specs, stats):
    again = calibrate(policy.model, specs, adapter.run(policy), adapter.calibration_batches(policy, None),
                      reservoir=RESERVOIR)
    for s in specs:
        a, b = stats[s.name], again[s.name]
        assert torch.equal(a.G, b.G) and torch.equal(a.reservoir, b.reservoir) and torch.equal(a.absmax, b.absmax)
    small = calibrate(policy.model, specs, adapter.run(policy), GrootN17Adapter(calibration_count=8)
                      .calibration_batches(policy, None), reservoir=16)
    big = calibrate(policy.model, specs, adapter.run(policy), GrootN17Adapter(calibration_count=64)
                    .calibration_batches(policy, None), reservoir=16)
    assert big["action_head.model.cross_kv"].tokens == 8 * small["action_head.model.cross_kv"].tokens
    nb_small = sum(st.nbytes() for st in small.values())
    nb_big = sum(st.nbytes() for st in big.values())
    print(f"\ncalibration statistics: {nb_small} bytes after 8 observations, {nb_big} after 64")
    assert nb_small == nb_big
    assert all(small[k].nbytes() == big[k].nbytes() for k in small)


# ------------------------------------------------------------------------------ the fold (no rounding)

def test_fold_only_matches_the_float_policy_float32(adapter, policy, specs, stats, reference):
    folded = copy.deepcopy(policy.model)
    preset = load_preset("fq_w4a4")
    before = {s.norm: folded.get_submodule(s.norm).weight.detach().clone() for s in specs if s.norm}
    fold_model(folded, specs, stats, preset.config_for)
    assert sum(isinstance(m, FoldedLinear) for m in folded.modules()) == sum(len(s.consumers) for s in specs)
    assert all(not torch.equal(folded.get_submodule(n).weight, w) for n, w in before.items()), "gains absorbed"
    out = _outputs(adapter, policy, folded)
    diff = (out - reference).abs().max().item()
    print(f"\nGR00T N1.7 tiny fold-only max |diff| float32: {diff:.3g} (|a| max {reference.abs().max():.3g})")
    assert diff <= 1e-5


def test_fold_only_matches_the_float_policy_float64(monkeypatch):
    """In float64 the fold is exact to rounding (<= 1e-10).

    transformers' Qwen3-VL code hard-codes float32 in places: the text RMSNorm (and the
    per-head q_norm/k_norm) compute ``hidden_states.to(torch.float32)`` and eager attention
    takes its softmax in float32. For this test only, the Qwen3-VL modeling module sees a
    ``torch`` whose ``float32`` is float64, so those norms compute the same formula in the input
    dtype (float64); nothing else changes.
    """
    monkeypatch.setattr(importlib.import_module("transformers.models.qwen3_vl.modeling_qwen3_vl"), "torch",
                        Float64Torch())
    adapter = GrootN17Adapter(calibration_count=4, heldout_count=4)
    policy = adapter.load("tiny", dtype=torch.float64)
    assert {p.dtype for p in policy.model.parameters()} == {torch.float64}
    diff = fold_only_max_diff(adapter, policy, RESERVOIR)
    print(f"\nGR00T N1.7 tiny fold-only max |diff| float64: {diff:.3g}")
    assert diff <= 1e-10


# ------------------------------------------------------------------------------ presets

def test_presets_run_finite_and_the_mismatched_fold_hurts(adapter, policy, specs, quantized, reference):
    results = {}
    for name in ("fq_w4a4", "fq_w4a4_od8", "fq_w8a8", "ablation_mismatched_fold"):
        model, sites = quantized(name)
        out = _outputs(adapter, policy, model)
        assert torch.isfinite(out).all(), name
        results[name] = fidelity_metrics(reference, out)
        check_build_summary(model, sites, specs, name)
        if name == "fq_w4a4":
            searched = [qs for qs in sites if qs.clip_errors]
            assert {qs.name for qs in searched} == {s.name for s in specs if s.group == "language"}
            assert all(qs.clip_ratio == 1.0 for qs in sites if qs.name not in {x.name for x in searched})
    print("\nGR00T N1.7 tiny, 8 held-out observations: " + ", ".join(
        f"{k} min cos {v['min_cosine']:.6f} (mean deficit {v['mean_deficit']:.3g})" for k, v in results.items()))
    fq, mm = results["fq_w4a4"], results["ablation_mismatched_fold"]
    assert mm["mean_deficit"] > 2 * fq["mean_deficit"] and mm["min_cosine"] < fq["min_cosine"]
    assert results["fq_w8a8"]["mean_deficit"] < fq["mean_deficit"]
    assert min(v["min_cosine"] for v in results.values()) > 0.99


def test_quantize_save_reload_gives_bit_identical_actions(adapter, policy, quantized, tmp_path):
    """Also through the deployment layout: one GEMM per multi-consumer site and one stacked
    W4A16 GEMV for the AdaLN site (fuse_site_gemms) give the same actions, a checkpoint saved
    from it reloads to them, and fusing the reloaded model keeps them."""
    model, sites = quantized("fq_w4a4")
    check_deployment_layout_save_reload(adapter, policy, model, sites, "fq_w4a4", tmp_path)


# ------------------------------------------------------------------------------ command line, end to end

def test_cli_quantize_end_to_end_under_two_minutes_then_fidelity(tmp_path, capsys):
    """`python -m fq quantize --policy groot_n17:tiny --preset fq_w4a4` with the default 128
    synthetic calibration observations (4 denoising steps each), then `python -m fq fidelity`."""
    from fq.__main__ import main

    out = tmp_path / "q"
    start = time.perf_counter()
    assert main(["quantize", "--policy", "groot_n17:tiny", "--preset", "fq_w4a4", "--out", str(out), "--quiet"]) == 0
    elapsed = time.perf_counter() - start
    text = capsys.readouterr().out
    assert "42 sites quantized" in text and "action_head.model.cross_kv" in text
    assert main(["fidelity", "--quantized", str(out), "--heldout", "synthetic:8", "--out", str(tmp_path / "f.json")]) == 0
    import json

    m = json.loads((tmp_path / "f.json").read_text())
    meta = json.loads((out / "quantized.json").read_text())
    print(f"\nGR00T N1.7 tiny end-to-end quantization (128 observations): {elapsed:.1f} s; min cos {m['min_cosine']:.6f}")
    assert elapsed < 120
    assert meta["family"] == "groot_n17" and meta["calibration_manifest"] is None and len(meta["summary"]) == 42
    assert m["observations"] == 8 and m["min_cosine"] > 0.99


# ------------------------------------------------------------------------------ real-checkpoint path

def test_real_checkpoint_path_from_a_local_folder(policy, tmp_path):
    save_checkpoint(policy.model, tmp_path / "ckpt")
    adapter = GrootN17Adapter()
    loaded = adapter.load(str(tmp_path / "ckpt"))
    assert loaded.handle.kind == "checkpoint" and loaded.source_id == str((tmp_path / "ckpt").resolve())
    assert model_fingerprint(loaded.model) == model_fingerprint(policy.model)
    assert [s.consumers for s in adapter.sites(loaded)] == [s.consumers for s in groot_n17_sites(policy.model)]
    held = adapter.heldout_outputs(loaded, "synthetic:2")
    assert torch.equal(held, GrootN17Adapter().heldout_outputs(policy, "synthetic:2"))
    # a real checkpoint calibrates on the real LIBERO frames by default: no dataset here, a clear error
    assert adapter.calibration_default == "data_manifests/frames/calibration.json"
    with pytest.raises(PolicyDataError, match="HuggingFaceVLA/libero.*not available"):
        list(adapter.calibration_batches(loaded, None))
    with pytest.raises(PolicyDataError, match="no hub_id"):
        adapter.load("groot_n1.7_libero")
    with pytest.raises(CheckpointLoadError, match="cannot fetch checkpoint"):
        adapter.load("nvidia/GR00T-N1.7-3B@" + "0" * 40)
