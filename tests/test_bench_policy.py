"""The whole-policy latency harness on CPU with tiny policies (no timing claims): the compile
targets, the per-arm build / first-call times, and the per-component profiling pass."""
import json
import time
from pathlib import Path

import pytest
import torch

FQ_NAMES = ["void fqk::prologue_kernel<__nv_bfloat16, 4>(__nv_bfloat16 const*, float const*, signed char*, float*, int)",
            "void fqk::skinny_kernel<(fqk::Mode)2, __nv_bfloat16>(fqk::GemmArgs, int, int*, int*)",
            "void fqk::wgmma_kernel<4, 1, 2, 128>(fqk::GemmArgs, CUtensorMap, CUtensorMap)"]
GEMM_NAMES = ["sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize128x128x64_warpgroupsize1x1x1_execute_segment_k_off",
              "nvjet_tst_64x8_64x16_4x1_v_bz_TNT",
              "void cutlass::Kernel2<cutlass_80_wmma_tensorop_bf16_s161616gemm_bf16_16x16_128x1_tn_align8>(Params)",
              "void gemv2T_kernel_val<int, int, __nv_bfloat16, __nv_bfloat16, float, 128, 16, 4, 4, false>(...)"]
ATTENTION_NAMES = ["void pytorch_flash::flash_fwd_kernel<Flash_fwd_kernel_traits<64, 128, 64, 4>>(Flash_fwd_params)",
                   "fmha_cutlassF_bf16_aligned_64x64_rf_sm80(PyTorchMemEffAttention::AttentionKernel<bf16>::Params)",
                   "void at::native::(anonymous namespace)::cunn_SoftMaxForward<4, float, float, float>(...)"]
OTHER_NAMES = ["triton_poi_fused_add_mul_0", "triton_poi_fused_gelu_mul_prologue_slice_view_9",
               "triton_poi_fused_silu_w4a16_linear_3",  # Inductor names a producer after the op it feeds
               "Memcpy HtoD (Pageable -> Device)",
               "void at::native::vectorized_elementwise_kernel<4, at::native::CUDAFunctor_add<float>>(...)"]


def _tiny(policy, prepare: bool = True):
    from fq.adapters.registry import get_adapter
    from fq.policies.build import build_groot_n17, build_pi05
    adapter, _ = get_adapter(policy)
    build = {"groot_n17": build_groot_n17, "pi05": build_pi05}[policy]
    model = build("tiny", seed=0, **(getattr(adapter, "latency_build", None) or {}))
    if prepare:  # as the benchmark does before it compiles the targets
        from fq.bench.policy import prepare_for_latency
        prepare_for_latency(adapter, model)
    return adapter, model


def _steps(model) -> int:
    """Denoising steps per observation, from the model's own config."""
    cfg = model.config
    return int(cfg.num_inference_steps if hasattr(cfg, "num_inference_steps") else cfg.num_inference_timesteps)


def _expected_calls(policy, steps) -> dict:
    """Calls per observation of each compile target: the prefix once, the denoiser once per step."""
    if policy == "pi05":
        return {"model.embed_prefix": 1, "model.paligemma_with_expert.paligemma.model.language_model.forward": 1,
                "model.denoise_step": steps}
    return {"backbone.forward_with_layout": 1, "action_head.vl_self_attention.forward": 1,
            "action_head.get_action_with_features": 1}


def test_kernel_categories():
    from fq.bench.policy import kernel_category, summarize_kernels
    for names, cat in ((FQ_NAMES, "fq_kernels"), (GEMM_NAMES, "float_gemm"), (ATTENTION_NAMES, "attention"),
                       (OTHER_NAMES, "other")):
        assert [kernel_category(n) for n in names] == [cat] * len(names), names
    kernels = [(FQ_NAMES[0], 10.0), (FQ_NAMES[0], 10.0), (FQ_NAMES[1], 30.0), (GEMM_NAMES[0], 100.0),
               (ATTENTION_NAMES[0], 40.0), (OTHER_NAMES[1], 6.0)]  # OTHER_NAMES[1]: not a prologue
    s = summarize_kernels(kernels, calls=2)
    assert s["ms"] == pytest.approx({"fq_kernels": 0.025, "float_gemm": 0.05, "attention": 0.02, "other": 0.003})
    assert s["launches"] == {"fq_kernels": 1.5, "float_gemm": 0.5, "attention": 0.5, "other": 0.5}
    assert s["prologue_launches"] == 1.0
    assert s["total_ms"] == pytest.approx(0.098)
    top = s["top"]
    assert top[0]["name"] == GEMM_NAMES[0][:120] and top[0]["ms"] == pytest.approx(0.05)
    assert [t["ms"] for t in top] == sorted((t["ms"] for t in top), reverse=True)
    by = {t["name"]: t for t in top}
    assert by[FQ_NAMES[0][:120]]["launches"] == 1.0 and by[FQ_NAMES[0][:120]]["ms"] == pytest.approx(0.01)
    assert len(summarize_kernels(kernels, calls=2, top_n=2)["top"]) == 2


def test_component_table_lays_the_profiled_gemm_launches_against_the_cpu_count():
    """A fused site whose consumers each ran the whole stacked GEMM (unmerged calls) shows as
    more fq GEMM launches than the model's own count, and the table says so."""
    from fq.bench.policy import FQ_KERNEL_NAMES, component_table, gemm_launch_check, summarize_kernels
    prologue, gemm = (n for n in FQ_NAMES if "prologue_kernel" in n), (n for n in FQ_NAMES if "prologue" not in n)
    prologue, gemm = next(prologue), next(gemm)
    assert "prologue_kernel" in FQ_KERNEL_NAMES

    def arm(gemms):  # one call: 2 prologues, `gemms` fq GEMMs, one float GEMM
        k = summarize_kernels([(prologue, 3.0)] * 2 + [(gemm, 9.0)] * gemms + [(GEMM_NAMES[0], 5.0)])
        return {"kernels": k, "gemm_shapes": [{"op": "w4a4", "M": 50, "K": 1024, "N": 2560, "launches": 1},
                                              {"op": "w4a16", "M": 1, "K": 1024, "N": 3072, "launches": 2}]}
    merged, unmerged = arm(3), arm(5)
    assert gemm_launch_check(merged) == (3, 3) and gemm_launch_check(unmerged) == (5, 3)
    assert gemm_launch_check({"kernels": merged["kernels"]}) is None
    lines = component_table({"arms": {"compiled_bf16": {"kernels": summarize_kernels([(GEMM_NAMES[0], 5.0)])},
                                      "fq_w4a4": merged, "fq_w8a8": unmerged}})
    row = next(line for line in lines if "fq GEMM launches (CPU)" in line)
    assert row.split()[-4:] == ["3", "(3)", "5", "(3)"], row
    warned = [line for line in lines if "counted on the CPU" in line]
    assert len(warned) == 1 and warned[0].startswith("fq_w8a8: 5 fq GEMM launches") and "not merged" in warned[0]


