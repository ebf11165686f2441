"""The CPU's own work in a compiled observation-to-action call, measured without a GPU.

    python -m fq.bench overhead --policy pi05 [--arms compiled_bf16,fq_w4a4,fq_w8a8] [--guards all]
                                [--forwards engine|stock|both]

On the GPU a compiled call is CUDA-graph replays with CPU work between and before them:
Dynamo's guard checks at every call of a compiled target, and the Python glue between the
targets. Where the GPU waits for that work (pi0.5's sampling loop synchronizes the stream
before every denoising step: docs/latency.md) it is latency, and the fq arms carry more of it
than compiled BF16 (their modules' attributes add guards). This benchmark isolates it on the
CPU: each arm of a tiny policy with the *full model's layer counts* (tiny widths; the guards
scale with the layers, not with the widths) is quantized as ``fq.bench policy`` does, put on the
kernel backend with fq's kernels replaced by the CPU stand-ins of :mod:`fq.bench._standins`, and
compiled with a backend that returns the outputs of the graph's first call. A timed call is then
nothing but Dynamo's per-call work and the glue. Per compile target: CPU ms per
observation-to-action call (median over repeats of ``--calls`` calls), and each fq arm's ratio to
compiled BF16, side by side in one run; written to results/bench/overhead-<policy>-cpu-<date>.json.
The absolute times are this CPU's; the GPU machine's host CPU is faster, the ratios travel.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import gc
import json
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch

from ..report import checkout_commit
from .policy import (GUARDS, PRESET_OF, REPO, compile_model, compile_stats, fast_build_preset, latency_targets,
                     prepare_for_latency, profile_components)

ARMS = ("compiled_bf16", "fq_w4a4", "fq_w8a8")


def tiny_spec(policy: str, depth: str = "full"):
    """The tiny specification, at the full model's layer counts (``depth="full"``, the
    benchmark's) or at the tiny ones (``"tiny"``: fast, for tests)."""
    from ..policies.build import GROOT_TINY, PI05_TINY
    if depth == "tiny":
        return {"pi05": PI05_TINY, "groot_n17": GROOT_TINY}[policy]
    if depth != "full":
        raise ValueError(f"depth must be 'full' or 'tiny', got {depth!r}")
    return full_depth_spec(policy)


def full_depth_spec(policy: str):
    """The tiny specification with the full model's layer counts (pi0.5: 18 layers in the
    backbone and in the expert; GR00T N1.7: the 16 backbone layers it keeps, 4 VL self-attention
    layers, a 32-block DiT)."""
    from ..policies.build import GROOT_TINY, PI05_TINY
    if policy == "pi05":
        return replace(PI05_TINY, depth=18)
    if policy == "groot_n17":
        return replace(GROOT_TINY, text_layers=16, select_layer=16, vl_sa_layers=4, dit_layers=32)
    raise ValueError(f"unknown policy {policy!r} (known: groot_n17, pi05)")


#: the number of inputs of each graph :func:`_returns_first_outputs` compiled, in compile order
#: (Dynamo lifts every parameter and buffer a graph reads into an input; on the GPU each is an
#: address the CUDA-graph replay checks)
GRAPH_INPUTS: list[int] = []


def _returns_first_outputs(gm, example_inputs):
    """A torch.compile backend whose compiled graph returns what the graph computed on its first
    call: a later call costs Dynamo's guards and the call itself, no tensor work."""
    GRAPH_INPUTS.append(len(example_inputs))
    out = gm(*example_inputs)
    return lambda *args: out


def _build(policy: str, arm: str, seed: int, depth: str = "full", engine_forwards: bool = True):
    from ..adapters.base import LoadedPolicy
    from ..adapters.registry import get_adapter
    from ..policies.build import build_groot_n17, build_pi05, make_noise, make_observation, sample_actions
    from ..policies.runtime import PolicyHandle
    from ..qlinear import fuse_site_gemms, set_backend
    from ..recipe import quantize
    adapter, _ = get_adapter(policy)
    build = {"groot_n17": build_groot_n17, "pi05": build_pi05}[policy]
    model = build("tiny", seed=seed, spec=tiny_spec(policy, depth), **(getattr(adapter, "latency_build", None) or {}))
    loaded = LoadedPolicy(model, f"random:{policy}:tiny-{depth}-depth:seed{seed}", None,
                          PolicyHandle(policy, "random", size="tiny"))
    obs, noise = adapter.latency_observation(model, 1), make_noise(model, 1, seed=seed + 2)
    if arm != "compiled_bf16":
        batches = [make_observation(model, batch=1, seed=seed + 100 + i) for i in range(2)]
        quantize(model, adapter.sites(loaded), lambda b: sample_actions(model, b, make_noise(model, 1, seed=seed + 7)),
                 batches, fast_build_preset(PRESET_OF[arm]), backend="reference", seed=seed, reservoir=256)
        fuse_site_gemms(model)
        set_backend(model, "kernel")
    sample_actions(model, obs, noise)  # the eager call that makes the fq consumers' launch plans
    prepare_for_latency(adapter, model, engine_forwards)
    return adapter, model, (lambda: sample_actions(model, obs, noise))


