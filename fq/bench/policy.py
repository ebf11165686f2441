"""Whole-policy observation-to-action latency and memory (Fig. latency, "Storage").

    python -m fq.bench policy --policy groot_n17 --arms eager_bf16,compiled_bf16,fq_w8a8,fq_w4a4,fq_w4a4_od8

Full-size lerobot policies with seeded random weights (timing does not depend on trained
values), batch 1, the latency protocol of data_manifests/protocols/latency.json (10 warm-ups,
60 timed iterations; median, p10, p90). Every arm runs the same observation-to-action call;
compiled arms wrap the same submodules with torch.compile (CUDA graphs through
mode="reduce-overhead"). Quantized arms are built with RTN weights and r = 1 for speed (the
kernels' work does not depend on how codes were chosen: said in the output) and pass a
correctness gate: their kernel path against the fq reference path on one observation.
With several arms each runs in a fresh process of its own (``--same-process``: all in this
one), so that no arm is timed after another arm's compilation.

Per arm it also records ``build_s`` (load + quantize), ``first_call_s`` (the first call, with
compilation and CUDA-graph capture; ``compile_phase_s`` says which compilation phases took it)
and, after the timed iterations, a short profiling pass: ``components`` times every compile
target the adapter names (compiled or not) per observation-to-action call, and on CUDA
``kernels`` sums one call's kernel time by category (fq kernels, float GEMM, attention, other)
with the fq prologue launch count.
"""
from __future__ import annotations

import argparse
import gc
import contextlib
import gzip
import datetime as _dt
import json
import os
import platform
import re
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch

from ..report import checkout_commit

ARMS = ("eager_bf16", "compiled_bf16", "fq_w8a8", "fq_w4a4", "fq_w4a4_od8")
PRESET_OF = {"fq_w8a8": "fq_w8a8", "fq_w4a4": "fq_w4a4", "fq_w4a4_od8": "fq_w4a4_od8"}
REPO = Path(__file__).resolve().parents[2]


def _protocol() -> dict:
    p = REPO / "data_manifests" / "protocols" / "latency.json"
    out = {"warmup": 10, "iterations": 60, "batch": 1}
    try:
        params = json.loads(p.read_text()).get("parameters", {})
        for key, ours in (("warmup_iterations", "warmup"), ("warmups", "warmup"), ("timed_iterations", "iterations"),
                          ("iterations", "iterations"), ("batch_size", "batch"), ("batch", "batch")):
            if key in params and isinstance(params[key], dict) and isinstance(params[key].get("value"), int):
                out[ours] = params[key]["value"]
    except (OSError, ValueError):
        pass
    return out