def test_table_names_the_arms_whose_graphs_skipped_cuda_graph_capture():
    from fq.bench.policy import table
    def arm(skips, parts):
        return {"median_ms": 40.0, "p10_ms": 39.0, "p90_ms": 41.0,
                "compile_stats": {"unique_graphs": 3, "graph_breaks": 0, "graph_break_reasons": {},
                                  "cudagraph_skips": skips, "cudagraph_partitions": parts,
                                  "cudagraph_non_static_inputs": 2 * parts}}
    out = table({"policy": "pi05", "size": "tiny", "device": "cpu", "date": "2026-12-18", "commit": "x",
                 "arms": {"compiled_bf16": arm(0, 0), "fq_w4a4": arm(2, 5)}})
    named = [line for line in out.splitlines() if "CUDA-graph capture" in line]
    assert named == ["fq_w4a4: 2 compiled graph(s) skipped CUDA-graph capture, 5 capture partition(s), "
                     "10 non-static input(s) of the recorded graphs"], out


@pytest.mark.parametrize("policy", ["groot_n17", "pi05"])
def test_compile_targets_exist_on_tiny(policy):
    adapter, model = _tiny(policy)
    from fq.bench.policy import target_name
    names = [target_name(p, m) for p, m in adapter.compile_targets]
    assert set(names) == set(_expected_calls(policy, 0))
    for path, method in adapter.compile_targets:
        assert callable(getattr(model.get_submodule(path), method))


@pytest.mark.parametrize("policy", ["groot_n17", "pi05"])
def test_timed_targets_count_calls_and_restore(policy):
    """The shim sees every call of every target, and the originals come back: the class method
    (nothing in the instance dict) or a pre-set instance attribute (a compiled wrapper)."""
    from fq.bench.policy import profile_components, timed_targets
    from fq.policies.build import make_noise, sample_actions
    adapter, model = _tiny(policy)
    obs, noise = adapter.latency_observation(model, 1), make_noise(model, 1, seed=2)
    ref = sample_actions(model, obs, noise)
    (p0, m0), *rest = adapter.compile_targets
    mod0 = model.get_submodule(p0)
    wrapper = getattr(mod0, m0)                     # stands in for a compiled callable
    setattr(mod0, m0, wrapper)
    res = profile_components(model, adapter.compile_targets, lambda: sample_actions(model, obs, noise), 2,
                             torch.device("cpu"))
    expected = _expected_calls(policy, _steps(model))
    assert {k: v["calls_per_obs"] for k, v in res["components"].items()} == expected
    assert all(v["ms_per_obs"] > 0 for v in res["components"].values())
    assert res["components_rest_ms"] >= 0          # targets do not nest: their sum fits in the call
    assert mod0.__dict__[m0] is wrapper
    for p, m in rest:
        assert m not in model.get_submodule(p).__dict__
    with pytest.raises(RuntimeError, match="boom"):  # restored on error too
        with timed_targets(model, adapter.compile_targets, torch.device("cpu")):
            raise RuntimeError("boom")
    assert mod0.__dict__[m0] is wrapper
    assert all(m not in model.get_submodule(p).__dict__ for p, m in rest)
    assert torch.equal(sample_actions(model, obs, noise), ref)


def test_compile_model_guard_filters_skip_the_module_guards_and_keep_the_inputs():
    """guards="tensors" and "modules": a compiled target no longer re-checks a module's Python
    attributes at each call (the fq modules hold several per site), so changing one after
    compiling is not seen; the default keeps every guard and recompiles. "modules" also drops the
    guards on parameters and buffers alike, where "tensors" keeps the buffers' (the fq arms'
    weights) and drops the parameters' (the float arms'); both keep the input's, so an input of
    another shape still recompiles."""
    from torch._dynamo.utils import counters

    from fq.bench.policy import compile_model

    class Scaled(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin, self.k = torch.nn.Linear(4, 4), 2
            self.register_buffer("shift", torch.randn(4))

        def forward(self, x):
            return (self.lin(x) + self.shift) * self.k
    x = torch.randn(3, 4)
    for guards, seen in (("all", True), ("tensors", False), ("modules", False)):
        m = Scaled()
        ref = m(x)
        torch._dynamo.reset()
        counters.clear()
        compile_model(m, (("", "forward"),), "default", backend="eager", guards=guards)
        torch.testing.assert_close(m.forward(x), ref)
        m.k = 3
        out = m.forward(x)
        assert torch.allclose(out, ref * 1.5) is seen, guards
        assert (counters["stats"]["unique_graphs"] == 2) is seen, (guards, dict(counters["stats"]))
        graphs = counters["stats"]["unique_graphs"]
        y = torch.randn(5, 4)
        # the input's guard holds: a new graph, traced from the module as it is now
        torch.testing.assert_close(m.forward(y), m.lin(y).add(m.shift) * 3)
        assert counters["stats"]["unique_graphs"] == graphs + 1, guards
    with pytest.raises(ValueError, match="guards must be one of all, tensors, modules"):
        compile_model(Scaled(), (("", "forward"),), "default", backend="eager", guards="none")


def _compile_check(policy, backend, guards="all"):
    from torch._dynamo.utils import counters

    from fq.bench.policy import compile_model
    from fq.policies.build import make_noise, sample_actions
    adapter, model = _tiny(policy)
    obs, noise = adapter.latency_observation(model, 1), make_noise(model, 1, seed=2)
    ref = sample_actions(model, obs, noise)
    torch._dynamo.reset()
    counters.clear()
    compile_model(model, adapter.compile_targets, "default", backend=backend, guards=guards)
    for _ in range(2):
        out = sample_actions(model, obs, noise)
        torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)
    return adapter, dict(counters["stats"]), dict(counters["graph_break"])


@pytest.mark.slow
@pytest.mark.parametrize("policy,guards", [("groot_n17", "all"), ("pi05", "all"), ("groot_n17", "modules"),
                                           ("pi05", "modules")])
def test_compiled_targets_match_eager_dynamo(policy, guards):
    """Per-component compile (dynamo with the eager backend) gives the uncompiled actions, also with
    the modules' guards dropped (the calls then rely on every target seeing its modules as they were
    when compiled: the per-observation caches and each step's state must not be module attributes
    that change between calls); pi0.5's three targets trace whole: one graph each, denoise_step's
    reused for all steps."""
    adapter, stats, breaks = _compile_check(policy, "eager", guards)
    if policy == "pi05":
        assert stats["unique_graphs"] == len(adapter.compile_targets)
        assert not breaks