def _uncompile(model, targets) -> None:
    """Undo :func:`compile_model`: the targets' instance attributes (the compiled wrappers) go,
    so the class methods are seen again."""
    for path, method in targets:
        (model.get_submodule(path) if path else model).__dict__.pop(method, None)


def guard_checks(model, targets, call, *, repeats: int, checks: int = 100) -> dict:
    """Per compile target: Dynamo's guard tree for this call (its printed lines, a measure of its
    size) and the CPU ms of one ``check()`` of it against the call's own arguments (the minimum
    and the median over ``repeats`` of the mean over ``checks`` checks). One observation-to-action
    call with a spy on each compiled target records those arguments; the entry whose guards accept
    them is the one a real call runs. A target whose own code holds no compiled entry (a method
    under a decorator such as ``torch.no_grad()``, whose frame Dynamo compiled instead) is listed
    with ``check_ms`` None and a note."""
    import inspect

    from torch._dynamo.eval_frame import _debug_get_cache_entry_list
    seen: dict[tuple, dict] = {}
    spied = []
    for path, method in targets:
        mod = model.get_submodule(path) if path else model
        compiled = mod.__dict__[method]

        def spy(*a, _key=(path, method), _c=compiled, _mod=mod, _m=method, **k):
            if _key not in seen:
                bound = inspect.signature(inspect.unwrap(getattr(type(_mod), _m))).bind(_mod, *a, **k)
                bound.apply_defaults()
                seen[_key] = dict(bound.arguments)
            return _c(*a, **k)
        mod.__dict__[method] = spy
        spied.append((mod, method, compiled))
    try:
        call()
    finally:
        for mod, method, compiled in spied:
            mod.__dict__[method] = compiled
    out = {}
    for (path, method), (mod, _, _) in zip(targets, spied):
        args = seen.get((path, method))
        if args is None:
            continue  # not called by this policy's call
        code = inspect.unwrap(getattr(type(mod), method)).__code__   # under decorators such as no_grad
        entries = _debug_get_cache_entry_list(code)
        if not entries:  # e.g. a method under torch.no_grad(): Dynamo's entry sits on the decorator's frame
            out[f"{path}.{method}"] = {"lines": None, "check_ms": None,
                                       "note": "no compiled entry on the method's own code (decorated?)"}
            continue
        manager = next((e.guard_manager for e in entries if e.guard_manager.check(args)), None)
        if manager is None:
            why = [e.guard_manager.check_verbose(args).verbose_code_parts[:2] for e in entries]
            raise RuntimeError(f"{path}.{method}: no compiled entry accepts the call's arguments: {why}")
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(checks):
                manager.check(args)
            times.append((time.perf_counter() - t0) / checks * 1e3)
        out[f"{path}.{method}"] = {"lines": len(str(manager).splitlines()),
                                   "check_ms": {"min": min(times), "median": statistics.median(times)}}
    return out


def measure_arm(adapter, model, call, *, calls: int, repeats: int, guards: str, targets=None,
                skip_guard_eval: bool = False) -> dict:
    """One built arm: compile its targets (outputs cached), then CPU ms per observation-to-action
    call in each compile target, in the rest (glue) and in the whole call, each the minimum and
    the median over ``repeats`` of the mean over ``calls`` calls, the garbage collector off while
    timed. The compiled wrappers are removed afterwards. ``targets``: the compile targets (default:
    the adapter's). ``skip_guard_eval``: the timed calls under
    ``torch.compiler.set_stance(skip_guard_eval_unsafe=True)`` (Dynamo runs a target's compiled
    code without checking its guards, where the target has one compiled entry)."""
    from torch._dynamo.utils import counters

    from ._standins import CALLS
    targets = adapter.compile_targets if targets is None else targets
    torch._dynamo.reset()
    counters.clear()
    GRAPH_INPUTS.clear()
    compile_model(model, targets, "default", backend=_returns_first_outputs, guards=guards)
    try:
        for _ in range(3):
            call()
        stats = compile_stats()
        stats["graph_inputs"] = list(GRAPH_INPUTS)
        CALLS.clear()
        gc.collect()
        gc.disable()
        try:
            with torch.compiler.set_stance("default", skip_guard_eval_unsafe=skip_guard_eval):
                runs = [profile_components(model, targets, call, calls, torch.device("cpu"))
                        for _ in range(repeats)]
        finally:
            gc.enable()
        kernel_calls = sum(CALLS.values())
        with torch.no_grad():   # the calls' own grad mode, which the guards check
            guard = guard_checks(model, targets, call, repeats=repeats)
    finally:
        _uncompile(model, targets)
        torch._dynamo.reset()

    def agg(xs):
        xs = list(xs)
        return {"min": min(xs), "median": statistics.median(xs)}
    names = list(runs[0]["components"])
    return {"components": {n: {**agg(r["components"][n]["ms_per_obs"] for r in runs),
                               "calls_per_obs": runs[0]["components"][n]["calls_per_obs"]} for n in names},
            "rest_ms": agg(r["components_rest_ms"] for r in runs),
            "call_ms": agg(r["components_call_ms"] for r in runs),
            "compile_stats": stats,
            "guards": guard,
            # the stand-ins must not run once compiled (the backend returns cached outputs): a call
            # here means fq work ran eagerly between the targets, and its tensor work is in the time
            "stand_in_calls_while_timed": kernel_calls}