def _percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    k = (len(xs) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_call(fn, warmup: int, iterations: int, device: torch.device) -> dict:
    """Observation-to-action wall time per call (ms): synchronize around each call.

    The first call (compilation, CUDA-graph capture, lazy initialization) is timed on its own
    (``first_call_s``) and counts as the first of the ``warmup`` calls (made even if warmup = 0).
    Python's cyclic garbage collector is run once after the warm-ups and kept off during the timed
    calls, as ``timeit`` does: a collection's cost grows with the objects the arm's compilation
    left alive (more after a cold compile than after a cached one), and it should not land in
    the timed calls of one arm and not of another.
    ``host_median_ms``: the CPU's time from calling ``fn`` to its return, before the
    synchronization (the graph replays and launches it issues). Where it comes near the call's
    latency the call is bound by its host side: the GPU waits for the launches.
    """
    t = time.perf_counter()
    fn()
    _sync(device)
    first_call_s = time.perf_counter() - t
    for _ in range(warmup - 1):
        fn()
    _sync(device)
    ts, host = [], []
    gc.collect()
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(iterations):
            if device.type == "cuda":
                s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                s.record()
                t = time.perf_counter()
                fn()
                host.append((time.perf_counter() - t) * 1e3)
                e.record()
                torch.cuda.synchronize()
                ts.append(s.elapsed_time(e))
            else:
                t = time.perf_counter()
                fn()
                ts.append((time.perf_counter() - t) * 1e3)
                host.append(ts[-1])
    finally:
        if gc_was_enabled:
            gc.enable()
    return {"median_ms": statistics.median(ts), "p10_ms": _percentile(ts, 0.1), "p90_ms": _percentile(ts, 0.9),
            "host_median_ms": statistics.median(host), "iterations": iterations, "warmup": warmup,
            "first_call_s": first_call_s, "gc_during_timing": False}


def float_weight_only_sites(adapter, loaded) -> dict[str, list[str]]:
    """{site: consumer paths} of the sites the W4A4 preset deploys weight-only (the modulation
    linears; fused into one GEMV each by :func:`fq.qlinear.fuse_site_gemms`), for a float arm laid
    out the same way."""
    from ..presets import load_preset
    preset = load_preset(PRESET_OF["fq_w4a4"])
    out = {}
    for spec in adapter.sites(loaded):
        cfg = preset.config_for(spec)
        if cfg is not None and cfg.weight_only:
            out[spec.name] = list(spec.consumers)
    return out


def fast_build_preset(name: str):
    """The arm's preset with RTN weights and r = 1 (same kernels, minutes less to build)."""
    from .. import presets as P
    p = P.load_preset(name)
    ovs = tuple(p.overrides) + ({"match": {}, "set": {"method": "rtn", "clip_ratio": 1.0}},)
    return replace(p, overrides=ovs, name=p.name + "+fastbuild")


GUARDS = ("all", "tensors", "modules")


def _check_guards(guards: str) -> None:
    if guards not in GUARDS:
        raise ValueError(f"guards must be one of {', '.join(GUARDS)}, got {guards!r}")


def compile_stats() -> dict:
    """What torch.compile did since ``torch._dynamo.utils.counters`` was last cleared: graphs
    traced, graph breaks (total and the five most frequent reasons), and, with Inductor's
    CUDA graphs, how many compiled graphs skipped capture (each then launches its kernels one by
    one), into how many partitions the capture was split (every partition is a replay) and how
    many inputs of the recorded graphs are not static (copied into the graph's memory at every
    replay: a kernel and CPU work each)."""
    from torch._dynamo.utils import counters
    breaks = counters["graph_break"]
    return {"unique_graphs": int(counters["stats"]["unique_graphs"]),
            "graph_breaks": int(sum(breaks.values())),
            "graph_break_reasons": {k[:160]: int(v) for k, v in breaks.most_common(5)},
            "cudagraph_skips": int(counters["inductor"]["cudagraph_skips"]),
            "cudagraph_partitions": int(counters["inductor"]["cudagraph_partitions"]),
            "cudagraph_non_static_inputs": int(counters["inductor"]["cudagraph_recorded_non_static_inputs"])}


def compile_time_mark() -> dict[str, int]:
    """How many timings of each compilation phase torch has recorded so far (the mark
    :func:`compile_phase_seconds` counts from)."""
    from torch._dynamo.utils import compilation_time_metrics
    return {k: len(v) for k, v in compilation_time_metrics.items()}


def compile_phase_seconds(mark: dict[str, int], top: int = 8) -> dict[str, float]:
    """Seconds spent in each compilation phase torch times (Dynamo's tracing, Inductor's
    ``compile_fx``, code generation, ...; the phases nest, so they do not add up) since ``mark``,
    the ``top`` longest: where an arm's first call goes."""
    from torch._dynamo.utils import compilation_time_metrics
    spent = {k: float(sum(v[mark.get(k, 0):])) for k, v in compilation_time_metrics.items()}
    return {k: round(t, 3) for k, t in sorted(spent.items(), key=lambda kv: -kv[1])[:top] if t > 0}


def compile_cache_file(directory: Path, policy: str, device_name: str, arm: str | None = None) -> Path:
    """``<directory>/compile-<policy>-<device>.bin``: one portable compile cache per policy and GPU
    (Inductor's cache keys hold the GPU's name, torch's and Triton's versions: another GPU's or
    another torch's file would only miss). With ``arm``, ``compile-<policy>-<arm>-<device>.bin``:
    that arm's graphs only, the file :func:`run` reads and writes (the policy's file is what runs
    before 2026-12-22 wrote, read when an arm has none)."""
    from .kernels import device_slug
    arm_part = f"-{arm}" if arm else ""
    return Path(directory) / f"compile-{policy}{arm_part}-{device_slug(device_name)}.bin"


def _artifact_counts(info) -> dict[str, int]:
    return {kind: len(keys) for kind, keys in sorted(info.artifacts.items()) if keys}


def load_compile_cache(path: Path) -> dict:
    """Installs the compile artifacts :func:`save_compile_cache` wrote to ``path`` into this
    process's caches (``torch.compiler.load_cache_artifacts``: Inductor's compiled graphs with
    their Triton kernels, AOTAutograd's graphs, autotuning results), so that a later
    torch.compile of the same graphs with the same software on the same GPU skips that work
    (Dynamo's tracing still runs). Returns the file's name and what it installed, by kind; raises
    ValueError naming the file when it is not a cache this torch can read."""
    try:
        data = gzip.decompress(path.read_bytes())
        info = torch.compiler.load_cache_artifacts(data)
    except (OSError, EOFError, gzip.BadGzipFile) as e:
        raise ValueError(f"{path}: not a readable compile cache ({type(e).__name__}: {e})") from e
    if info is None:
        raise ValueError(f"{path}: torch {torch.__version__} could not read the compile artifacts in it")
    return {"file": path.name, "loaded": _artifact_counts(info)}


def save_compile_cache(path: Path, fresh: bool = False) -> dict | None:
    """Writes every compile artifact this process has made or reused so far
    (``torch.compiler.save_cache_artifacts``, gzip) to ``path``, through a temporary name so a
    run cut short leaves the previous file whole; None (and nothing written) when there is none.
    Returns the file's name, its bytes and what it holds, by kind.

    ``fresh``: afterwards forget what was saved, so that the next save holds only what is made
    or reused after this one. torch 2.11 appends each save's artifacts to the previous ones as a
    batch of their own, and ``load_cache_artifacts`` keeps only the last batch of each kind: a
    file saved twice in one process loses the first save's graphs (tests/test_bench_policy.py
    shows it), so :func:`run` saves each arm's artifacts once, to that arm's file."""
    saved = torch.compiler.save_cache_artifacts()
    if fresh:
        from torch.compiler._cache import CacheArtifactManager
        CacheArtifactManager.clear()
    if saved is None:
        return None
    data, info = saved
    blob = gzip.compress(data, compresslevel=6)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(blob)
    tmp.replace(path)
    return {"file": path.name, "bytes": len(blob), "saved": _artifact_counts(info)}


def latency_targets(adapter, scope: str = "components", engine_forwards: bool = True) -> tuple:
    """The adapter's compile targets (``scope`` "components" or "whole"); with
    ``engine_forwards=False`` each target an adapter's engine-style forward replaces is the
    method of lerobot's own forward it stands for (``adapter.stock_targets``)."""
    if scope not in ("components", "whole"):
        raise ValueError(f"compile_scope must be 'components' or 'whole', got {scope!r}")
    targets = tuple(getattr(adapter, "compile_targets" if scope == "components" else "compile_targets_whole", ()))
    if not engine_forwards:
        stock = getattr(adapter, "stock_targets", {})
        targets = tuple(stock.get(t, t) for t in targets)
    return targets


def prepare_for_latency(adapter, model, engine_forwards: bool = True) -> str | None:
    """The adapter's ``latency_prepare`` (identical in every arm, after quantization), if it has one."""
    if not hasattr(adapter, "latency_prepare"):
        return None
    return adapter.latency_prepare(model, engine_forwards=engine_forwards)


def compile_model(model, targets, mode: str, backend: str = "inductor", guards: str = "all") -> None:
    """Wrap each (submodule path, method) the adapter names with torch.compile (``backend``
    passed through: "eager" traces with dynamo only, for fast checks). ``guards``: "all" keeps
    Dynamo's guards; "tensors" keeps only those on tensors (``torch.compiler.keep_tensor_guards_unsafe``),
    which drops the guards on ``nn.Parameter``s but keeps those on module buffers: the float arms'
    weights are parameters, the fq arms' are buffers, so it favours the float arms; "modules" drops
    every guard whose source is a module, its attributes, parameters and buffers alike
    (``torch.compiler.skip_guard_on_all_nn_modules_unsafe``), and keeps those on the call's inputs
    and globals: the same for every arm. Either filter means nothing may change a module after
    compiling. Every compiled arm of a run gets the same setting."""
    _check_guards(guards)
    kw: dict = {"mode": mode}
    if guards != "all":  # torch.compile takes a mode or options: the mode's options, plus the filter
        from torch._inductor import list_mode_options
        opts = dict(list_mode_options(mode)) if backend == "inductor" else {}
        keep = {"tensors": torch.compiler.keep_tensor_guards_unsafe,
                "modules": torch.compiler.skip_guard_on_all_nn_modules_unsafe}[guards]
        kw = {"options": {**opts, "guard_filter_fn": keep}}
    for path, method in targets:
        mod = model.get_submodule(path) if path else model
        setattr(mod, method, torch.compile(getattr(mod, method), backend=backend, dynamic=False, **kw))


# --------------------------------------------------------------------------------------------
# profiling pass: time per compile target, CUDA kernel time per category
# --------------------------------------------------------------------------------------------

_MISSING = object()
FQ_KERNEL_NAMES = ("prologue_kernel", "skinny_kernel", "wgmma_kernel")  # the W4A16 GEMV is a skinny_kernel
# first match wins: fq before float GEMM (fq kernel signatures name GemmArgs), attention before
# float GEMM (memory-efficient attention kernels are CUTLASS kernels). The fq kernels live in the
# fqk namespace; Inductor names its Triton kernels after the nodes they fuse, so an elementwise
# kernel that reads a prologue's or a GEMM's output can be called "...fused_..._prologue_..."
# and must not count as an fq kernel (nor as a prologue launch); the same holds for an op's name
# ("..._fused_silu_w4a16_linear_..." is the float kernel that feeds the W4A16 GEMV).
KERNEL_CATEGORIES = (("fq_kernels", ("fqk::",) + FQ_KERNEL_NAMES),
                     ("attention", ("flash", "attention", "softmax", "sdpa", "fmha")),
                     ("float_gemm", ("gemm", "gemv", "cutlass", "xmma", "sm90", "nvjet", "splitkreduce")))


def target_name(path: str, method: str) -> str:
    """The record key of one compile target, e.g. ``model.denoise_step``."""
    return f"{path}.{method}" if path else method


class _CallTimer:
    """Stands in for one target method and times every call: CUDA events on the GPU (no
    synchronization per call), perf_counter on the CPU."""

    def __init__(self, fn, device: torch.device):
        self.fn, self.device, self.spans = fn, device, []

    def __call__(self, *args, **kwargs):
        if self.device.type == "cuda":
            s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            s.record()
            out = self.fn(*args, **kwargs)
            e.record()
            self.spans.append((s, e))
        else:
            t = time.perf_counter()
            out = self.fn(*args, **kwargs)
            self.spans.append((time.perf_counter() - t) * 1e3)
        return out

    def total_ms(self) -> float:
        if self.device.type != "cuda":
            return sum(self.spans)
        _sync(self.device)
        return sum(s.elapsed_time(e) for s, e in self.spans)


@contextlib.contextmanager
def timed_targets(model, targets, device: torch.device):
    """Install a :class:`_CallTimer` on each (submodule path, method); yields {name: timer}.
    The original attributes (a compiled wrapper, or none: the class method) are put back on exit."""
    saved, timers = [], {}
    try:
        for path, method in targets:
            mod = model.get_submodule(path) if path else model
            saved.append((mod, method, mod.__dict__.get(method, _MISSING)))
            timers[target_name(path, method)] = timer = _CallTimer(getattr(mod, method), device)
            setattr(mod, method, timer)
        yield timers
    finally:
        for mod, method, original in reversed(saved):
            if original is _MISSING:
                mod.__dict__.pop(method, None)
            else:
                setattr(mod, method, original)


def profile_components(model, targets, fn, calls: int, device: torch.device) -> dict:
    """Mean ms per observation-to-action call spent in each compile target, and its calls per
    observation, over ``calls`` calls (after one untimed call with the timers in place: a
    recompile the shims might cause is not counted). ``rest`` is the whole call minus the targets
    (glue between them). The adapters' targets do not nest (a nested one would be counted twice).
    On CUDA a target's time is the stream time between events recorded around its calls."""
    with timed_targets(model, targets, device) as timers:
        fn()
        _sync(device)
        for timer in timers.values():
            timer.spans.clear()
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        _sync(device)
        call_ms = (time.perf_counter() - t) * 1e3 / calls
        comps = {name: {"ms_per_obs": timer.total_ms() / calls, "calls_per_obs": len(timer.spans) / calls}
                 for name, timer in timers.items()}
    return {"components": comps, "components_call_ms": call_ms,
            "components_rest_ms": call_ms - sum(c["ms_per_obs"] for c in comps.values()),
            "components_calls": calls}


REPLAY_PROBE_CALLS = 7
#: the rows of :func:`replay_probe` in the component table (its record keys, their labels)
REPLAY_ROWS = (("pre_replay_cpu_ms", "replays: CPU before ms"), ("replay_cpu_ms", "replays: CPU in launch ms"),
               ("post_replay_cpu_ms", "replays: CPU after ms"), ("gpu_before_replay_ms", "replays: GPU waits first ms"),
               ("replay_gpu_ms", "replays: GPU in graphs ms"), ("call_ms", "replays: whole call ms"))


def kernel_category(name: str) -> str:
    """fq_kernels / attention / float_gemm / other, from a CUDA kernel's (demangled) name."""
    low = name.lower()
    for category, keys in KERNEL_CATEGORIES:
        if any(k in low for k in keys):
            return category
    return "other"


def summarize_kernels(kernels, calls: int = 1, top_n: int = 15) -> dict:
    """(name, duration us) per kernel launch -> ms and launches per category per call, the fq
    prologue launches per call, and the ``top_n`` kernels by time (name, launches, ms per call)."""
    cats = ("fq_kernels", "float_gemm", "attention", "other")
    ms, launches = dict.fromkeys(cats, 0.0), dict.fromkeys(cats, 0)
    prologue = 0
    by_name: dict[str, list] = {}
    for name, us in kernels:
        c = kernel_category(name)
        ms[c] += us / 1e3 / calls
        launches[c] += 1
        prologue += c == "fq_kernels" and "prologue_kernel" in name
        e = by_name.setdefault(name[:120], [0, 0.0])
        e[0] += 1
        e[1] += us / 1e3 / calls
    top = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top_n]
    return {"ms": ms, "launches": {c: n / calls for c, n in launches.items()}, "prologue_launches": prologue / calls,
            "total_ms": sum(ms.values()),
            "top": [{"name": n, "launches": k / calls, "ms": t} for n, (k, t) in top]}