@pytest.mark.slow
def test_compiled_targets_match_eager_inductor_pi05():
    """Inductor on CPU (the tiny pi0.5; on a 2-core CPU about 45 s with a warm Inductor cache, about
    2 min with an empty one): same actions within float32 tolerance."""
    adapter, stats, breaks = _compile_check("pi05", "inductor")
    assert stats["unique_graphs"] == len(adapter.compile_targets)
    assert not breaks


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["groot_n17", "pi05"])
def test_policy_bench_harness_on_tiny_cpu(policy, tmp_path):
    from fq.bench.policy import run, table
    res = run(policy, ["eager_bf16", "fq_w4a4"], size="tiny", device="cpu", warmup=1, iterations=3, calib_obs=1,
              out_dir=tmp_path, compile_mode="none", profile_calls=2)
    arms = res["arms"]
    assert "error" not in arms["eager_bf16"], arms["eager_bf16"]
    assert "error" not in arms["fq_w4a4"], arms["fq_w4a4"]
    adapter, model = _tiny(policy)
    expected = _expected_calls(policy, _steps(model))
    for a in ("eager_bf16", "fq_w4a4"):
        r = arms[a]
        assert r["p10_ms"] <= r["median_ms"] <= r["p90_ms"]
        assert "components_error" not in r, r["components_error"]
        assert {k: v["calls_per_obs"] for k, v in r["components"].items()} == expected
        assert all(v["ms_per_obs"] > 0 for v in r["components"].values())
        assert r["components_rest_ms"] >= 0 and r["components_calls"] == 2
        assert r["first_call_s"] > 0 and r["build_s"] >= r["load_s"] > 0
        assert "kernels" not in r                   # CUDA only
    assert arms["fq_w4a4"]["build_s"] == pytest.approx(arms["fq_w4a4"]["load_s"] + arms["fq_w4a4"]["quantize_s"])
    assert arms["fq_w4a4"]["gate"]["pass"]  # on CPU both paths are the reference: identical
    gate = arms["fq_w4a4"]["gate"]
    assert gate["worst_rel_l2"] == 0.0 and gate["code_agreement"] == 1.0 and gate["actions_rel_l2"] == 0.0
    assert gate["consumers"] > 0 and gate["calls"] >= gate["consumers"]
    assert arms["fq_w4a4"]["storage"]["ratio_to_bf16"] < 0.35
    # the AdaLN/adaRMS site is one stacked W4A16 GEMV per denoising step, over all its consumers
    from fq.adapters.base import LoadedPolicy
    (spec,) = [s for s in adapter.sites(LoadedPolicy(model, "tiny", None, None)) if s.role == "adaln"]
    rows = sum(model.get_submodule(c).out_features for c in spec.consumers)
    w4a16 = [r for r in arms["fq_w4a4"]["gemm_shapes"] if r["op"] == "w4a16"]
    assert arms["fq_w4a4"]["fused_weight_only_sites"] == 1
    assert w4a16 == [{"op": "w4a16", "M": 1, "K": spec.channels, "N": rows, "launches": _steps(model)}], w4a16
    saved = json.loads(open(res["written"]).read())
    assert saved["policy"] == policy and saved["commit"] is not None
    assert "written" not in saved  # the path of the machine that ran it stays out of the file
    assert saved["arms"]["eager_bf16"]["components"] == arms["eager_bf16"]["components"]
    text = table(res)
    steps_cell = f"x{expected['model.denoise_step' if policy == 'pi05' else 'action_head.get_action_with_features']:<5d}"
    assert "components: ms per observation" in text and steps_cell in text


@pytest.mark.slow
def test_policy_bench_compiled_arm_records_first_call(tmp_path):
    """A compiled arm (dynamo, eager backend): the first call carries the tracing, seconds against
    milliseconds per timed call; the shims wrap the compiled targets and see every step."""
    import platform
    from fq.bench.policy import compile_cache_file, run, table
    before = torch.get_float32_matmul_precision()
    # a compile cache that is not one: reported, and the arm compiles from nothing
    bad = compile_cache_file(tmp_path, "pi05", platform.processor() or "cpu")
    bad.write_bytes(b"garbage")
    res = run("pi05", ["compiled_bf16"], size="tiny", device="cpu", warmup=2, iterations=3, out_dir=None,
              compile_mode="default", compile_backend="eager", profile_calls=2, fp32_matmul="medium",
              compile_cache=tmp_path, compile_cache_out=tmp_path / "out")
    # (no file of the arm's own: the policy's file, as runs before per-arm files wrote it)
    cc = res["arms"]["compiled_bf16"]["compile_cache"]
    assert cc["file"] == bad.name and cc["loaded"] is None and bad.name in cc["load_error"], cc
    # what the process compiled is written to the arm's file in the out folder (nothing from this
    # arm: Dynamo alone leaves no Inductor artifact; earlier tests' Inductor graphs in this process
    # may be there), and the unreadable input stays as it was
    own = compile_cache_file(tmp_path / "out", "pi05", platform.processor() or "cpu", "compiled_bf16")
    assert (cc["written"] is None) == (not own.exists()), cc
    assert bad.read_bytes() == b"garbage"
    assert "compile cache " + bad.name + ": not used" in table(res)
    assert res["float32_matmul_precision"] == "medium" and torch.get_float32_matmul_precision() == before
    r = res["arms"]["compiled_bf16"]
    assert "error" not in r and "components_error" not in r, r
    assert r["compile_mode"] == "default" and r["compile_backend"] == "eager"
    assert r["first_call_s"] * 1e3 > 3 * r["median_ms"]
    # the compilation phases of this arm, Dynamo's among them, none longer than the first call
    phases = r["compile_phase_s"]
    assert phases and any("compile" in k for k in phases), phases
    assert all(0 < t <= r["first_call_s"] for t in phases.values()), (phases, r["first_call_s"])
    _, model = _tiny("pi05")
    assert r["components"]["model.denoise_step"]["calls_per_obs"] == _steps(model)


def test_profiling_failure_keeps_timing(monkeypatch):
    import fq.bench.policy as bp

    def broken(*a, **k):
        raise RuntimeError("shim failed")
    monkeypatch.setattr(bp, "profile_components", broken)
    res = bp.run("groot_n17", ["eager_bf16"], size="tiny", device="cpu", warmup=1, iterations=2, out_dir=None,
                 compile_mode="none")
    r = res["arms"]["eager_bf16"]
    assert "error" not in r and r["median_ms"] > 0 and r["first_call_s"] > 0
    assert r["components_error"].startswith("components: RuntimeError: shim failed")
    assert "components" not in r
    assert "profiling failed" in bp.table(res)


def test_groot_latency_prepare_keeps_actions_and_skips_the_cache():
    """GR00T's latency preparation (every arm) turns off the backbone's unused key/value cache,
    gives the backbone its layout forward and computes the DiT's cross-attention K/V of
    vl_embeds once per observation: the actions are bit-identical, no decoder layer is handed a
    cache, and each cross-attention K/V projection computes once per observation instead of once
    per denoising step."""
    from fq.policies.build import make_noise, sample_actions
    adapter, model = _tiny("groot_n17", prepare=False)
    obs, noise = adapter.latency_observation(model, 1), make_noise(model, 1, seed=2)
    layer0 = model.backbone.model.model.language_model.layers[0]
    seen = []
    hook = layer0.register_forward_pre_hook(lambda m, a, kw: seen.append(kw.get("past_key_values")), with_kwargs=True)
    cross = [m for m in model.action_head.model.modules() if getattr(m, "is_cross_attention", False)]
    assert cross
    computed = []
    for attn in cross:  # count the real computations under the memo: the linear's own F.linear
        inner = attn.to_k.forward
        attn.to_k.forward = lambda x, inner=inner: computed.append(1) or inner(x)
    ref = sample_actions(model, obs, noise)
    steps = _steps(model)
    assert len(computed) == steps * len(cross)
    assert seen and seen[-1] is not None         # lerobot's forward fills a cache nobody reads
    note = adapter.latency_prepare(model)
    assert "use_cache=False" in note and "layout forward" in note and f"{2 * len(cross)} cross-attention" in note
    assert getattr(type(model.backbone), "_fq_layout_forward", False)
    computed.clear()
    seen.clear()
    out = sample_actions(model, obs, noise)
    assert len(computed) == len(cross)           # once per observation
    out2 = sample_actions(model, adapter.latency_observation(model, 3), noise)
    assert len(computed) == 2 * len(cross)       # a new observation computes afresh
    hook.remove()
    assert torch.equal(out, ref) and not torch.equal(out2, ref)
    assert model.backbone.model.model.language_model.config.use_cache is False
    assert len(seen) == 2 and all(c is None for c in seen)


