"""On the GPU machine: how far the reference prologue compiled by Inductor is from fq::prologue,
under the settings that could make it bit-faithful (for FQ_PROLOGUE=compiler, docs/kernels.md).

    python tools/device/compiled_prologue_probe.py [--out DIR]

Each variant runs in a fresh process (Triton reads its fusion default from the environment):
  default      as fq.bench policy compiles today
  no_fma       TRITON_DEFAULT_FP_FUSION=0: no multiply-add contraction in Triton kernels
  q_tensor     delta = amax / q with q a tensor input (a constant divisor becomes a reciprocal
               multiply in Inductor's lowering), plus no_fma
  casts        torch._inductor.config.emulate_precision_casts (bf16 roundings kept where eager
               has them), plus q_tensor and no_fma
Cases: the prologue alone on bf16 x (fold-before 1/s, beta 64, and beta 0), and an RMSNorm whose
bf16 output feeds the prologue, compiled as one function (the compiler fuses the two), against
fq::prologue on the norm compiled alone (what the kernel path quantizes in a compiled graph; its
share of bf16 outputs equal to the eager norm's, and the codes fq::prologue gives on the two
norms, are reported too). Per case: tokens whose delta
equals the kernel's, codes that equal the kernel's. Prints a table, writes
compiled-prologue-probe.json into --out. On the workstation's CPU (2026-12-25): the prologue alone
bit for bit; the fused norm case 99.82% of the codes and 1 of 256 deltas equal, and the compiled norm
equal to the eager one at 74% of its outputs (99.73% of the codes), with or without
emulate_precision_casts (results/bench/compiled-prologue-probe-cpu-2026-12-25.json).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

VARIANTS = {"default": {}, "no_fma": {"TRITON_DEFAULT_FP_FUSION": "0"},
            "q_tensor": {"TRITON_DEFAULT_FP_FUSION": "0", "FQ_PROBE_Q_TENSOR": "1"},
            "casts": {"TRITON_DEFAULT_FP_FUSION": "0", "FQ_PROBE_Q_TENSOR": "1", "FQ_PROBE_CASTS": "1"}}


def child() -> dict:
    """One variant's rows (its settings from the environment). ``FQ_PROBE_DEVICE=cpu``: on the CPU
    with fq's stand-in kernels and Inductor's C++ backend (tests/test_device_scripts.py)."""
    import contextlib

    import torch
    if os.environ.get("FQ_PROBE_CASTS") == "1":
        torch._inductor.config.emulate_precision_casts = True
    dev = torch.device(os.environ.get("FQ_PROBE_DEVICE", "cuda"))
    if dev.type == "cpu":
        from fq.bench._standins import stand_in_kernels
        kernel_ops = stand_in_kernels()
    else:
        kernel_ops = contextlib.nullcontext()
    with kernel_ops:
        return _rows(dev, q_tensor=os.environ.get("FQ_PROBE_Q_TENSOR") == "1")


def _rows(dev, q_tensor: bool) -> dict:
    """The cases' counts against fq::prologue on ``dev``."""
    import torch

    from fq import kernels
    from fq.hadamard import block_fwht
    from fq.quant import qmax, site_prologue
    g = torch.Generator().manual_seed(0)

    def prologue(x, inv, q, beta):
        if not q_tensor:
            return site_prologue(x, 4, inv_scale=inv, beta=beta or None)
        z = x.float() * inv
        z = block_fwht(z, beta) if beta else z
        delta = z.abs().amax(dim=-1) / q  # a tensor divisor: no reciprocal rewrite
        nonzero = delta > 0
        safe = torch.where(nonzero, delta, torch.ones_like(delta))
        codes = torch.round(z / safe.unsqueeze(-1)).clamp(-7, 7)
        codes = torch.where(nonzero.unsqueeze(-1), codes, torch.zeros_like(codes))
        return codes.to(torch.int8), delta

    x = (torch.randn(256, 2048, generator=g) * (1 + 20 * (torch.rand(2048, generator=g) > 0.99))).to(dev, torch.bfloat16)
    x[3] = 0
    inv = (torch.rand(2048, generator=g) + 0.5).to(dev)
    gain = (torch.rand(2048, generator=g) + 0.5).to(dev, torch.bfloat16)
    q = torch.tensor(float(qmax(4)), device=dev)
    rows = {}
    for beta in (64, 0):
        f = torch.compile(lambda t, s, qq, b=beta: prologue(t, s, qq, b), fullgraph=True)
        codes, delta = f(x, inv, q)
        kc, kd = kernels.prologue(x, inv, beta, 4, 1.0)
        rows[f"prologue beta {beta}"] = {"delta_equal": int((delta == kd).sum()), "tokens": delta.numel(),
                                         "codes_equal": float((codes == kc).float().mean())}

    def normed(t):
        return (t.float() * torch.rsqrt(t.float().pow(2).mean(-1, keepdim=True) + 1e-6)).to(t.dtype) * gain

    # the kernel path of a compiled graph quantizes the norm as Inductor computes it (its own
    # reduction order): the reference here is fq::prologue on the norm compiled alone
    h = torch.compile(normed, fullgraph=True)(x)
    f = torch.compile(lambda t, s, qq: prologue(normed(t), s, qq, 64), fullgraph=True)
    codes, delta = f(x, inv, q)
    kc, kd = kernels.prologue(h, inv, 64, 4, 1.0)
    rows["norm then prologue"] = {"delta_equal": int((delta == kd).sum()), "tokens": delta.numel(),
                                  "codes_equal": float((codes == kc).float().mean()),
                                  "compiled_norm_equal_to_eager": float((h == normed(x)).float().mean()),
                                  "codes_equal_eager_norm_vs_compiled": float(
                                      (kernels.prologue(normed(x), inv, 64, 4, 1.0)[0] == kc).float().mean())}
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=".")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child()))
        return 0
    result = {}
    for name, env in VARIANTS.items():
        p = subprocess.run([sys.executable, __file__, "--child"], env={**os.environ, **env}, capture_output=True,
                           text=True, timeout=240)
        lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
        result[name] = json.loads(lines[-1]) if p.returncode == 0 and lines else {"error": p.stderr[-600:]}
    print(f"{'variant':10} {'case':22} {'delta = kernel':>15} {'codes = kernel':>15}  (compiled norm = eager)")
    for name, rows in result.items():
        if "error" in rows:
            print(f"{name:10} failed: {rows['error']}")
            continue
        for case, r in rows.items():
            extra = f"  {100 * r['compiled_norm_equal_to_eager']:.2f}%" if "compiled_norm_equal_to_eager" in r else ""
            print(f"{name:10} {case:22} {r['delta_equal']:>9} / {r['tokens']:<4} {100 * r['codes_equal']:>14.4f}%{extra}")
    Path(args.out, "compiled-prologue-probe.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