def gpu_timeline(intervals, top_n: int = 5) -> dict:
    """Busy and idle time of the GPU from its kernels' (start, end) intervals (us, any order):
    the span from the first start to the last end, the time some kernel ran (overlaps counted
    once), the idle rest, and the ``top_n`` longest idle gaps (ms, and where in the span they
    begin). Idle time inside one observation-to-action call is time the GPU waited for the CPU
    (launches, graph replays, eager code between compiled targets)."""
    iv = sorted((float(a), float(b)) for a, b in intervals if b >= a)
    if not iv:
        return {"span_ms": 0.0, "busy_ms": 0.0, "idle_ms": 0.0, "gaps": 0, "top_gaps": []}
    busy, gaps = 0.0, []
    cur_a, cur_b = iv[0]
    for a, b in iv[1:]:
        if a > cur_b:
            busy += cur_b - cur_a
            gaps.append((a - cur_b, cur_b))
            cur_a, cur_b = a, b
        else:
            cur_b = max(cur_b, b)
    busy += cur_b - cur_a
    span = max(b for _, b in iv) - iv[0][0]
    top = sorted(gaps, reverse=True)[:top_n]
    return {"span_ms": span / 1e3, "busy_ms": busy / 1e3, "idle_ms": (span - busy) / 1e3, "gaps": len(gaps),
            "top_gaps": [{"ms": g / 1e3, "at_ms": (t - iv[0][0]) / 1e3} for g, t in top]}


def runtime_call_ms(events, name: str) -> dict:
    """CPU time of the CUDA runtime calls named ``name`` among a profiler's events (those of the
    CPU, whose time range is the call's): {"ms": total, "calls": count, "max_ms": the longest}.
    A replayed CUDA graph is one ``cudaGraphLaunch``; the GPU may not start the graph's first
    kernel before that call has done its part, so a long one shows as idle GPU time."""
    from torch.autograd import DeviceType
    ms = [e.time_range.elapsed_us() / 1e3 for e in events if e.name == name and e.device_type == DeviceType.CPU]
    return {"ms": sum(ms), "calls": len(ms), "max_ms": max(ms, default=0.0)}


def _profiled_kernels(fn, device: torch.device, activities):
    """One call of ``fn`` under torch.profiler with ``activities``: (the profiler, its CUDA kernel
    events). GPU-side user annotations are ranges over kernels, not kernels, and are left out."""
    from torch.autograd import DeviceType
    from torch.profiler import profile
    with profile(activities=activities) as prof:
        fn()
        torch.cuda.synchronize(device)
    events = [e for e in prof.events() if e.device_type == DeviceType.CUDA and not e.is_user_annotation]
    if not events:
        raise RuntimeError("torch.profiler recorded no CUDA kernels")
    return prof, events


def profile_kernels(fn, device: torch.device, trace: Path | None = None) -> dict:
    """CUDA kernel time of one call by :func:`kernel_category` (memcpy and memset count as other),
    and the GPU's busy and idle time over the call (:func:`gpu_timeline`), from a call profiled
    with CUDA activity only: recording the CPU's operators as well slows each dispatch, so the GPU
    would wait longer between kernels and the idle time would come out too high.
    ``trace``: a second call, profiled with the CPU's operators too, writes the profiler's Chrome
    trace there (gzip), for a timeline viewer; its timeline is kept as ``timeline_cpu_profiled``,
    which shows how much that recording adds, and the CPU time of its CUDA-graph launches as
    ``graph_launch_cpu_ms`` (:func:`runtime_call_ms`)."""
    from torch.profiler import ProfilerActivity
    _, events = _profiled_kernels(fn, device, [ProfilerActivity.CUDA])
    out = summarize_kernels([(e.name, e.time_range.elapsed_us()) for e in events])
    out["timeline"] = gpu_timeline([(e.time_range.start, e.time_range.end) for e in events])
    if trace is not None:  # a name ending in .gz: the profiler gzips it
        prof, traced = _profiled_kernels(fn, device, [ProfilerActivity.CPU, ProfilerActivity.CUDA])
        out["timeline_cpu_profiled"] = gpu_timeline([(e.time_range.start, e.time_range.end) for e in traced])
        out["graph_launch_cpu_ms"] = runtime_call_ms(prof.events(), "cudaGraphLaunch")
        trace.parent.mkdir(parents=True, exist_ok=True)
        prof.export_chrome_trace(str(trace))
        out["trace"] = trace.name
    return out