def test_memo_is_bypassed_while_compiling():
    from fq.memo import memoize_same_input
    lin = torch.nn.Linear(8, 4)
    memoize_same_input(lin)
    x = torch.randn(3, 8)
    assert lin(x) is lin(x)                      # eager: the same output object comes back
    x.mul_(2)
    assert torch.allclose(lin(x), torch.nn.functional.linear(x, lin.weight, lin.bias))  # in-place update: recomputed
    f = torch.compile(lambda t: lin(t) + lin(t), backend="eager", fullgraph=True)
    torch.testing.assert_close(f(x), 2 * torch.nn.functional.linear(x, lin.weight, lin.bias))


@pytest.mark.parametrize("policy", ["groot_n17", "pi05"])
def test_policy_bench_whole_compile_scope(policy):
    """--compile-scope whole: the adapter's whole-call targets (dynamo, eager backend) trace and
    run, each called once per observation."""
    from fq.bench.policy import run, target_name
    adapter, model = _tiny(policy)
    res = run(policy, ["compiled_bf16"], size="tiny", device="cpu", warmup=1, iterations=2, out_dir=None,
              compile_mode="default", compile_backend="eager", profile_calls=1, compile_scope="whole")
    r = res["arms"]["compiled_bf16"]
    assert "error" not in r and "components_error" not in r, r
    names = [target_name(p, m) for p, m in adapter.compile_targets_whole]
    assert res["compile_scope"] == "whole" and res["compile_targets"] == names
    assert {k: v["calls_per_obs"] for k, v in r["components"].items()} == dict.fromkeys(names, 1)


def test_quantized_gemm_shapes_counts_one_launch_per_fused_site(rng):
    """A fused gate/up site is one launch of its stacked width per input, a fused weight-only site
    one per input value; an unfused consumer and an unfused weight-only linear are one launch
    each; the rows are counted per shape over the run."""
    from fq.bench.policy import quantized_gemm_shapes
    from fq.qlinear import QuantLinear, SitePrologue, WeightOnlyLinear, fuse_site_gemms
    from fq.transforms import BlockHadamard, Transform
    T = Transform.fold_before(torch.rand(128, generator=rng) + 0.5, BlockHadamard(64))

    def codes(n, k):
        return torch.randint(-7, 8, (n, k), generator=rng, dtype=torch.int8)
    site = SitePrologue("L0.gateup", T, 4)
    gate, up = (QuantLinear(n, codes(48, 128), torch.rand(48, generator=rng) + 0.1, None, 4, site) for n in ("g", "u"))
    down = QuantLinear("d", codes(128, 48), torch.rand(128, generator=rng) + 0.1, None, 8,
                       SitePrologue("L0.down", Transform.identity(), 8))
    ada = WeightOnlyLinear("ada", codes(96, 32), torch.rand(96, generator=rng) + 0.1, None)
    # a weight-only modulation site of three consumers: pi0.5 feeds them one tensor per step,
    # GR00T a fresh silu(temb) per block (equal values: one call once compiled)
    mod = [WeightOnlyLinear(f"m{i}", codes(64, 48), torch.rand(64, generator=rng) + 0.1, None, site="adaln")
           for i in range(3)]
    model = torch.nn.ModuleList([gate, up, down, ada, *mod])
    assert fuse_site_gemms(model) == 2

    def run():
        for tokens in (5, 5, 3):
            x = torch.randn(tokens, 128, generator=rng)
            down(gate(x) * up(x))
        ada(torch.randn(1, 32, generator=rng))
        for _ in range(2):  # two steps, one input each
            cond = torch.randn(1, 48, generator=rng)
            [m(cond) for m in mod]
        for _ in range(3):
            temb = torch.randn(1, 48, generator=rng)
            [m(torch.nn.functional.silu(temb)) for m in mod]
    got = quantized_gemm_shapes(model, run)
    assert got == [{"op": "w4a16", "M": 1, "K": 48, "N": 192, "launches": 5},
                   {"op": "w4a4", "M": 5, "K": 128, "N": 96, "launches": 2},
                   {"op": "w8a8", "M": 5, "K": 48, "N": 128, "launches": 2},
                   {"op": "w4a16", "M": 1, "K": 32, "N": 96, "launches": 1},
                   {"op": "w4a4", "M": 3, "K": 128, "N": 96, "launches": 1},
                   {"op": "w8a8", "M": 3, "K": 48, "N": 128, "launches": 1}]
    assert all(not m._forward_pre_hooks for m in model)  # hooks removed


def test_groot_compiled_arms_are_one_graph_per_target_without_breaks():
    """With the backbone's layout forward, each compile target of both arms is one graph with no
    break (stock lerobot/transformers code broke inside every decoder layer, 39 graphs at the full
    depth); the fq arm compiles exactly the float control's graphs."""
    from fq.adapters.registry import get_adapter
    from fq.bench.policy import run
    adapter, _ = get_adapter("groot_n17")
    for arm in ("compiled_bf16", "fq_w4a4"):
        res = run("groot_n17", [arm], size="tiny", device="cpu", warmup=1, iterations=1, out_dir=None,
                  compile_mode="default", compile_backend="eager", profile_calls=0)
        r = res["arms"][arm]
        assert "error" not in r, r
        cs = r["compile_stats"]  # this arm's own counts (the counters are cleared before it compiles)
        assert cs["graph_breaks"] == 0 and not cs["graph_break_reasons"], cs
        assert cs["unique_graphs"] == len(adapter.compile_targets), cs
        assert cs["cudagraph_skips"] == cs["cudagraph_partitions"] == cs["cudagraph_non_static_inputs"] == 0, cs


def test_each_arm_frees_the_previous_arms_policy_before_it_loads(monkeypatch):
    """An arm's peak memory is its own: when the next arm loads, nothing holds the previous arm's
    policy any more (a closure over it did, so every later arm's peak counted two policies)."""
    import gc
    import weakref

    import fq.bench.policy as bp
    loaded, alive_at_load = [], []
    real_load = bp._load

    def load(*a, **k):
        gc.collect()
        alive_at_load.append(sum(r() is not None for r in loaded))
        out = real_load(*a, **k)
        loaded.append(weakref.ref(out.model))
        return out
    monkeypatch.setattr(bp, "_load", load)
    res = bp.run("pi05", ["eager_bf16", "fq_w4a4", "compiled_bf16"], size="tiny", device="cpu", warmup=1,
                 iterations=1, out_dir=None, compile_mode="default", compile_backend="eager", profile_calls=0)
    assert all("error" not in r for r in res["arms"].values())
    assert alive_at_load == [0, 0, 0], alive_at_load


