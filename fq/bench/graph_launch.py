"""What one CUDA-graph launch costs, by the kind of kernel the graph holds.

    python -m fq.bench graph_launch [--nodes 256,1024,4096] [--out results/bench]

A compiled observation-to-action call is one replayed CUDA graph of 4 000-5 000 kernels, and
the timed pi0.5 calls of 2026-12-25 took 6-9 ms more than their GPU work, some of it inside
``cudaGraphLaunch`` (docs/latency.md). This benchmark captures graphs of N dependent launches of one kind (a tiny elementwise op, a small
cuBLAS BF16 GEMM, one at the prefix's 712 x 2048 x 2048, a float32 cuBLAS GEMV like lerobot's
modulation, an Inductor (Triton) RMSNorm, fq's prologue + W4A4 GEMM with programmatic dependent
launch on and off) and measures per graph, side by side in one run:

- ``host_us``: the CPU time of ``replay()`` (median of repeats; the stream idle before each);
- ``single_ms``: CUDA events around one replay on an idle stream: the launch's lag plus the work;
- ``steady_ms``: events around ``--back`` back-to-back replays, per replay: with the CPU ahead of
  the GPU this is the graph's GPU time alone;
- ``lag_ms`` = single - steady: how long the GPU waited for the launch.

``host_us / N`` is the launch's CPU cost per node; ``lag_ms`` close to ``host_us`` says the GPU
starts only once the whole launch has been submitted. Written to
results/bench/graph-launch-<device>-<date>.json.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import statistics
import time
from pathlib import Path

import torch

from ..report import checkout_commit
from .kernels import device_slug

REPO = Path(__file__).resolve().parents[2]
NODES = (256, 1024, 4096)
KINDS = ("elementwise", "cublas_bf16", "cublas_bf16_712", "cublas_f32_gemv", "inductor_norm", "fq_w4a4_pdl",
         "fq_w4a4_nopdl")


def _step(kind: str, dev: torch.device):
    """(state, step, launches a step): ``step(state) -> state`` launches one link of the chain."""
    g = torch.Generator(device="cpu").manual_seed(0)
    if kind == "elementwise":
        return torch.zeros(64, device=dev), (lambda x: x.add_(1.0)), 1
    if kind == "cublas_bf16":
        w = (torch.randn(512, 512, generator=g) / 512 ** 0.5).to(dev, torch.bfloat16)
        return torch.randn(16, 512, generator=g).to(dev, torch.bfloat16), (lambda x: torch.nn.functional.linear(x, w)), 1
    if kind == "cublas_bf16_712":  # the prefix's GEMMs: Hopper's TMA kernels (their parameters hold descriptors)
        w = (torch.randn(2048, 2048, generator=g) / 2048 ** 0.5).to(dev, torch.bfloat16)
        return torch.randn(712, 2048, generator=g).to(dev, torch.bfloat16), (lambda x: torch.nn.functional.linear(x, w)), 1
    if kind == "inductor_norm":  # one Triton kernel of Inductor's (an RMSNorm), as in the policies' graphs
        gain = torch.rand(2048, generator=g).to(dev, torch.bfloat16)
        norm = torch.compile(lambda x: (x.float() * torch.rsqrt(x.float().pow(2).mean(-1, keepdim=True) + 1e-6)
                                        ).to(x.dtype) * gain, fullgraph=True)
        return torch.randn(50, 2048, generator=g).to(dev, torch.bfloat16), norm, 1
    if kind == "cublas_f32_gemv":
        w = (torch.randn(1024, 1024, generator=g) / 1024 ** 0.5).to(dev)
        return torch.randn(1, 1024, generator=g).to(dev), (lambda x: torch.nn.functional.linear(x, w)), 1
    if kind.startswith("fq_w4a4"):
        from .. import kernels
        from ..quant import pack_int4
        kernels.require("quant_linear", dev)
        q = torch.randint(-8, 8, (512, 512), generator=g, dtype=torch.int8)
        w = kernels.prepare_weight(pack_int4(q), dev)
        s = torch.full((512,), 1.0 / (8 * 512 ** 0.5), device=dev)
        return (torch.randn(16, 512, generator=g).to(dev, torch.bfloat16),
                (lambda x: kernels.quant_linear(x, None, 64, 4, w, s)), 2)
    raise ValueError(f"unknown kind {kind!r} (known: {', '.join(KINDS)})")


def measure(kind: str, nodes: int, dev: torch.device, reps: int = 15, back: int = 4) -> dict:
    """One graph of about ``nodes`` launches of ``kind``: its launch's CPU time and the GPU's lag."""
    pdl = os.environ.get("FQ_KERNELS_PDL")
    if kind == "fq_w4a4_nopdl":  # read at every call: the choice is baked in at capture
        os.environ["FQ_KERNELS_PDL"] = "0"
    try:
        x, step, per = _step(kind, dev)
        links = max(1, nodes // per)
        for _ in range(3):
            x = step(x)
        torch.cuda.synchronize()
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            y = x
            for _ in range(links):
                y = step(y)
    finally:
        if pdl is None:
            os.environ.pop("FQ_KERNELS_PDL", None)
        else:
            os.environ["FQ_KERNELS_PDL"] = pdl
    graph.replay()
    torch.cuda.synchronize()
    s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    host, single, steady = [], [], []
    for _ in range(reps):
        torch.cuda.synchronize()
        s.record()
        t = time.perf_counter()
        graph.replay()
        host.append((time.perf_counter() - t) * 1e6)
        e.record()
        torch.cuda.synchronize()
        single.append(s.elapsed_time(e))
        s.record()
        for _ in range(back):
            graph.replay()
        e.record()
        torch.cuda.synchronize()
        steady.append(s.elapsed_time(e) / back)
    h, one, st = (statistics.median(v) for v in (host, single, steady))
    n = links * per
    return {"kind": kind, "nodes": n, "host_us": round(h, 1), "host_us_per_node": round(h / n, 3),
            "single_ms": round(one, 4), "steady_ms": round(st, 4), "lag_ms": round(one - st, 4),
            "steady_us_per_node": round(st * 1e3 / n, 3)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fq.bench graph_launch", description=__doc__.split("\n\n")[0])
    ap.add_argument("--nodes", default=",".join(map(str, NODES)), help="graph sizes, comma-separated")
    ap.add_argument("--kinds", default=",".join(KINDS), help=f"kernel kinds, comma-separated ({', '.join(KINDS)})")
    ap.add_argument("--out", default=str(REPO / "results" / "bench"))
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        raise SystemExit("fq.bench graph_launch needs a CUDA GPU (it times CUDA-graph launches)")
    try:
        nodes = [int(v) for v in args.nodes.split(",") if v]
    except ValueError:
        raise SystemExit(f"--nodes must be integers separated by commas, got {args.nodes!r}") from None
    kinds = [k for k in args.kinds.split(",") if k]
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise SystemExit(f"--kinds: unknown {', '.join(bad)} (known: {', '.join(KINDS)})")
    dev = torch.device("cuda")
    name = torch.cuda.get_device_name(dev)
    rows = []
    print(f"{'kind':18} {'nodes':>6} {'host us':>9} {'us/node':>8} {'single ms':>10} {'steady ms':>10} {'lag ms':>8}")
    for kind in kinds:
        for n in nodes:
            try:
                r = measure(kind, n, dev)
            except Exception as ex:  # noqa: BLE001 - a kind that cannot run here (no kernels built)
                print(f"{kind:18} {n:>6} skipped: {str(ex).splitlines()[0][:90]}")
                continue
            rows.append(r)
            print(f"{kind:18} {r['nodes']:>6} {r['host_us']:>9.1f} {r['host_us_per_node']:>8.3f} "
                  f"{r['single_ms']:>10.4f} {r['steady_ms']:>10.4f} {r['lag_ms']:>8.4f}")
    date = _dt.date.today().isoformat()
    out = Path(args.out) / f"graph-launch-{device_slug(name)}-{date}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": name, "date": date, "commit": checkout_commit(), "torch": torch.__version__,
                               "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")
    return 0
