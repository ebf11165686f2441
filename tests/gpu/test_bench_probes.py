"""The latency benchmark's probes on a real CUDA graph (their CPU tests use stand-ins:
tests/test_bench_policy.py): a function compiled as fq.bench policy compiles the arms (Inductor,
CUDA graphs), its replay split by replay_probe, and its captured graph dumped and counted by node
type. Marked gpu: skipped where there is no CUDA device."""
from __future__ import annotations

import gzip

import pytest
import torch

from fq.bench.policy import graph_node_counts, graphs_kept_for_dumps, replay_probe

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def test_replay_probe_and_graph_dump_on_a_compiled_function(tmp_path):
    """A norm, a GEMM and a GELU compiled with reduce-overhead: one replay per call, with CPU and
    stream time measured around it, and the dump's counts agree with the DOT file and with the
    kernels the profiler sees in one call (one KERNEL node per kernel launch, one stream)."""
    w = torch.randn(512, 512, device="cuda", dtype=torch.bfloat16) / 512 ** 0.5
    x = torch.randn(64, 512, device="cuda", dtype=torch.bfloat16)

    def f(t):
        h = t.float() * torch.rsqrt(t.float().pow(2).mean(-1, keepdim=True) + 1e-6)
        return torch.nn.functional.gelu(torch.nn.functional.linear(h.to(t.dtype), w))

    torch._dynamo.reset()
    g = torch.compile(f, mode="reduce-overhead")

    def call():
        torch.compiler.cudagraph_mark_step_begin()
        return g(x)

    with graphs_kept_for_dumps():
        for _ in range(3):
            call()
    torch.cuda.synchronize()
    r = replay_probe(call, calls=5, device=torch.device("cuda"), dump_dir=tmp_path, tag="probe")
    assert r["replays"] == 1 and r["replay_gpu_ms"] > 0 and r["call_ms"] >= r["replay_gpu_ms"]
    assert r["pre_replay_cpu_ms"] > 0 and r["replay_cpu_ms"] > 0
    [dump] = r["graphs"]
    dot = gzip.open(tmp_path / dump["file"], "rt").read()
    assert graph_node_counts(dot) == {k: dump[k] for k in ("nodes", "edges", "programmatic_edges")}
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        call()
        torch.cuda.synchronize()
    launched = [e for e in prof.events() if e.device_type == DeviceType.CUDA and not e.is_user_annotation
                and "memset" not in e.name.lower() and "memcpy" not in e.name.lower()]
    assert dump["nodes"].get("KERNEL", 0) == len(launched) > 0, (dump, [e.name for e in launched])
    assert dump["edges"] >= sum(dump["nodes"].values()) - 1  # a chain at least: one stream