def test_gpu_timeline_counts_overlaps_once_and_finds_the_idle_gaps():
    """Busy time is the union of the kernel intervals (checked against a microsecond grid drawn
    from the same random intervals), idle time the span minus busy, gaps largest first."""
    from fq.bench.policy import gpu_timeline
    g = torch.Generator().manual_seed(5)
    starts = torch.randint(0, 5000, (200,), generator=g).tolist()
    lens = torch.randint(0, 40, (200,), generator=g).tolist()
    iv = [(a + 1000, a + 1000 + n) for a, n in zip(starts, lens)]
    grid = torch.zeros(8000, dtype=torch.bool)
    for a, b in iv:
        grid[a:b] = True
    t = gpu_timeline(iv)
    span = max(b for _, b in iv) - min(a for a, _ in iv)
    assert t["busy_ms"] == pytest.approx(int(grid.sum()) / 1e3)
    assert t["span_ms"] == pytest.approx(span / 1e3)
    assert t["idle_ms"] == pytest.approx((span - int(grid.sum())) / 1e3)
    hand = gpu_timeline([(10, 20), (15, 30), (130, 140), (40, 50)])
    assert hand["busy_ms"] == pytest.approx(0.040) and hand["idle_ms"] == pytest.approx(0.090)
    assert hand["gaps"] == 2 and [x["ms"] for x in hand["top_gaps"]] == pytest.approx([0.080, 0.010])
    assert hand["top_gaps"][0]["at_ms"] == pytest.approx(0.040)
    assert gpu_timeline([])["busy_ms"] == 0.0


def test_kernel_profile_times_from_a_cuda_only_pass_and_traces_in_a_second(monkeypatch, tmp_path):
    """profile_kernels takes kernel times and the idle time from a call profiled with CUDA
    activity only; the Chrome trace (CPU operators too) comes from a second call, whose own
    timeline is kept apart. torch.profiler is replaced by a stand-in whose CPU-recording pass
    spreads the same kernels further apart, as the slower dispatch does."""
    import types

    import torch.profiler as tp
    from torch.autograd import DeviceType

    import fq.bench.policy as bp

    passes, exported = [], []

    def event(name, a, b, dev=DeviceType.CUDA, annotation=False):
        return types.SimpleNamespace(name=name, device_type=dev, is_user_annotation=annotation,
                                     time_range=types.SimpleNamespace(start=a, end=b, elapsed_us=lambda: b - a))

    class FakeProfile:
        def __init__(self, activities):
            self.cpu = tp.ProfilerActivity.CPU in activities
            passes.append(sorted(str(a) for a in activities))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def events(self):
            stretch = 3 if self.cpu else 1  # the CPU-recording pass: longer gaps between kernels
            return [event("fqk::prologue_kernel<8>", 0, 4), event("nvjet_tst_64x8", 4 + 6 * stretch, 14 + 6 * stretch),
                    event("annotation", 0, 30, annotation=True), event("aten::mm", 0, 2, dev=DeviceType.CPU),
                    event("cudaGraphLaunch", 1, 1 + 7 * stretch, dev=DeviceType.CPU),
                    event("cudaGraphLaunch", 40, 42, dev=DeviceType.CPU)]

        def export_chrome_trace(self, path):
            exported.append((path, self.cpu))

    monkeypatch.setattr(tp, "profile", FakeProfile)
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: None)
    calls = []
    out = bp.profile_kernels(lambda: calls.append(1), torch.device("cuda"), trace=tmp_path / "t.json.gz")
    assert len(calls) == 2 and passes[0] == [str(tp.ProfilerActivity.CUDA)] and len(passes[1]) == 2
    assert out["timeline"]["idle_ms"] == pytest.approx(0.006) and out["timeline"]["busy_ms"] == pytest.approx(0.014)
    assert out["ms"]["fq_kernels"] == pytest.approx(0.004) and out["ms"]["float_gemm"] == pytest.approx(0.010)
    assert out["launches"]["fq_kernels"] == 1 and out["prologue_launches"] == 1 and out["total_ms"] == pytest.approx(0.014)
    assert out["timeline_cpu_profiled"]["idle_ms"] == pytest.approx(0.018)
    launches = out["graph_launch_cpu_ms"]  # from the CPU-recording pass only
    assert launches["calls"] == 2 and launches["ms"] == pytest.approx(0.023) and launches["max_ms"] == pytest.approx(0.021)
    assert exported == [(str(tmp_path / "t.json.gz"), True)] and out["trace"] == "t.json.gz"
    passes.clear()
    out = bp.profile_kernels(lambda: calls.append(1), torch.device("cuda"))
    assert len(passes) == 1 and "timeline_cpu_profiled" not in out and "trace" not in out
    assert "graph_launch_cpu_ms" not in out


def test_stock_forwards_map_the_targets_back_and_keep_lerobots_backbone(tmp_path):
    """--stock-forwards: every arm with lerobot's backbone forward (its compile target back to
    ``backbone.forward``), recorded under its own file name."""
    from fq.adapters.registry import get_adapter
    from fq.bench.policy import latency_targets, run, target_name
    adapter, _ = get_adapter("groot_n17")
    assert [target_name(*t) for t in latency_targets(adapter, "components", False)][0] == "backbone.forward"
    assert latency_targets(adapter, "whole", True)[0] == ("backbone", "forward_with_layout")
    pi05, _ = get_adapter("pi05")  # no engine-style forwards: the same targets either way
    assert latency_targets(pi05, "components", False) == latency_targets(pi05, "components", True)
    with pytest.raises(ValueError, match="compile_scope"):
        latency_targets(adapter, "some")
    res = run("groot_n17", ["compiled_bf16"], size="tiny", device="cpu", warmup=1, iterations=1, out_dir=tmp_path,
              compile_mode="default", compile_backend="eager", profile_calls=0, engine_forwards=False)
    r = res["arms"]["compiled_bf16"]
    assert "error" not in r, r
    assert "lerobot's forward" in r["prepared"] and r["compile_stats"]["graph_breaks"] > 0
    assert res["engine_forwards"] is False and "stock_forwards" in res["written"]


_TWO_SAVES = """
import sys, torch
from torch._dynamo.utils import counters
from fq.bench.policy import load_compile_cache, save_compile_cache
from pathlib import Path
mode, a, b = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
if mode == "load":
    print("loaded", load_compile_cache(a)["loaded"], load_compile_cache(b)["loaded"])
gen = torch.Generator().manual_seed(1)
x, w, v = torch.randn(8, 16, generator=gen), torch.randn(16, 4, generator=gen), torch.randn(3, 4, generator=gen)
# extern matmuls and views only: Inductor caches each graph without building C++
f = torch.compile(lambda x, w: (x @ w).t(), backend="inductor")
torch.testing.assert_close(f(x, w), (x @ w).t())
if mode == "save":
    print("a", save_compile_cache(a, fresh=True))
torch._dynamo.reset()
g = torch.compile(lambda x, w, v: (v @ (x @ w).t()).t(), backend="inductor")
torch.testing.assert_close(g(x, w, v), (v @ (x @ w).t()).t())
if mode == "save":
    print("b", save_compile_cache(b, fresh=True))
print("hits", counters["inductor"]["fxgraph_cache_hit"], "misses", counters["inductor"]["fxgraph_cache_miss"])
"""