def quantized_gemm_shapes(model, run) -> list[dict]:
    """The quantized GEMM launches of one ``run()``, by shape: ``{"op", "M", "K", "N", "launches"}``
    rows, most launches first. A fused site (:func:`fq.qlinear.fuse_site_gemms`) counts one launch
    of its stacked width per input, however many consumers read it. Recorded per fq arm so the
    profile's kernel times can be laid against the GEMM benchmark's shapes (kernel names alone do
    not say which projection ran).

    A fused weight-only site (:class:`fq.qlinear.SiteWeightOnly`) counts one launch per distinct
    input *value*: GR00T recomputes ``silu(temb)`` in every DiT block, so eagerly each consumer
    gets a fresh tensor and launches its own rows, while the compiled graphs the profile times
    merge those identical calls into one launch of the stacked GEMV (:mod:`fq.compile_passes`). pi0.5 hands all its
    adaRMS ``dense`` the same ``cond`` tensor: one launch per step either way."""
    from ..qlinear import QuantLinear, WeightOnlyLinear
    counts: dict[tuple, int] = {}
    seen: set = set()
    held = []  # inputs stay alive during the run, so an id is never reused for another tensor
    seen_values: dict[int, list[torch.Tensor]] = {}  # per stacked weight-only site: copies of its inputs

    def tokens(x):
        return x.numel() // x.shape[-1]

    def count(k):
        counts[k] = counts.get(k, 0) + 1

    def on_quant(mod, args):
        x = args[0]
        gemm = mod.stacked_gemm
        if gemm is not None:
            key = (id(gemm), id(x), x._version)
            if key in seen:
                return
            seen.add(key)
            held.append(x)
            n = gemm.out_features
        else:
            n = mod.out_features
        op = f"w{mod.bits}a{mod.prologue.bits}"
        count((op, tokens(x), mod.in_features, n))

    def on_weight_only(mod, args):
        x = args[0]
        stack = mod.stacked_gemv
        n = mod.out_features
        if stack is not None:
            inputs = seen_values.setdefault(id(stack), [])
            if any(h.shape == x.shape and h.dtype == x.dtype and torch.equal(h, x) for h in inputs):
                return
            inputs.append(x.detach().clone())
            n = stack.out_features
        count((f"w{mod.bits}a16", tokens(x), mod.in_features, n))

    hooks = [m.register_forward_pre_hook(on_quant) for m in model.modules() if isinstance(m, QuantLinear)]
    hooks += [m.register_forward_pre_hook(on_weight_only) for m in model.modules() if isinstance(m, WeightOnlyLinear)]
    try:
        with torch.no_grad():
            run()
    finally:
        for h in hooks:
            h.remove()
    return [{"op": op, "M": m, "K": k, "N": n, "launches": c}
            for (op, m, k, n), c in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))]


@contextlib.contextmanager
def _watched_replays():
    """Wrap ``torch.cuda.CUDAGraph.replay`` (what CUDA-graph trees call): yields a list that gets
    one ``(cpu_before, cpu_after, event_before, event_after, graph)`` per replay (perf_counter
    seconds, CUDA events recorded on the current stream around the launch)."""
    seen, original = [], torch.cuda.CUDAGraph.replay

    def replay(graph, *args, **kwargs):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        t0 = time.perf_counter()
        out = original(graph, *args, **kwargs)
        t1 = time.perf_counter()
        b.record()
        seen.append((t0, t1, a, b, graph))
        return out

    torch.cuda.CUDAGraph.replay = replay
    try:
        yield seen
    finally:
        torch.cuda.CUDAGraph.replay = original


#: the node types cudaGraphDebugDotPrint names (cudaGraphNodeType, without its prefix)
GRAPH_NODE_TYPES = ("KERNEL", "MEMCPY", "MEMSET", "HOST", "GRAPH", "EMPTY", "WAIT_EVENT", "EVENT_RECORD",
                    "EXT_SEMAS_SIGNAL", "EXT_SEMAS_WAIT", "MEM_ALLOC", "MEM_FREE", "BATCH_MEM_OP", "CONDITIONAL")
_NODE_TYPE_RE = re.compile(r"\b(" + "|".join(GRAPH_NODE_TYPES) + r")\b")
_DOT_STATEMENT_RE = re.compile(r'("[^"]*"(?:\s*->\s*"[^"]*")?)\s*\[(.*?)\]\s*;', re.DOTALL)


def graph_node_counts(dot: str) -> dict:
    """What a CUDA graph's DOT dump (``torch.cuda.CUDAGraph.debug_dump``) holds: nodes per type
    (the first node-type word of each node's label, which may span lines), edges, and edges whose
    attributes name a programmatic (PDL) dependency."""
    nodes: dict[str, int] = {}
    edges, programmatic = len(re.findall(r'"[^"]*"\s*->\s*"[^"]*"', dot)), 0
    for m in _DOT_STATEMENT_RE.finditer(dot):
        head, attrs = m.group(1), m.group(2)
        if "->" in head:
            programmatic += "programmatic" in attrs.lower()
            continue
        label = re.search(r'label="([^"]*)"', attrs)
        kind = _NODE_TYPE_RE.search(label.group(1)) if label else None
        if kind:
            nodes[kind.group(1)] = nodes.get(kind.group(1), 0) + 1
    return {"nodes": nodes, "edges": edges, "programmatic_edges": programmatic}


@contextlib.contextmanager
def graphs_kept_for_dumps():
    """CUDA graphs captured inside keep their graph for ``debug_dump`` (``enable_debug_mode``
    before each capture, as CUDA-graph trees capture); the replays are unchanged."""
    original = torch.cuda.CUDAGraph.capture_begin

    def capture_begin(graph, *args, **kwargs):
        graph.enable_debug_mode()
        return original(graph, *args, **kwargs)

    torch.cuda.CUDAGraph.capture_begin = capture_begin
    try:
        yield
    finally:
        torch.cuda.CUDAGraph.capture_begin = original


def dump_replayed_graphs(graphs, out_dir: Path, tag: str) -> list[dict]:
    """Each graph of ``graphs`` (kept by :func:`graphs_kept_for_dumps`) dumped as
    ``graph-<tag>-<i>.dot.gz`` in ``out_dir``, with :func:`graph_node_counts` of it."""
    import tempfile
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, graph in enumerate(graphs):
        with tempfile.TemporaryDirectory() as tmp:
            dot_path = Path(tmp) / "graph.dot"
            graph.debug_dump(str(dot_path))
            dot = dot_path.read_text(errors="replace")
        path = out_dir / f"graph-{tag}-{i}.dot.gz"
        with gzip.open(path, "wt") as f:
            f.write(dot)
        rows.append({"file": path.name, **graph_node_counts(dot)})
    return rows


def replay_probe(fn, calls: int, device: torch.device, dump_dir: Path | None = None, tag: str = "") -> dict:
    """Where a compiled call's time goes around its CUDA-graph replays, from ``calls`` synchronized
    calls (after the timed ones, so their timing is untouched, and before any profiling pass),
    medians over the calls:
    on the CPU, the time from calling ``fn`` to its first replay (``pre_replay_cpu_ms``: Dynamo's
    guards, the graph trees' checks, input copies), inside the replays (``replay_cpu_ms``: the
    launches) and after the last (``post_replay_cpu_ms``); on the GPU's stream, from the call's
    start to the first replay's start (``gpu_before_replay_ms``: the GPU waiting for the host, or
    eager work before the graph), inside the replays (``replay_gpu_ms``: their work, plus any wait
    for a launch still being submitted) and the whole call (``call_ms``). A replay whose GPU span
    far exceeds the kernels' busy time is a graph the GPU runs faster than the CPU launches it.
    ``dump_dir``: the replayed graphs (captured under :func:`graphs_kept_for_dumps`) are dumped
    there too, with their node counts under ``graphs``."""
    if device.type != "cuda":
        raise ValueError("replay_probe needs a CUDA device: it times CUDA-graph replays")
    rows = []
    with _watched_replays() as seen:
        for _ in range(calls):
            seen.clear()
            torch.cuda.synchronize(device)
            s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            s.record()
            t = time.perf_counter()
            fn()
            t_end = time.perf_counter()
            e.record()
            torch.cuda.synchronize(device)
            if not seen:
                raise RuntimeError("replay_probe: the call replayed no CUDA graph (not compiled with CUDA graphs?)")
            rows.append({"replays": len(seen), "pre_replay_cpu_ms": (seen[0][0] - t) * 1e3,
                         "replay_cpu_ms": sum(t1 - t0 for t0, t1, *_ in seen) * 1e3,
                         "post_replay_cpu_ms": (t_end - seen[-1][1]) * 1e3,
                         "gpu_before_replay_ms": s.elapsed_time(seen[0][2]),
                         "replay_gpu_ms": sum(a.elapsed_time(b) for _, _, a, b, _ in seen),
                         "call_ms": s.elapsed_time(e)})
    out = {k: statistics.median(r[k] for r in rows) for k in rows[0]} | {"calls": calls}
    if dump_dir is not None:  # the graphs the last call replayed, each once
        out["graphs"] = dump_replayed_graphs(list({id(g): g for *_, g in seen}.values()), dump_dir, tag)
    return out


