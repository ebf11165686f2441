"""Module-scoped fixtures shared by the policy-adapter tests (tests/test_adapters_*.py).

A test module sets ``ADAPTER`` (the adapter class) and ``N_CAL``, ``N_HELD``, ``RESERVOIR``, then
imports these fixtures by name; each module gets its own tiny policy, sites and statistics.
"""
import copy
import types

import pytest
import torch

from fq.adapters.base import LoadedPolicy
from fq.checkpoint import load_quantized, model_fingerprint, save_quantized
from fq.model import calibrate, fold_model, quantize_model
from fq.presets import load_preset
from fq.qlinear import QuantLinear, WeightOnlyLinear, fuse_site_gemms


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Tiny models are overhead-bound: one OpenMP thread avoids spin-waiting on a shared 2-core box."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def adapter(request):
    mod = request.module
    return mod.ADAPTER(calibration_count=mod.N_CAL, heldout_count=mod.N_HELD)


@pytest.fixture(scope="module")
def policy(adapter):
    return adapter.load("tiny")


@pytest.fixture(scope="module")
def specs(adapter, policy):
    return adapter.sites(policy)


@pytest.fixture(scope="module")
def stats(request, adapter, policy, specs):
    return calibrate(policy.model, specs, adapter.run(policy), adapter.calibration_batches(policy, None),
                     reservoir=request.module.RESERVOIR)


@pytest.fixture(scope="module")
def reference(adapter, policy):
    return adapter.heldout_outputs(policy, None)


@pytest.fixture(scope="module")
def quantized(policy, specs, stats):
    """``quantized(preset_name) -> (model, sites)``: a copy of the tiny policy quantized with the
    reference backend, once per module and preset."""
    done = {}

    def get(name):
        if name not in done:
            model = copy.deepcopy(policy.model)
            done[name] = (model, quantize_model(model, specs, stats, load_preset(name).config_for,
                                                backend="reference"))
        return done[name]
    return get


def fold_only_max_diff(adapter, policy, reservoir) -> float:
    """Calibrate ``policy`` (already in its test dtype), fold it with the fq_w4a4 preset (no
    rounding) and return the largest |held-out output - the unfolded policy's|."""
    specs = adapter.sites(policy)
    stats = calibrate(policy.model, specs, adapter.run(policy), adapter.calibration_batches(policy, None),
                      reservoir=reservoir)
    ref = adapter.heldout_outputs(policy, None)
    folded = copy.deepcopy(policy.model)
    fold_model(folded, specs, stats, load_preset("fq_w4a4").config_for)
    out = adapter.heldout_outputs(LoadedPolicy(folded, policy.source_id, None, policy.handle), None)
    assert out.dtype == ref.dtype == next(policy.model.parameters()).dtype
    return (out - ref).abs().max().item()


def expected_bits(preset_name: str, spec) -> str:
    """The precision the presets give a site, written out from the paper's preset definitions
    (not read from the preset files): AdaLN/adaRMS modulation weight-only INT4; everything W8A8
    under fq_w8a8; the language model's o/down projections W8A8 under fq_w4a4_od8; else W4A4."""
    if spec.role == "adaln":
        return "W4A16"
    if preset_name == "fq_w8a8" or (preset_name == "fq_w4a4_od8" and spec.group == "language"
                                    and spec.role in ("o", "down")):
        return "W8A8"
    return "W4A4"


def check_build_summary(model, sites, specs, preset_name):
    """The build summary of a quantized tiny policy lists every site once, with its channels,
    consumers, positive spreads and the preset's precision; every consumer became a quantized
    module."""
    rows = {r["site"]: r for r in (qs.summary() for qs in sites)}
    assert set(rows) == {s.name for s in specs}, "the build summary lists every site"
    for s in specs:
        r = rows[s.name]
        assert r["channels"] == s.channels and r["consumers"] == s.consumers, s.name
        assert r["spread_per_tensor"] > 0 and r["spread_per_token"] > 0, s.name
        assert r["bits"] == expected_bits(preset_name, s), (preset_name, s.name, r["bits"])
    assert sum(isinstance(m, (QuantLinear, WeightOnlyLinear)) for m in model.modules()) == sum(
        len(s.consumers) for s in specs)


def fuse_into_deployment_layout(model, sites) -> int:
    """fuse_site_gemms on a quantized tiny policy, checked: every multi-consumer site fused, the
    one AdaLN/adaRMS site a single stacked W4A16 GEMV whose consumers' codes are views of it.
    Returns the number of fused sites."""
    def multi(kind):
        return sum(sum(isinstance(m, kind) for m in qs.modules.values()) > 1 for qs in sites)
    n_fused = multi(QuantLinear) + multi(WeightOnlyLinear)
    assert multi(WeightOnlyLinear) == 1 and fuse_site_gemms(model) == n_fused
    ada = [m for m in model.modules() if isinstance(m, WeightOnlyLinear)]
    stack = ada[0].stacked
    assert all(m.stacked is stack for m in ada) and stack.out_features == sum(m.out_features for m in ada)
    assert all(m.weight_codes.data_ptr() == stack.weight_codes[m.columns[0]:].data_ptr() for m in ada)
    return n_fused


def check_deployment_layout_save_reload(adapter, policy, model, sites, preset_name, tmp_path):
    """The deployment layout (fuse_into_deployment_layout) gives the quantized tiny policy's
    actions bit for bit; a checkpoint saved from it reloads to them; fusing the reloaded model
    finds the same sites (the loader keeps each weight-only consumer's site) and keeps them."""
    def outputs(m):
        return adapter.heldout_outputs(LoadedPolicy(m, policy.source_id, None, policy.handle), None)

    unfused = outputs(model)
    n_fused = fuse_into_deployment_layout(model, sites)
    assert torch.equal(outputs(model), unfused)
    preset = load_preset(preset_name)
    save_quantized(tmp_path, model, sites, preset=preset, source_id=policy.source_id, source_revision=None,
                   source_fingerprint=model_fingerprint(policy.model))
    fresh = adapter.load("tiny")
    load_quantized(tmp_path, fresh.model, preset=preset, backend="reference")
    assert torch.equal(unfused, adapter.heldout_outputs(fresh, None))
    assert fuse_site_gemms(fresh.model) == n_fused
    assert torch.equal(unfused, adapter.heldout_outputs(fresh, None))


class Float64Torch(types.ModuleType):
    """``torch`` for one module, with ``torch.float32`` meaning float64: a test patches it into a
    policy module to run that module's float32 arithmetic in float64 (the fold-exactness tests)."""

    def __init__(self):
        super().__init__("torch")

    def __getattr__(self, name):
        return torch.float64 if name == "float32" else getattr(torch, name)