@pytest.mark.slow
def test_compile_caches_of_two_arms_saved_in_one_process_load_in_a_fresh_one(tmp_path):
    """Two compiled arms in one process, each saved with fresh=True to its own file (as run()
    does, named by compile_cache_file): a fresh process with an empty Inductor folder of its own
    loads both and compiles neither graph. (Saved twice without it, torch 2.11 keeps only the
    second save's graphs loadable: the first arm of a same-process run then recompiled on every
    later machine.) No temporary file is left, and a file that is not a cache is refused with its
    name."""
    import os
    import subprocess
    import sys
    from fq.bench.policy import compile_cache_file, load_compile_cache
    a = compile_cache_file(tmp_path, "groot_n17", "NVIDIA H200", "compiled_bf16")
    b = compile_cache_file(tmp_path, "groot_n17", "NVIDIA H200", "fq_w4a4")
    assert (a.name, b.name) == ("compile-groot_n17-compiled_bf16-h200.bin", "compile-groot_n17-fq_w4a4-h200.bin")
    for mode, cache in (("save", "inductor-a"), ("load", "inductor-b")):
        env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / cache), "TORCHINDUCTOR_FX_GRAPH_CACHE": "1"}
        out = subprocess.run([sys.executable, "-c", _TWO_SAVES, mode, str(a), str(b)], env=env, capture_output=True,
                             text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-2000:]
        if mode == "save":
            assert "hits 0 misses 2" in out.stdout, out.stdout
            assert "'inductor': 1" in out.stdout.splitlines()[1], out.stdout  # b holds g's graph alone
            assert a.is_file() and b.is_file() and not list(tmp_path.glob("*.tmp")), list(tmp_path.iterdir())
    assert "loaded {'aot_autograd': 1, 'inductor': 1} {'aot_autograd': 1, 'inductor': 1}" in out.stdout, out.stdout
    assert "hits 2 misses 0" in out.stdout, out.stdout
    bad = tmp_path / "compile-pi05-h200.bin"
    bad.write_bytes(b"not a cache")
    with pytest.raises(ValueError, match="compile-pi05-h200.bin"):
        load_compile_cache(bad)


def test_time_call_keeps_the_garbage_collector_off_only_during_the_timed_calls():
    """time_call: the warm-ups run with the collector as the caller had it, the timed calls with
    it off, and the caller's setting comes back afterwards (also when a timed call raises)."""
    import gc
    from fq.bench.policy import time_call
    seen = []
    r = time_call(lambda: seen.append(gc.isenabled()), warmup=3, iterations=5, device=torch.device("cpu"))
    assert gc.isenabled()
    assert seen == [True] * 3 + [False] * 5 and r["iterations"] == 5 and r["gc_during_timing"] is False
    calls = []

    def boom():
        calls.append(1)
        if len(calls) > 2:
            raise RuntimeError("timed call fails")
    with pytest.raises(RuntimeError, match="timed call fails"):
        time_call(boom, warmup=2, iterations=4, device=torch.device("cpu"))
    assert gc.isenabled()
    gc.disable()
    try:  # a caller that had it off keeps it off
        time_call(lambda: None, warmup=1, iterations=2, device=torch.device("cpu"))
        assert not gc.isenabled()
    finally:
        gc.enable()


def _fake_cuda_clock(monkeypatch) -> dict:
    """Stand-ins for CUDA events (they read ``clock["gpu"]``, which the fake work advances) and for
    the synchronization; returns the clock."""
    clock = {"gpu": 0.0}

    class Event:
        def __init__(self, enable_timing=False):
            self.t = None

        def record(self):
            self.t = clock["gpu"]

        def elapsed_time(self, other):
            return other.t - self.t

    monkeypatch.setattr(torch.cuda, "Event", Event)
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: None)
    return clock


def _spin(ms: float) -> None:
    """Busy-wait ``ms`` of host time."""
    t = time.perf_counter()
    while time.perf_counter() - t < ms / 1e3:
        pass


def test_time_call_reports_the_host_time_to_return_apart_from_the_call(monkeypatch):
    """host_median_ms is the CPU's time inside fn (its launches), the latency the stream time
    between events around it: a call that returns at once while its work runs on keeps the two
    apart. CUDA events and the synchronization are stand-ins whose clock the fake work advances."""
    import fq.bench.policy as bp
    clock = _fake_cuda_clock(monkeypatch)

    def fn():  # 2 ms on the host; then the GPU works 9 ms more past the end event's record
        _spin(2.0)
        clock["gpu"] += 11.0

    r = bp.time_call(fn, warmup=1, iterations=5, device=torch.device("cuda"))
    assert r["median_ms"] == pytest.approx(11.0)
    assert 2.0 <= r["host_median_ms"] < 11.0
    cpu = bp.time_call(lambda: None, warmup=1, iterations=3, device=torch.device("cpu"))
    assert cpu["host_median_ms"] == cpu["median_ms"]


def test_component_table_shows_the_gpu_idle_time_graph_launches_and_host_time():
    """The rows that tell a host-bound call from a GPU-bound one: the GPU's idle time in the
    profiled call and its longest gap, the CPU time of the graph launches, and the timed calls'
    host time, each under its arm (a dash where an arm has none)."""
    from fq.bench.policy import component_table, gpu_timeline, summarize_kernels
    k = summarize_kernels([(GEMM_NAMES[0], 5.0)])
    k["timeline"] = gpu_timeline([(0, 1000), (6000, 9000), (9500, 10000)])  # idle 5.0 + 0.5 ms
    k["graph_launch_cpu_ms"] = {"ms": 4.25, "calls": 1, "max_ms": 4.25}
    lines = component_table({"arms": {"compiled_bf16": {"kernels": k, "host_median_ms": 6.5},
                                      "fq_w4a4": {"kernels": summarize_kernels([(FQ_NAMES[1], 3.0)])}}})
    def row(label):
        return next(line for line in lines if line.strip().startswith(label)).split()[len(label.split()):]
    assert row("GPU idle in call ms") == ["5.50", "-"], lines
    assert row("longest idle gap ms") == ["5.00", "-"]
    assert row("cudaGraphLaunch CPU") == ["4.25", "x1", "-"]
    assert row("host ms (timed calls)") == ["6.50", "-"]