def profile_arm(rec: dict, model, targets, fn, calls: int, device: torch.device, trace: Path | None = None) -> None:
    """The profiling pass into ``rec``; a failure of any piece goes to rec["components_error"]
    and leaves the arm's timing alone. ``trace``: where the kernel profile's Chrome trace goes."""
    errors = []
    try:
        rec.update(profile_components(model, targets, fn, calls, device))
    except Exception as e:
        errors.append(f"components: {type(e).__name__}: {e}"[:300])
    if device.type == "cuda":
        try:
            rec["kernels"] = profile_kernels(fn, device, trace)
        except Exception as e:
            errors.append(f"kernels: {type(e).__name__}: {e}"[:300])
    if errors:
        rec["components_error"] = " | ".join(errors)


def _load(adapter, size, device, dtype, seed):
    """The adapter's policy, with its latency-protocol build options (e.g. pi0.5's two cameras)."""
    extra = getattr(adapter, "latency_build", None)
    if extra and size in ("tiny", "full"):
        from ..adapters.base import LoadedPolicy
        from ..policies.build import build_groot_n17, build_pi05
        from ..policies.runtime import PolicyHandle
        build = {"groot_n17": build_groot_n17, "pi05": build_pi05}[adapter.family]
        model = build(size, seed=seed, dtype=dtype, device=device, **extra)
        return LoadedPolicy(model, f"random:{adapter.family}:{size}:seed{seed}", None,
                            PolicyHandle(adapter.family, "random", size=size))
    return adapter.load(size, device=device, dtype=dtype, seed=seed)


def run(policy: str, arms: list[str], *, size: str = "full", device: str = "cuda", seed: int = 0,
        warmup: int | None = None, iterations: int | None = None, calib_obs: int = 2, out_dir: Path | None = None,
        compile_mode: str = "reduce-overhead", compile_backend: str = "inductor", profile_calls: int = 5,
        fp32_matmul: str = "high", compile_scope: str = "components", trace_dir: Path | None = None,
        guards: str = "all", engine_forwards: bool = True, compile_cache: Path | None = None,
        compile_cache_out: Path | None = None, stack_float: bool = False, graph_dump: Path | None = None) -> dict:
    """Every arm on one policy, one after another in this process (:func:`run_arm_processes`
    runs each in its own); see the module docstring. ``graph_dump``: each compiled arm's replayed
    CUDA graphs dumped there (:func:`replay_probe`). ``profile_calls`` = 0 skips the
    profiling pass. ``fp32_matmul``: ``torch.set_float32_matmul_precision`` while an arm is
    compiled and timed (not during quantization and the gate); "high" (TF32) is what lerobot's
    own ``compile_model`` sets, and matters for the float32 parts no arm quantizes (pi0.5 keeps
    its vision tower and projector in float32). ``compile_scope``: "components" compiles the
    adapter's ``compile_targets``; "whole" its ``compile_targets_whole`` (fewer, larger graphs:
    no eager code between them, longer compiles). ``trace_dir``: the kernel profile of each arm
    also writes its Chrome trace there (``trace-<policy>-<arm>.json.gz``). ``guards``: see
    :func:`compile_model` (the same for every compiled arm). ``engine_forwards=False``: lerobot's
    own forwards where the adapter has an engine-style one (GR00T's backbone layout forward), in
    every arm: the A/B of those forwards. ``compile_cache``: a folder holding this policy's
    portable compile caches for this GPU, one per arm (:func:`compile_cache_file`), each installed
    before its arm when present (else the policy's file, once); after each compiled arm what it
    compiled or reused is written to its file in ``compile_cache_out`` (default: ``compile_cache``),
    so the next run's first calls skip Inductor's work. A cache that cannot be read is reported
    under the arm's ``compile_cache`` and printed, and the arm compiles from nothing; it changes
    first calls only, never a timed one. ``stack_float``: the float arms get the fq arms'
    deployment layout of the weight-only sites (:func:`float_weight_only_sites`), each site's float
    modulation linears one stacked GEMM (:func:`fq.qlinear.stack_float_sites`)."""
    from ..adapters.registry import get_adapter
    from ..policies.build import make_noise, make_observation, sample_actions
    from ..qlinear import (SiteWeightOnly, fuse_site_gemms, kernel_reference_agreement, set_backend,
                          stack_float_sites)
    from ..recipe import quantize

    proto = _protocol()
    warmup = proto["warmup"] if warmup is None else warmup
    iterations = proto["iterations"] if iterations is None else iterations
    dev = torch.device(device)
    dtype = torch.bfloat16 if dev.type == "cuda" else torch.float32
    adapter, _ = get_adapter(policy)
    targets = latency_targets(adapter, compile_scope, engine_forwards)
    result = {"policy": policy, "size": size, "device": torch.cuda.get_device_name(0) if dev.type == "cuda" else platform.processor() or "cpu",
              "date": _dt.date.today().isoformat(), "commit": checkout_commit(), "torch": torch.__version__, "dtype": str(dtype),
              "protocol": {**proto, "warmup": warmup, "iterations": iterations},
              "note": "seeded random weights: timing does not depend on trained values; quantized arms use RTN codes "
                      "and r = 1 to build fast (the kernels' work is identical)", "arms": {}}
    precision_before = torch.get_float32_matmul_precision()
    result["float32_matmul_precision"] = fp32_matmul
    result["compile_scope"] = compile_scope
    result["arm_order"] = list(arms)  # arms are timed one after another, in this order
    _check_guards(guards)  # before any arm is built
    result["guards"] = guards
    result["engine_forwards"] = engine_forwards
    result["stack_float"] = stack_float
    result["compile_targets"] = [target_name(p, m) for p, m in targets]
    # the fq kernels' programmatic dependent launch (sm_90), FQ_KERNELS_PDL=0 turns it off
    result["kernels_pdl"] = os.environ.get("FQ_KERNELS_PDL", "1") != "0"
    from .. import qlinear  # where compiled fq arms run their prologues (FQ_PROLOGUE)
    result["prologue_impl"] = qlinear._prologue_impl
    policy_cache_loaded = False
    for arm in arms:
        if arm not in ARMS:
            raise ValueError(f"unknown arm '{arm}'; arms: {', '.join(ARMS)}")
        rec: dict = {}
        cache_out = None
        if compile_cache is not None and arm != "eager_bf16" and compile_mode != "none":
            cache_in = compile_cache_file(compile_cache, policy, result["device"], arm)
            if not cache_in.exists() and not policy_cache_loaded:  # a file of the runs before per-arm files
                cache_in = compile_cache_file(compile_cache, policy, result["device"])
                policy_cache_loaded = True
            cache_out = compile_cache_file(compile_cache_out or compile_cache, policy, result["device"], arm)
            rec["compile_cache"] = {"file": cache_in.name, "loaded": None}
            if cache_in.exists():
                try:
                    rec["compile_cache"] = load_compile_cache(cache_in)
                except ValueError as e:
                    rec["compile_cache"]["load_error"] = str(e)
                    print(f"compile cache not used: {e}", flush=True)
        try:
            t_build = time.perf_counter()
            torch.manual_seed(seed)
            loaded = _load(adapter, size, device, dtype, seed)
            model = loaded.model
            obs = (adapter.latency_observation(model, seed + 1) if hasattr(adapter, "latency_observation")
                   else make_observation(model, batch=proto["batch"], seed=seed + 1))
            rec["observation"] = {k: list(v.shape) for k, v in obs.items()}
            noise = make_noise(model, batch=proto["batch"], seed=seed + 2)
            _sync(dev)
            rec["build_s"] = rec["load_s"] = time.perf_counter() - t_build
            if stack_float and not arm.startswith("fq_"):
                rec["stacked_float_sites"] = stack_float_sites(model, float_weight_only_sites(adapter, loaded))
            if arm.startswith("fq_"):
                t_quant = time.perf_counter()
                preset = fast_build_preset(PRESET_OF[arm])
                batches = [make_observation(model, batch=1, seed=100 + i) for i in range(calib_obs)]
                res = quantize(model, adapter.sites(loaded),
                               lambda b: sample_actions(model, b, make_noise(model, 1, seed=7)), batches, preset,
                               backend="auto", seed=seed, reservoir=256, stats_device=device)
                _sync(dev)
                rec["quantize_s"] = time.perf_counter() - t_quant
                rec["build_s"] = rec["load_s"] + rec["quantize_s"]
                rec["storage"] = res.storage()
                rec["sites"] = len(res.sites)
                # deployment layout: one GEMM per site for its consumers (q/k/v, gate/up), and one
                # W4A16 GEMV per weight-only site (the AdaLN/adaRMS modulation linears of a step)
                rec["fused_site_gemms"] = fuse_site_gemms(model)
                rec["fused_weight_only_sites"] = sum(isinstance(m, SiteWeightOnly) for m in model.modules())
                if dev.type == "cuda":  # which measured dispatch entries the kernels hold (fq/kernel_tuning)
                    from .. import kernels
                    kernels.load()  # installs the tables; no kernel has run yet in this arm
                    rec["dispatch_table"] = kernels.tuning_state()
                # correctness gate: at every quantized linear of one observation-to-action call,
                # the kernel path against the reference path of the same quantized policy on the
                # same input; the end-to-end difference of the actions is recorded beside it
                # (4-bit rounding flips grow through the layers and denoising steps).
                rec["gate"] = kernel_reference_agreement(model, lambda: sample_actions(model, obs, noise))
                set_backend(model, "reference")
                ref = sample_actions(model, obs, noise).float()
                set_backend(model, "auto")
                out = sample_actions(model, obs, noise).float()
                rec["gate"]["actions_rel_l2"] = float((out - ref).norm() / ref.norm().clamp_min(1e-30))
                rec["gemm_shapes"] = quantized_gemm_shapes(model, lambda: sample_actions(model, obs, noise))
            prepared = prepare_for_latency(adapter, model, engine_forwards)  # every arm, after quantization
            if prepared is not None:
                rec["prepared"] = prepared
            torch.set_float32_matmul_precision(fp32_matmul)
            compiled = arm != "eager_bf16" and compile_mode != "none"
            if compiled:  # the same call eagerly, for the compiled call's agreement with it (below)
                eager_actions = sample_actions(model, obs, noise).float()
                from torch._dynamo.utils import counters
                counters.clear()  # compile_stats() then counts this arm's compilation only
                time_mark = compile_time_mark()
                compile_model(model, targets, compile_mode, compile_backend, guards)
                rec["compile_mode"] = compile_mode
                rec["compile_backend"] = compile_backend
            if dev.type == "cuda":
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
            def observation_to_action(model=model, obs=obs, noise=noise):
                # One CUDA-graph-tree generation per observation: every compiled call would
                # otherwise start its own and free the tensors the earlier targets handed on
                # (prefix embeddings, KV cache, backbone features). A counter step in eager arms.
                torch.compiler.cudagraph_mark_step_begin()
                return sample_actions(model, obs, noise)

            probed = compiled and dev.type == "cuda" and compile_mode == "reduce-overhead"
            with graphs_kept_for_dumps() if probed and graph_dump is not None else contextlib.nullcontext():
                rec.update(time_call(observation_to_action, warmup, iterations, dev))
            if probed:
                # before any profiler runs: once torch.profiler has run in a process, its launches
                # stay slower (the probe after it read 5 ms more host time per call, 2026-12-25)
                try:
                    rec["replays"] = replay_probe(observation_to_action, REPLAY_PROBE_CALLS, dev, graph_dump,
                                                  f"{policy}-{arm}")
                except Exception as e:  # noqa: BLE001 - the timing stands without it
                    rec["replays_error"] = f"{type(e).__name__}: {e}"[:300]
            if compiled:  # everything the warm-up and timed calls compiled (before any profiling pass)
                rec["compile_stats"] = compile_stats()
                rec["compile_phase_s"] = compile_phase_seconds(time_mark)
                if cache_out is not None:  # after every compiled arm: a later arm's time-out keeps this one's
                    rec["compile_cache"]["written"] = save_compile_cache(cache_out, fresh=True)
                # what compilation changed in the actions (fusion, reordered float sums, a compiled
                # prologue's delta): the compiled call against the same call run eagerly
                got = observation_to_action().float()
                rec["compiled_vs_eager_rel_l2"] = float((got - eager_actions).norm()
                                                        / eager_actions.norm().clamp_min(1e-30))
            if dev.type == "cuda":
                rec["peak_gpu_memory_MiB"] = torch.cuda.max_memory_allocated() / 2 ** 20
            rec["param_bf16_MB"] = sum(p.numel() for p in model.parameters()) * 2 / 1e6
            if profile_calls > 0:
                trace = Path(trace_dir) / f"trace-{policy}-{arm}.json.gz" if trace_dir else None
                profile_arm(rec, model, targets, observation_to_action, profile_calls, dev, trace)
        except Exception as e:  # an arm that fails is reported, the others still run
            rec["error"] = f"{type(e).__name__}: {e}"[:500]
        finally:
            torch.set_float32_matmul_precision(precision_before)
        result["arms"][arm] = rec
        # Free this arm's policy, compiled graphs and CUDA-graph pools before the next arm loads, so
        # each arm's peak memory is its own (the timed closure holds the policy too).
        rec = model = loaded = res = observation_to_action = obs = noise = ref = out = batches = None
        torch._dynamo.reset()
        gc.collect()
        if dev.type == "cuda":
            torch.cuda.empty_cache()
        print(json.dumps({arm: result["arms"][arm]}, default=str)[:400], flush=True)
        _write(result, out_dir, partial=arm != arms[-1])  # nothing measured is lost if a later arm dies
    _derive(result)
    _write(result, out_dir, partial=False)
    print(table(result))
    return result