def _best(rounds: list[dict]) -> dict:
    """The round with the fastest whole call (rounds alternate the arms, so a slow stretch of
    this machine lands on every arm alike); every round's whole-call minimum is kept beside it."""
    best = dict(min(rounds, key=lambda r: r["call_ms"]["min"]))
    best["call_ms_min_by_round"] = [r["call_ms"]["min"] for r in rounds]
    return best


FORWARDS = ("engine", "stock", "both")


def run(policy: str, arms: list[str], *, calls: int = 20, repeats: int = 5, rounds: int = 2, guards: str = "all",
        seed: int = 0, depth: str = "full", forwards: str = "engine", scope: str = "components",
        skip_guard_eval: bool = False, out_dir: Path | None = None) -> dict:
    """Every arm built first, then ``rounds`` rounds that compile and time each arm in turn.
    ``depth``: the tiny policy at the full model's layer counts, or at its own (tests).
    ``forwards``: "engine" (the adapters' engine-style forwards, as the GPU benchmark runs them),
    "stock" (lerobot's own) or "both": every arm twice, the stock one named ``<arm>@stock``, in
    the same rounds (the A/B of those forwards). ``scope``: the compile targets, as
    ``fq.bench policy --compile-scope``; ``skip_guard_eval``: see :func:`measure_arm`."""
    from ._standins import stand_in_kernels
    if guards not in GUARDS:
        raise ValueError(f"guards must be one of {', '.join(GUARDS)}, got {guards!r}")
    if forwards not in FORWARDS:
        raise ValueError(f"forwards must be one of {', '.join(FORWARDS)}, got {forwards!r}")
    bad = [a for a in arms if a not in ARMS]
    if bad:
        raise ValueError(f"unknown arm(s) {', '.join(bad)} (known: {', '.join(ARMS)})")
    result = {"benchmark": "overhead", "policy": policy, "depth": depth, "spec": repr(tiny_spec(policy, depth)),
              "device": "cpu", "cpu": platform.processor() or platform.machine(),
              "date": _dt.date.today().isoformat(), "commit": checkout_commit(), "torch": torch.__version__,
              "guards": guards, "forwards": forwards, "scope": scope, "skip_guard_eval": skip_guard_eval,
              "calls": calls, "repeats": repeats, "rounds": rounds,
              "note": "fq kernels replaced by CPU stand-ins; compiled graphs return cached outputs: only "
                      "Dynamo's per-call work and the glue between compile targets are timed (one thread)",
              "arms": {}}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the host thread that issues a compiled call is one thread
    try:
        with stand_in_kernels():
            variants = [(arm if engine or forwards == "stock" else f"{arm}@stock", arm, engine) for engine in
                        {"engine": (True,), "stock": (False,), "both": (True, False)}[forwards] for arm in arms]
            built = {label: _build(policy, arm, seed, depth, engine) for label, arm, engine in variants}
            by_round: dict[str, list] = {label: [] for label, _, _ in variants}
            for i in range(rounds):
                for label, _, engine in variants:
                    adapter, model, call = built[label]
                    targets = latency_targets(adapter, scope, engine)
                    by_round[label].append(measure_arm(adapter, model, call, calls=calls, repeats=repeats,
                                                       guards=guards, targets=targets,
                                                       skip_guard_eval=skip_guard_eval))
                    print(json.dumps({"round": i, label: by_round[label][-1]["call_ms"]}), flush=True)
    finally:
        torch.set_num_threads(threads)
    result["arms"] = {arm: _best(rs) for arm, rs in by_round.items()}
    base = result["arms"].get("compiled_bf16")
    if base:
        for r in result["arms"].values():
            r["call_ratio_vs_compiled_bf16"] = r["call_ms"]["min"] / base["call_ms"]["min"]
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        g = "" if guards == "all" else f"-guards_{guards}"
        d = "" if depth == "full" else f"-{depth}_depth"
        f = "" if forwards == "engine" else f"-{forwards}_forwards"
        w = ("" if scope == "components" else f"-{scope}") + ("-skip_guard_eval" if skip_guard_eval else "")
        path = out_dir / f"overhead-{policy}{d}{g}{f}{w}-cpu-{result['date']}.json"
        path.write_text(json.dumps(result, indent=1, default=str))
        result["written"] = str(path)
    print(table(result))
    return result