def test_arm_processes_merge_the_records_and_keep_an_arm_that_wrote_none(monkeypatch, tmp_path):
    """run_arm_processes: one child process per arm with that arm alone and its own --out; their
    records merged in the order run, the speedups derived across processes, and an arm whose
    process died kept with its exit status instead of being dropped."""
    import subprocess
    import fq.bench.policy as bp
    calls = []

    def fake_run(cmd):
        calls.append(cmd)
        arm, out = cmd[cmd.index("--arms") + 1], Path(cmd[cmd.index("--out") + 1])
        assert cmd[cmd.index("--policy") + 1] == "pi05" and "--seed" in cmd
        if arm == "fq_w8a8":
            return subprocess.CompletedProcess(cmd, -9)
        ms = {"compiled_bf16": 40.0, "fq_w4a4": 32.0}[arm]
        rec = {"policy": "pi05", "size": "tiny", "device": "cpu", "date": "2026-12-22", "commit": "abc",
               "partial": False, "arm_order": [arm],
               "arms": {arm: {"median_ms": ms, "p10_ms": ms - 1, "p90_ms": ms + 1,
                              "compile_cache": {"file": f"compile-pi05-{arm}-cpu.bin", "loaded": None}}}}
        (out / "policy-pi05-tiny-cpu-2026-12-22.json").write_text(json.dumps(rec))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(subprocess, "run", fake_run)
    res = bp.run_arm_processes("pi05", ["fq_w8a8", "compiled_bf16", "fq_w4a4"], ["--seed", "3"], tmp_path)
    assert [c[c.index("--arms") + 1] for c in calls] == ["fq_w8a8", "compiled_bf16", "fq_w4a4"]
    assert len({c[c.index("--out") + 1] for c in calls}) == 3
    assert list(res["arms"]) == ["fq_w8a8", "compiled_bf16", "fq_w4a4"]
    assert res["arm_processes"] is True and res["arm_order"] == ["fq_w8a8", "compiled_bf16", "fq_w4a4"]
    assert "exit status -9" in res["arms"]["fq_w8a8"]["error"]
    assert res["arms"]["fq_w4a4"]["speedup_vs_compiled"] == pytest.approx(40.0 / 32.0)
    assert "compile cache compile-pi05-fq_w4a4-cpu.bin: none to install" in bp.table(res)
    saved = json.loads((tmp_path / "policy-pi05-tiny-cpu-2026-12-22.json").read_text())
    assert saved["partial"] is False and saved["arms"]["fq_w4a4"]["median_ms"] == 32.0
    assert "ERROR" in bp.table(res) and "its own process" in bp.table(res)
    with pytest.raises(ValueError, match="--out"):
        bp.run_arm_processes("pi05", ["fq_w4a4"], ["--out", "x"], tmp_path)


def test_arm_cache_files_are_per_arm_and_fall_back_to_the_policys(tmp_path):
    from fq.bench.policy import compile_cache_file
    assert compile_cache_file(tmp_path, "pi05", "NVIDIA H100 80GB HBM3", "fq_w4a4").name == "compile-pi05-fq_w4a4-h100.bin"
    assert compile_cache_file(tmp_path, "pi05", "NVIDIA H100 80GB HBM3").name == "compile-pi05-h100.bin"


@pytest.mark.slow
def test_policy_main_runs_each_arm_in_its_own_process_on_tiny_cpu(tmp_path):
    """The command line end to end: two arms, two child processes, one merged record whose
    arms each carry their own process's wall time and a passing gate."""
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "fq.bench", "policy", "--policy", "groot_n17", "--size", "tiny",
                          "--device", "cpu", "--arms", "eager_bf16,fq_w4a4", "--warmup", "1", "--iterations", "2",
                          "--compile-mode", "none", "--profile-calls", "0", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=900, cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr[-3000:]
    (path,) = tmp_path.glob("policy-groot_n17-tiny-*.json")
    rec = json.loads(path.read_text())
    assert rec["arm_processes"] is True and rec["partial"] is False
    assert list(rec["arms"]) == ["eager_bf16", "fq_w4a4"]
    for arm in rec["arms"].values():
        assert "error" not in arm, arm
        assert arm["process_s"] > arm["build_s"] > 0
    assert rec["arms"]["fq_w4a4"]["gate"]["pass"]
    assert "[1/2] eager_bf16" in out.stdout and "[2/2] fq_w4a4" in out.stdout


def test_each_arms_process_gets_every_option_but_policy_arms_out_and_same_process():
    """child_argv, read off the parser: every option set to a value other than its default is
    forwarded, parses back to the same value in the child, and the options run_arm_processes sets
    itself (or that choose the processes) are not; an option at its default may be left out."""
    import argparse
    from fq.bench.policy import _NOT_FORWARDED, child_argv, parser
    p = parser()
    argv, expect = ["--policy", "pi05", "--arms", "compiled_bf16,fq_w4a4", "--out", "o"], {}
    for act in p._actions:
        if not act.option_strings or isinstance(act, argparse._HelpAction) or act.dest in _NOT_FORWARDED:
            continue
        if act.nargs == 0:
            argv.append(act.option_strings[0])
            expect[act.dest] = not act.default
        else:
            value = (next(c for c in act.choices if c != act.default) if act.choices else
                     7 if act.type is int else f"v-{act.dest}")
            argv += [act.option_strings[0], str(value)]
            expect[act.dest] = value
    a = p.parse_args(argv)
    child = child_argv(p, a)
    back = vars(p.parse_args(["--policy", "pi05", *child]))
    assert {k: back[k] for k in expect} == expect
    assert not any(f in child for f in ("--policy", "--arms", "--out", "--same-process")), child
    assert "--stock-forwards" in child and "--trace-dir" in child
    plain = child_argv(p, p.parse_args(["--policy", "pi05"]))
    assert "--stock-forwards" not in plain and "--trace-dir" not in plain and "--warmup" not in plain
    assert vars(p.parse_args(["--policy", "pi05", *plain])) == vars(p.parse_args(["--policy", "pi05"]))


def test_a_variant_run_is_written_under_a_name_of_its_own(tmp_path):
    """The A/B variants of a run (the fq kernels without PDL, compiled prologues, lerobot's own
    forwards) never overwrite the protocol run's file of the same day, and the table's title
    names them."""
    from fq.bench.policy import _write, table
    base = {"policy": "pi05", "size": "full", "device": "NVIDIA H200", "date": "2026-12-25", "commit": "x",
            "arms": {}}
    variants = [{}, {"kernels_pdl": False}, {"prologue_impl": "compiler"},
                {"kernels_pdl": False, "prologue_impl": "compiler", "engine_forwards": False}]
    for v in variants:
        _write({**base, **v}, tmp_path, partial=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "policy-pi05-h200-2026-12-25.json", "policy-pi05-nopdl-h200-2026-12-25.json",
        "policy-pi05-prologue_compiler-h200-2026-12-25.json",
        "policy-pi05-stock_forwards-nopdl-prologue_compiler-h200-2026-12-25.json"]
    title = table({**base, "kernels_pdl": False, "prologue_impl": "compiler"}).splitlines()[0]
    assert "without PDL (FQ_KERNELS_PDL=0)" in title and "compiled prologues: compiler (FQ_PROLOGUE)" in title
    assert "PDL" not in table(base).splitlines()[0]