def run_arm_processes(policy: str, arms: list[str], child_args: list[str], out_dir: Path | None) -> dict:
    """Every arm in a fresh Python process of its own, one after another in the order given
    (``python -m fq.bench policy --arms <arm> <child_args>``), merged into one record, as
    :func:`run` writes it, with ``"arm_processes": true``. Timed in one process, the second arm
    of a pair ran 3.3-5.5 ms slower than it did when timed first (pi0.5 on the H100, 2026-12-22:
    the host-bound denoising loop after the first arm's compile workers, allocations and
    caches); a process per arm leaves each arm only its own. The GPU, its clocks and the
    Inductor cache folder on disk stay shared. An arm whose process ends without a record is
    kept with an ``error`` naming its exit status; the merged record is rewritten after every
    arm. ``child_args`` must not name ``--arms``, ``--out`` or ``--policy``."""
    import subprocess
    import sys
    import tempfile
    for flag in ("--arms", "--out", "--policy"):
        if any(a == flag or a.startswith(flag + "=") for a in child_args):
            raise ValueError(f"run_arm_processes sets {flag} itself; child_args has it: {child_args}")
    result: dict | None = None
    failed: dict[str, dict] = {}
    for i, arm in enumerate(arms):
        if arm not in ARMS:
            raise ValueError(f"unknown arm '{arm}'; arms: {', '.join(ARMS)}")
        with tempfile.TemporaryDirectory(prefix=f"fq-policy-{arm}-") as tmp:
            cmd = [sys.executable, "-m", "fq.bench", "policy", "--policy", policy, "--arms", arm,
                   "--out", tmp, *child_args]
            print(f"[{i + 1}/{len(arms)}] {arm}: its own process", flush=True)
            t = time.perf_counter()
            rc = subprocess.run(cmd).returncode
            wall = time.perf_counter() - t
            found = sorted(Path(tmp).glob(f"policy-{policy}*.json"))
            child = json.loads(found[0].read_text()) if found else None
        if child is None or arm not in child.get("arms", {}):
            rec = {"error": f"the arm's process ended (exit status {rc}) without a record"}
        else:
            rec = child["arms"][arm]
            if result is None:
                result = {k: v for k, v in child.items() if k not in ("arms", "partial")}
                result.update(arm_processes=True, arm_order=list(arms), arms={})
        rec["process_s"] = wall
        if result is None:
            failed[arm] = rec
            print(f"{arm}: {rec['error']}", flush=True)
            continue
        result["arms"].update(failed)
        failed.clear()
        result["arms"][arm] = rec
        _derive(result)
        _write(result, out_dir, partial=i != len(arms) - 1)
    if result is None:
        raise RuntimeError(f"{policy}: no arm's process wrote a record ({failed})")
    result["arms"].update(failed)
    _write(result, out_dir, partial=False)
    print(table(result))
    return result