def table(result: dict) -> str:
    """Per compile target and arm: CPU ms per observation-to-action call, the minimum over the
    repeats of the best round (x calls per call)."""
    arms = result["arms"]
    names = list(dict.fromkeys(n for r in arms.values() for n in r["components"]))
    w = max([len(n) for n in names] + [26])

    def row(label, cells):
        return f"{label:{w}s} " + " ".join(cells)
    lines = [f"{result['policy']} (tiny widths, {result.get('depth', 'full')} depth): CPU ms per compiled observation-to-action call, "
             f"{result['cpu']}, {result['date']}, commit {result['commit']}, guards: {result['guards']}, "
             f"scope: {result.get('scope', 'components')}"
             + (", guard evaluation skipped" if result.get("skip_guard_eval") else ""),
             row("", (f"{a:>18s}" for a in arms))]
    for n in names:
        lines.append(row(n, (f"{r['components'][n]['min']:9.3f} x{r['components'][n]['calls_per_obs']:<7.3g}"
                             if n in r["components"] else f"{'-':>18s}" for r in arms.values())))
    lines.append(row("rest (between targets)", (f"{r['rest_ms']['min']:9.3f}{'':9s}" for r in arms.values())))
    lines.append(row("whole call", (f"{r['call_ms']['min']:9.3f}{'':9s}" for r in arms.values())))
    if "compiled_bf16" in arms:
        lines.append(row("whole call / compiled BF16",
                         (f"{r['call_ratio_vs_compiled_bf16']:9.2f}{'':9s}" for r in arms.values())))
    targets = list(dict.fromkeys(n for r in arms.values() for n in r.get("guards", {})))
    if targets:
        lines.append("Dynamo's guard check of one call of each target: CPU ms (lines of the guard tree)")
        for n in targets:
            lines.append(row(f"  {n}", (f"{r['guards'][n]['check_ms']['min']:9.4f} ({r['guards'][n]['lines']:>5d})  "
                                        if r.get("guards", {}).get(n, {}).get("check_ms") else f"{'-':>18s}"
                                        for r in arms.values())))
    for a, r in arms.items():
        if r["stand_in_calls_while_timed"]:
            lines.append(f"{a}: {r['stand_in_calls_while_timed']} fq kernel calls ran eagerly while timed")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m fq.bench overhead", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, choices=["groot_n17", "pi05"])
    p.add_argument("--arms", default=",".join(ARMS))
    p.add_argument("--calls", type=int, default=20, help="observation-to-action calls per repeat")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--rounds", type=int, default=2, help="rounds over the arms (each compiles and times every arm)")
    p.add_argument("--guards", default="all", choices=GUARDS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--depth", default="full", choices=["full", "tiny"],
                   help="layer counts of the tiny policy: the full model's (default) or the tiny ones")
    p.add_argument("--forwards", default="engine", choices=FORWARDS,
                   help="the adapters' engine-style forwards (default, as the GPU benchmark), lerobot's own, "
                        "or both in the same rounds (arms named <arm>@stock)")
    p.add_argument("--scope", default="components", choices=["components", "whole"],
                   help="compile targets, as fq.bench policy --compile-scope")
    p.add_argument("--skip-guard-eval", action="store_true",
                   help="time the calls under torch.compiler.set_stance(skip_guard_eval_unsafe=True)")
    p.add_argument("--out", default=str(REPO / "results" / "bench"))
    a = p.parse_args(argv)
    run(a.policy, a.arms.split(","), calls=a.calls, repeats=a.repeats, rounds=a.rounds, guards=a.guards, seed=a.seed,
        depth=a.depth, forwards=a.forwards, scope=a.scope, skip_guard_eval=a.skip_guard_eval, out_dir=Path(a.out))
    return 0
