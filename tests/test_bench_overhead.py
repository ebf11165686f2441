"""fq.bench overhead: the CPU-only benchmark of a compiled call's own work (Dynamo's per-call
guards and the glue between compile targets), on the tiny policies at their own depth."""
import json

import pytest
import torch


def test_built_fq_arm_ran_the_stand_ins_and_holds_launch_plans():
    from fq.bench.overhead import _build
    from fq.bench._standins import stand_in_kernels
    from fq.qlinear import QuantLinear
    with stand_in_kernels() as calls:
        _, model, _ = _build("pi05", "fq_w4a4", 0, depth="tiny")
        assert calls["prologue"] > 0 and sum(v for k, v in calls.items() if k != "prologue") > 0
    consumers = [m for m in model.modules() if isinstance(m, QuantLinear)]
    assert consumers and all(m._launch_plan is not None for m in consumers)
    from fq import kernels
    assert kernels.prologue.__module__ == "fq.kernels"  # the stand-ins are gone after the block


def test_cached_backend_returns_the_first_outputs():
    from fq.bench.overhead import _returns_first_outputs
    f = torch.compile(lambda x: x * 2, backend=_returns_first_outputs, dynamic=False)
    a = f(torch.ones(3))
    assert torch.equal(f(torch.full((3,), 5.0)), a)


@pytest.mark.slow
def test_overhead_bench_times_compiled_calls_with_no_kernel_work(tmp_path):
    from fq.adapters.pi05 import PI05Adapter
    from fq.bench.overhead import run, table
    res = run("pi05", ["compiled_bf16", "fq_w4a4"], calls=2, repeats=2, rounds=2, depth="tiny", out_dir=tmp_path)
    written = json.loads((tmp_path / f"overhead-pi05-tiny_depth-cpu-{res['date']}.json").read_text())
    assert set(written["arms"]) == {"compiled_bf16", "fq_w4a4"}
    for arm, r in res["arms"].items():
        assert r["stand_in_calls_while_timed"] == 0, arm  # compiled graphs ran no kernel stand-in
        assert r["components"]["model.denoise_step"]["calls_per_obs"] == 10  # pi0.5's steps
        assert r["compile_stats"]["unique_graphs"] >= 3 and r["compile_stats"]["cudagraph_skips"] == 0
        assert 0 < r["call_ms"]["min"] <= r["call_ms"]["median"]
        assert len(r["call_ms_min_by_round"]) == 2 and r["call_ms"]["min"] == min(r["call_ms_min_by_round"])
        assert sum(c["min"] for c in r["components"].values()) < r["call_ms"]["median"]
    assert res["arms"]["compiled_bf16"]["call_ratio_vs_compiled_bf16"] == 1.0
    # the guard tree of each target, checked against the call's own arguments: the fq modules'
    # attributes add guards to every target that runs a quantized site, none to embed_prefix's
    g = {arm: r["guards"] for arm, r in res["arms"].items()}
    assert set(g["fq_w4a4"]) == {f"{p}.{m}" for p, m in PI05Adapter.compile_targets}
    for arm in g:
        assert all(0 < v["check_ms"]["min"] <= v["check_ms"]["median"] for v in g[arm].values()), arm
    assert g["fq_w4a4"]["model.denoise_step"]["lines"] > g["compiled_bf16"]["model.denoise_step"]["lines"]
    assert g["fq_w4a4"]["model.embed_prefix"]["lines"] == g["compiled_bf16"]["model.embed_prefix"]["lines"]
    inputs = {arm: r["compile_stats"]["graph_inputs"] for arm, r in res["arms"].items()}
    assert len(inputs["fq_w4a4"]) == res["arms"]["fq_w4a4"]["compile_stats"]["unique_graphs"]
    assert inputs["fq_w4a4"][0] == inputs["compiled_bf16"][0]   # embed_prefix: nothing quantized
    out = table(res).splitlines()
    assert any(x.startswith("whole call / compiled BF16") for x in out) and any("model.denoise_step" in x for x in out)
    assert "guard check" in "\n".join(out) and out[-1].lstrip().startswith("model.")


def test_unknown_arm_or_depth_is_refused():
    from fq.bench.overhead import run, tiny_spec
    with pytest.raises(ValueError, match="eager_bf16"):
        run("pi05", ["eager_bf16"], depth="tiny")
    with pytest.raises(ValueError, match="depth"):
        tiny_spec("pi05", "half")


@pytest.mark.slow
def test_forwards_both_times_the_engine_and_the_stock_forwards_in_the_same_rounds(tmp_path):
    """GR00T with its backbone's layout forward and with lerobot's own, side by side: the stock
    arm compiles lerobot's backbone forward (graph breaks in transformers' code), the engine arm
    the layout forward (one graph per target, no break)."""
    from fq.bench.overhead import run
    res = run("groot_n17", ["compiled_bf16"], calls=2, repeats=1, rounds=1, depth="tiny", forwards="both",
              out_dir=tmp_path)
    assert (tmp_path / f"overhead-groot_n17-tiny_depth-both_forwards-cpu-{res['date']}.json").is_file()
    engine, stock = res["arms"]["compiled_bf16"], res["arms"]["compiled_bf16@stock"]
    assert "backbone.forward_with_layout" in engine["components"] and "backbone.forward" in stock["components"]
    assert engine["compile_stats"]["graph_breaks"] == 0 and engine["compile_stats"]["unique_graphs"] == 3
    assert stock["compile_stats"]["graph_breaks"] > 0 and stock["compile_stats"]["unique_graphs"] > 3
    assert stock["stand_in_calls_while_timed"] == engine["stand_in_calls_while_timed"] == 0
    # the backbone's guards are timed; the action head's method sits under torch.no_grad(), so its
    # entry is on the decorator's frame and it is listed as not timed, with the reason
    assert engine["guards"]["backbone.forward_with_layout"]["check_ms"]["min"] > 0
    assert engine["guards"]["action_head.get_action_with_features"]["check_ms"] is None
    assert "decorated" in engine["guards"]["action_head.get_action_with_features"]["note"]
    with pytest.raises(ValueError, match="forwards"):
        run("groot_n17", ["compiled_bf16"], depth="tiny", forwards="some")


def test_whole_scope_with_guard_evaluation_skipped_is_named_and_timed(tmp_path):
    """--scope whole times the one compile target of the whole call; --skip-guard-eval times the
    calls under Dynamo's skip_guard_eval_unsafe stance, and both are named in the record, the
    file name and the table; the stance is left as it was."""
    from fq.bench.overhead import run, table
    res = run("pi05", ["compiled_bf16"], calls=2, repeats=2, rounds=1, depth="tiny", scope="whole",
              skip_guard_eval=True, out_dir=tmp_path)
    written = json.loads((tmp_path / f"overhead-pi05-tiny_depth-whole-skip_guard_eval-cpu-{res['date']}.json").read_text())
    assert written["scope"] == "whole" and written["skip_guard_eval"] is True
    r = res["arms"]["compiled_bf16"]
    assert list(r["components"]) == ["model.sample_actions"] and r["components"]["model.sample_actions"]["calls_per_obs"] == 1
    assert r["stand_in_calls_while_timed"] == 0 and r["compile_stats"]["unique_graphs"] >= 1
    assert 0 < r["call_ms"]["min"] <= r["call_ms"]["median"]
    assert "scope: whole, guard evaluation skipped" in table(res).splitlines()[0]
    import torch._dynamo.eval_frame as ef
    assert not ef._stance.skip_guard_eval_unsafe