def test_stack_float_gives_the_float_arms_the_fq_arms_layout_of_the_modulation(tmp_path):
    """--stack-float: the float arms' weight-only sites (those the W4A4 preset runs weight-only:
    pi0.5's adaRMS modulation) become one stacked float GEMM each; the fq arms are left to their
    own fusion; the record says so and gets a file name of its own."""
    from fq.adapters.registry import get_adapter
    from fq.bench.policy import _load, float_weight_only_sites, run, table
    adapter, _ = get_adapter("pi05")
    loaded = _load(adapter, "tiny", "cpu", torch.float32, 0)
    sites = float_weight_only_sites(adapter, loaded)
    (name, paths), = sites.items()
    assert name.endswith(".adaln") and len(paths) >= 3 and all(p.endswith(".dense") for p in paths), sites
    res = run("pi05", ["compiled_bf16", "eager_bf16"], size="tiny", device="cpu", warmup=1, iterations=1,
              out_dir=tmp_path, compile_mode="default", compile_backend="eager", profile_calls=0, stack_float=True)
    assert res["stack_float"] is True
    assert all(r["stacked_float_sites"] == 1 for r in res["arms"].values()), res["arms"]
    # the compiled call against the same call eagerly (the stack's one wide GEMM against the eager
    # first reader's own rows: float32 rounding apart at most); none for the eager arm
    assert 0.0 <= res["arms"]["compiled_bf16"]["compiled_vs_eager_rel_l2"] < 1e-5
    assert "compiled_vs_eager_rel_l2" not in res["arms"]["eager_bf16"]
    assert "compiled call against the same call eagerly, actions rel. L2: compiled_bf16 " in table(res)
    (written,) = tmp_path.glob("policy-*.json")
    assert written.name.startswith("policy-pi05-tiny-stacked_float-") and written.name.endswith(f"-{res['date']}.json")


def test_replay_probe_splits_a_call_at_its_graph_replays(monkeypatch, tmp_path):
    """replay_probe: CPU time before, inside and after the replays, and the stream's time before
    and inside them, from stand-in events whose clock the fake work advances (eager work of 2 ms
    on the GPU before the replay, 7 ms in it); a call that replays nothing is refused."""
    import fq.bench.policy as bp
    clock = _fake_cuda_clock(monkeypatch)

    class Graph:
        def replay(self):
            _spin(0.5)
            clock["gpu"] += 7.0

        def debug_dump(self, path):
            Path(path).write_text(SAMPLE_DOT)

    graph, own_replay = Graph(), Graph.replay

    def fn():
        _spin(1.0)
        clock["gpu"] += 2.0  # eager kernels before the graph
        torch.cuda.CUDAGraph.replay(graph)
        _spin(0.3)

    monkeypatch.setattr(torch.cuda, "CUDAGraph", Graph)
    r = bp.replay_probe(fn, calls=3, device=torch.device("cuda"), dump_dir=tmp_path, tag="pi05-compiled_bf16")
    assert r["replays"] == 1 and r["calls"] == 3
    # the one replayed graph, dumped once (gzip) and counted
    assert r["graphs"] == [{"file": "graph-pi05-compiled_bf16-0.dot.gz", "nodes": {"KERNEL": 2, "MEMSET": 1},
                            "edges": 2, "programmatic_edges": 1}]
    import gzip
    assert gzip.open(tmp_path / "graph-pi05-compiled_bf16-0.dot.gz", "rt").read() == SAMPLE_DOT
    assert r["pre_replay_cpu_ms"] >= 1.0 and r["replay_cpu_ms"] >= 0.5 and r["post_replay_cpu_ms"] >= 0.3
    assert r["pre_replay_cpu_ms"] < 50 and r["replay_cpu_ms"] < 50
    assert r["gpu_before_replay_ms"] == pytest.approx(2.0) and r["replay_gpu_ms"] == pytest.approx(7.0)
    assert r["call_ms"] == pytest.approx(9.0)
    assert Graph.replay is own_replay  # the wrapper is taken off again
    with pytest.raises(RuntimeError, match="replayed no CUDA graph"):
        bp.replay_probe(lambda: None, calls=1, device=torch.device("cuda"))
    with pytest.raises(ValueError, match="needs a CUDA device"):
        bp.replay_probe(fn, calls=1, device=torch.device("cpu"))
    from fq.bench.policy import component_table
    lines = component_table({"arms": {"compiled_bf16": {"replays": r, "components": {}}, "eager_bf16": {"components": {}}}})
    row = next(line for line in lines if line.startswith("replays: GPU in graphs ms")).split()
    assert row[-2:] == ["7.00", "-"], lines
    assert "compiled_bf16: graph graph-pi05-compiled_bf16-0.dot.gz: KERNEL 2, MEMSET 1; 2 edges (1 programmatic)" in lines


#: the shape of a cudaGraphDebugDotPrint dump: one line per node with its type in the label, one per edge
SAMPLE_DOT = """digraph dot {
subgraph cluster_1 {
label="graph_0" graph[style="dashed"];
"graph_0_node_0"[style="solid" shape="rectangle" label="0
KERNEL
ID: 1
void at::native::vectorized_elementwise_kernel"];
"graph_0_node_1"[style="solid" shape="rectangle" label="1
MEMSET
ID: 2"];
"graph_0_node_2"[style="solid" shape="rectangle" label="2
KERNEL
fqk::gemm_kernel"];
"graph_0_node_0" -> "graph_0_node_1" [style="solid" label=""];
"graph_0_node_1" -> "graph_0_node_2" [style="dashed" label="programmatic"];
}
}
"""


def test_graph_node_counts_read_types_from_labels_on_one_line_too():
    """graph_node_counts: a node's type is the first node-type word of its label (a kernel whose
    name holds a type word is still a KERNEL), on one line or over several."""
    from fq.bench.policy import graph_node_counts
    one_line = ('"n0"[label="{KERNEL | {ID | 0} | memset_KERNEL_HOST}"];\n"n1"[label="{MEMCPY | {ID | 1}}"];\n'
                '"n0" -> "n1";\n')
    assert graph_node_counts(one_line) == {"nodes": {"KERNEL": 1, "MEMCPY": 1}, "edges": 1, "programmatic_edges": 0}
    assert graph_node_counts(SAMPLE_DOT)["nodes"] == {"KERNEL": 2, "MEMSET": 1}


def test_graphs_kept_for_dumps_enables_debug_mode_before_each_capture(monkeypatch):
    """Inside graphs_kept_for_dumps every capture_begin first turns on the graph's debug mode
    (so debug_dump works after the capture); outside, capture_begin is the original again."""
    import fq.bench.policy as bp
    calls = []

    class Graph:
        def enable_debug_mode(self):
            calls.append("debug")

        def capture_begin(self, pool=None, capture_error_mode="global"):
            calls.append(("begin", capture_error_mode))

    monkeypatch.setattr(torch.cuda, "CUDAGraph", Graph)
    own = Graph.capture_begin
    with bp.graphs_kept_for_dumps():
        Graph().capture_begin(capture_error_mode="thread_local")
    assert calls == ["debug", ("begin", "thread_local")]
    assert Graph.capture_begin is own