def run_variants(result: dict) -> list[tuple[str, str | None]]:
    """The A/B variants a run record departs from the protocol with (Dynamo's guards aside), in
    order, each as (file-name tag, words for the table's title or None): lerobot's own forwards,
    the fq kernels without PDL, the float arms with stacked weight-only sites, compiled
    prologues. Empty for a run of the protocol."""
    out: list[tuple[str, str | None]] = []
    if result.get("engine_forwards", True) is False:
        out.append(("stock_forwards", None))
    if result.get("kernels_pdl", True) is False:
        out.append(("nopdl", "fq kernels without PDL (FQ_KERNELS_PDL=0)"))
    if result.get("stack_float"):
        out.append(("stacked_float", "float arms with stacked weight-only sites"))
    impl = result.get("prologue_impl", "kernel")
    if impl != "kernel":
        out.append((f"prologue_{impl}", f"compiled prologues: {impl} (FQ_PROLOGUE)"))
    return out


def _write(result: dict, out_dir: Path | None, partial: bool) -> None:
    """results/bench/policy-<policy>[-<variant tag> ...]-<device>-<date>.json (rewritten after
    every arm; the device as the kernel benchmark names it, e.g. h100; the tags of
    :func:`run_variants`)."""
    from .kernels import device_slug
    if out_dir is None:
        return
    out_dir.mkdir(parents=True, exist_ok=True)
    size = "" if result.get("size", "full") == "full" else f"-{result['size']}"
    stock = "".join(f"-{tag}" for tag, _ in run_variants(result))
    name = f"policy-{result['policy']}{size}{stock}-{device_slug(result['device'])}-{result['date']}.json"
    result["partial"] = partial
    # "written" (where the previous write went: a path of the machine that ran it) stays out of the file
    saved = {k: v for k, v in result.items() if k != "written"}
    (out_dir / name).write_text(json.dumps(saved, indent=1, default=str))
    result["written"] = str(out_dir / name)


def _derive(result: dict) -> None:
    arms = result["arms"]
    med = {a: r.get("median_ms") for a, r in arms.items() if r.get("median_ms")}
    for a, r in arms.items():
        if a in med:
            if "eager_bf16" in med:
                r["speedup_vs_eager"] = med["eager_bf16"] / med[a]
            if "compiled_bf16" in med:
                r["speedup_vs_compiled"] = med["compiled_bf16"] / med[a]
    if {"eager_bf16", "compiled_bf16", "fq_w4a4"} <= set(med) and med["eager_bf16"] > med["fq_w4a4"]:
        result["compilation_share_of_reduction"] = ((med["eager_bf16"] - med["compiled_bf16"])
                                                    / (med["eager_bf16"] - med["fq_w4a4"]))


def _gate_cell(g: dict) -> str:
    """e.g. 'pass site 2.1e-03 codes 100.000% actions 3.5e-02'."""
    return (f"{'pass' if g['pass'] else 'FAIL'} site {g['worst_rel_l2']:.1e} codes {100 * g['code_agreement']:.3f}% "
            f"actions {g.get('actions_rel_l2', float('nan')):.1e}")


def table(result: dict) -> str:
    """The arms table, then the component breakdown (:func:`component_table`)."""
    guards = "" if result.get("guards", "all") == "all" else f", Dynamo guards: {result['guards']} only"
    guards += "".join(f", {words}" for _, words in run_variants(result) if words)
    lines = [f"{result['policy']} ({result['size']}) on {result['device']}, {result['date']}, commit {result['commit']}"
             f"{guards}",
             f"{'arm':14s} {'median ms':>10s} {'p10':>8s} {'p90':>8s} {'x eager':>8s} {'x comp':>8s} {'proj MB':>9s} "
             f"{'peak MiB':>9s} {'build s':>8s} {'1st s':>7s}  gate"]
    for a, r in result["arms"].items():
        if "error" in r:
            lines.append(f"{a:14s} ERROR {r['error'][:100]}")
            continue
        st = r.get("storage", {})
        g = r.get("gate")
        lines.append(f"{a:14s} {r['median_ms']:10.2f} {r['p10_ms']:8.2f} {r['p90_ms']:8.2f} "
                     f"{r.get('speedup_vs_eager', float('nan')):8.2f} {r.get('speedup_vs_compiled', float('nan')):8.2f} "
                     f"{st.get('quantized_projections_MB', float('nan')):9.1f} {r.get('peak_gpu_memory_MiB', float('nan')):9.0f} "
                     f"{r.get('build_s', float('nan')):8.1f} {r.get('first_call_s', float('nan')):7.1f}  "
                     f"{'' if g is None else _gate_cell(g)}")
    for a, r in result["arms"].items():
        cs = r.get("compile_stats")
        if cs and (cs["cudagraph_skips"] or cs["cudagraph_partitions"] or cs.get("cudagraph_non_static_inputs")):
            lines.append(f"{a}: {cs['cudagraph_skips']} compiled graph(s) skipped CUDA-graph capture, "
                         f"{cs['cudagraph_partitions']} capture partition(s), "
                         f"{cs.get('cudagraph_non_static_inputs', 0)} non-static input(s) of the recorded graphs")
    for cc in [r["compile_cache"] for r in result["arms"].values() if r.get("compile_cache")]:
        w = cc.get("written")
        lines.append(f"compile cache {cc['file']}: "
                     + (f"not used ({cc['load_error']})" if "load_error" in cc else
                        f"installed {cc['loaded']}" if cc.get("loaded") else "none to install")
                     + (f"; written {w['file']}, {w['bytes'] / 1e6:.1f} MB {w['saved']}" if w else ""))
    agree = {a: r["compiled_vs_eager_rel_l2"] for a, r in result["arms"].items() if "compiled_vs_eager_rel_l2" in r}
    if agree:
        lines.append("compiled call against the same call eagerly, actions rel. L2: "
                     + ", ".join(f"{a} {v:.1e}" for a, v in agree.items()))
    if result.get("arm_processes"):
        lines.append("each arm timed in its own process, in the order listed")
    if "compilation_share_of_reduction" in result:
        lines.append(f"compilation explains {result['compilation_share_of_reduction']:.0%} of the eager-to-W4A4 reduction")
    lines += component_table(result)
    return "\n".join(lines)


def _short(name: str, width: int = 40) -> str:
    """A target name for the table: long submodule paths keep their last two parts."""
    return name if len(name) <= width else "..." + ".".join(name.split(".")[-2:])


def _cell(ms: float | None, calls: float | None = None) -> str:
    if ms is None:
        return f"{'-':>16s}"
    return f"{ms:9.2f}" + (f" x{calls:<5.3g}" if calls is not None else " " * 7)


def gemm_launch_check(rec: dict) -> tuple[float, int] | None:
    """(fq GEMM launches per call in the kernel profile, the quantized GEMM launches
    :func:`quantized_gemm_shapes` counted on the CPU) for an fq arm with both, else None. The
    profile's are its fq kernels less the prologues; more than the CPU count means calls the
    compiled graphs did not merge (each consumer of a fused site running the whole stacked GEMM)."""
    if "kernels" not in rec or "gemm_shapes" not in rec:
        return None
    k = rec["kernels"]
    return k["launches"]["fq_kernels"] - k["prologue_launches"], sum(g["launches"] for g in rec["gemm_shapes"])


def component_table(result: dict) -> list[str]:
    """Per compile target, ms per observation and calls per observation for every arm (then the
    rest of the call); on CUDA, kernel ms per category and fq prologue launches per call."""
    arms = {a: r for a, r in result["arms"].items() if "error" not in r}
    if not any("components" in r or "kernels" in r or "components_error" in r for r in arms.values()):
        return []
    names = list(dict.fromkeys(n for r in arms.values() for n in r.get("components", {})))
    w = max([len(_short(n)) for n in names] + [22])
    calls = next((r["components_calls"] for r in arms.values() if "components_calls" in r), None)
    lines = ["", f"components: ms per observation-to-action call (x calls per call), profiling pass of {calls} calls",
             f"{'':{w}s} " + " ".join(f"{a:>16s}" for a in arms)]
    for n in names:
        lines.append(f"{_short(n):{w}s} " + " ".join(
            _cell(r["components"][n]["ms_per_obs"], r["components"][n]["calls_per_obs"]) if n in r.get("components", {})
            else _cell(None) for r in arms.values()))
    for key, label in (("components_rest_ms", "rest (between targets)"), ("components_call_ms", "whole call")):
        lines.append(f"{label:{w}s} " + " ".join(_cell(r.get(key)) for r in arms.values()))
    if any("kernels" in r for r in arms.values()):
        lines.append("CUDA kernels of one call: ms (x launches)")
        for c in ("fq_kernels", "float_gemm", "attention", "other", "total"):
            lines.append(f"{'  ' + c + ' ms':{w}s} " + " ".join(
                _cell(None) if "kernels" not in r else
                _cell(r["kernels"]["total_ms"] if c == "total" else r["kernels"]["ms"][c],
                      None if c == "total" else r["kernels"]["launches"][c]) for r in arms.values()))
        lines.append(f"{'  fq prologue launches':{w}s} " + " ".join(
            f"{r['kernels']['prologue_launches']:16.0f}" if "kernels" in r else _cell(None) for r in arms.values()))
        counts = {a: gemm_launch_check(r) for a, r in arms.items()}
        if any(c is not None for c in counts.values()):
            lines.append(f"{'  fq GEMM launches (CPU)':{w}s} " + " ".join(
                _cell(None) if c is None else f"{f'{c[0]:.0f} ({c[1]})':>16s}" for c in counts.values()))
            for a, c in counts.items():
                if c is not None and abs(c[0] - c[1]) > 0.01 * c[1]:
                    lines.append(f"{a}: {c[0]:.0f} fq GEMM launches per call, {c[1]} counted on the CPU from the "
                                 f"model (gemm_shapes): {'stacked GEMMs not merged?' if c[0] > c[1] else 'some not run?'}")
        lines.append(f"{'  GPU idle in call ms':{w}s} " + " ".join(
            _cell(r["kernels"]["timeline"]["idle_ms"]) if "timeline" in r.get("kernels", {}) else _cell(None)
            for r in arms.values()))
        lines.append(f"{'  longest idle gap ms':{w}s} " + " ".join(
            _cell(r["kernels"]["timeline"]["top_gaps"][0]["ms"]) if r.get("kernels", {}).get("timeline", {}).get("top_gaps")
            else _cell(None) for r in arms.values()))
        if any("graph_launch_cpu_ms" in r.get("kernels", {}) for r in arms.values()):
            lines.append(f"{'  cudaGraphLaunch CPU':{w}s} " + " ".join(
                _cell(r["kernels"]["graph_launch_cpu_ms"]["ms"], r["kernels"]["graph_launch_cpu_ms"]["calls"])
                if "graph_launch_cpu_ms" in r.get("kernels", {}) else _cell(None) for r in arms.values()))
    if any("host_median_ms" in r for r in arms.values()):
        lines.append(f"{'host ms (timed calls)':{w}s} " + " ".join(_cell(r.get("host_median_ms")) for r in arms.values()))
    if any("replays" in r for r in arms.values()):
        for key, label in REPLAY_ROWS:
            lines.append(f"{label:{w}s} " + " ".join(_cell(r["replays"][key]) if "replays" in r else _cell(None)
                                                     for r in arms.values()))
        for a, r in arms.items():
            for g in r.get("replays", {}).get("graphs", []):
                kinds = ", ".join(f"{k} {n}" for k, n in sorted(g["nodes"].items(), key=lambda kv: -kv[1]))
                lines.append(f"{a}: graph {g['file']}: {kinds}; {g['edges']} edges "
                             f"({g['programmatic_edges']} programmatic)")
    for a, r in arms.items():
        if "components_error" in r:
            lines.append(f"{a}: profiling failed: {r['components_error'][:200]}")
    return lines


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m fq.bench policy``."""
    p = argparse.ArgumentParser(prog="python -m fq.bench policy", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, choices=["groot_n17", "pi05"])
    p.add_argument("--arms", default=",".join(ARMS))
    p.add_argument("--size", default="full", choices=["full", "tiny"])
    p.add_argument("--device", default="cuda")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warmup", type=int, default=None)
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--compile-mode", default="reduce-overhead", help="torch.compile mode, or 'none'")
    p.add_argument("--fp32-matmul", default="high", choices=["highest", "high", "medium"],
                   help="torch.set_float32_matmul_precision while arms are compiled and timed")
    p.add_argument("--compile-scope", default="components", choices=["components", "whole"],
                   help="compile the adapter's per-component targets, or its whole-call targets")
    p.add_argument("--compile-backend", default="inductor", help="torch.compile backend ('eager': dynamo only)")
    p.add_argument("--guards", default="all", choices=GUARDS,
                   help="Dynamo guards of every compiled arm: all; tensors (tensor guards only, parameters' "
                        "dropped, buffers' kept: favours the float arms, whose weights are parameters); modules "
                        "(none on modules, their attributes, parameters or buffers: the same for every arm)")
    p.add_argument("--stock-forwards", action="store_true",
                   help="every arm with lerobot's own forwards where the adapter has an engine-style one "
                        "(GR00T's backbone layout forward): their A/B")
    p.add_argument("--stack-float", action="store_true",
                   help="the float arms with each weight-only site's linears (the modulation) stacked into one "
                        "GEMM, as the fq arms deploy them: the A/B of that layout for the float control")
    p.add_argument("--profile-calls", type=int, default=5,
                   help="calls in the per-component profiling pass after the timed iterations (0: skip)")
    p.add_argument("--out", default=str(REPO / "results" / "bench"))
    p.add_argument("--graph-dump", default="",
                   help="dump each compiled arm's replayed CUDA graphs here (graph-<policy>-<arm>-<i>.dot.gz) and "
                        "count their nodes by type into the record")
    p.add_argument("--trace-dir", default="", help="write each arm's profiled call as a Chrome trace (gzip) here")
    p.add_argument("--compile-cache", default="",
                   help="folder of portable compile caches, one per compiled arm (compile-<policy>-<arm>-<device>.bin; "
                        "else the policy's older compile-<policy>-<device>.bin): each installed before its arm and "
                        "rewritten after it (first calls only; no timed call changes)")
    p.add_argument("--compile-cache-out", default="", help="write the compile cache here instead (default: --compile-cache)")
    p.add_argument("--same-process", action="store_true",
                   help="time every arm in this process, one after another (default with several arms: a fresh "
                        "process per arm, so no arm runs after another's compile workers, caches and allocations)")
    return p


# what run_arm_processes sets for each child itself, and the choice of child processes
_NOT_FORWARDED = ("policy", "arms", "out", "same_process")


def child_argv(p: argparse.ArgumentParser, a: argparse.Namespace) -> list[str]:
    """The options of ``a`` (parsed by ``p``) that each arm's process gets: every option of the
    parser, as parsed, but the policy, the arms, the output folder and ``--same-process``. Read
    from the parser, so an option added to it reaches the children without being listed here."""
    out: list[str] = []
    for act in p._actions:
        if not act.option_strings or act.dest in _NOT_FORWARDED or act.dest == "help":
            continue
        value, flag = getattr(a, act.dest), act.option_strings[-1]
        if act.nargs == 0:  # a switch (store_true)
            if value != act.default:
                out.append(flag)
        elif value is not None and value != "":
            out += [flag, str(value)]
    return out


def main(argv=None) -> int:
    p = parser()
    a = p.parse_args(argv)
    arms = a.arms.split(",")
    if len(arms) > 1 and not a.same_process:
        run_arm_processes(a.policy, arms, child_argv(p, a), Path(a.out))
        return 0
    run(a.policy, arms, size=a.size, device=a.device, seed=a.seed, warmup=a.warmup,
        iterations=a.iterations, out_dir=Path(a.out), compile_mode=a.compile_mode, compile_backend=a.compile_backend,
        fp32_matmul=a.fp32_matmul, compile_scope=a.compile_scope, guards=a.guards,
        engine_forwards=not a.stock_forwards, profile_calls=a.profile_calls, trace_dir=Path(a.trace_dir) if a.trace_dir else None,
        compile_cache=Path(a.compile_cache) if a.compile_cache else None,
        compile_cache_out=Path(a.compile_cache_out) if a.compile_cache_out else None, stack_float=a.stack_float,
        graph_dump=Path(a.graph_dump) if a.graph_dump else None)
    return 0
