"""Representative launches for Nsight Compute (kernels/tools/device_session.sh profile), each once,
with the cuBLAS launch of the same shape beside it (BF16 F.linear, FP8 torch._scaled_mm):
    ncu --clock-control none --section SpeedOfLight ... python kernels/tools/profile_kernels.py
Each case prints its label first, so the report's kernels can be matched to the cases in order."""
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from fq import kernels  # noqa: E402
from fq.quant import pack_int4  # noqa: E402

kernels.load()
dev = "cuda"
torch.manual_seed(0)


def case(label, M, K, N, bits, kind=0, p=(0, 0, 0), split=0):
    """One fq GEMM launch (its prologue runs first and is profiled too)."""
    print(f"case {label}: M={M} K={K} N={N} W{bits} kind={kind} p={p} split={split}", flush=True)
    x = torch.randn(M, K, device=dev, dtype=torch.bfloat16)
    codes, delta = torch.ops.fq.prologue(x, None, 64, bits, 1.0)
    q = 2 ** (bits - 1) - 1
    w = torch.randint(-q, q + 1, (N, K), device=dev, dtype=torch.int8)
    wq = pack_int4(w) if bits == 4 else w
    s = torch.rand(N, device=dev)
    torch.ops.fq.linear_cfg(codes, delta, wq, s, None, bits, kind, *p, None, split)
    torch.cuda.synchronize()


def fused(label, M, K, N, fuse):
    """fq::quant_linear of one site (prologue and W4A4 GEMM): fuse 1, one launch; fuse 0, two."""
    print(f"fused {label}: M={M} K={K} N={N} fuse={fuse} "
          f"(one launch: {kernels.quant_linear_fuses(dev, 4, M, K, N, fuse)})", flush=True)
    x = torch.randn(M, K, device=dev, dtype=torch.bfloat16)
    w = pack_int4(torch.randint(-7, 8, (N, K), device=dev, dtype=torch.int8))
    torch.ops.fq.quant_linear(x, None, 64, 4, 1.0, w, torch.rand(N, device=dev), None, None, fuse)
    torch.cuda.synchronize()


def cublas(label, M, K, N):
    """cuBLAS BF16 and FP8 (rowwise scales) of the same shape."""
    print(f"cublas {label}: M={M} K={K} N={N} bf16, fp8", flush=True)
    x = torch.randn(M, K, device=dev, dtype=torch.bfloat16)
    w = torch.randn(N, K, device=dev, dtype=torch.bfloat16)
    F.linear(x, w)
    x8, w8 = x.to(torch.float8_e4m3fn), w.to(torch.float8_e4m3fn)
    sa = torch.ones(M, 1, device=dev)
    sb = torch.ones(1, N, device=dev)
    torch._scaled_mm(x8, w8.t(), scale_a=sa, scale_b=sb, out_dtype=torch.bfloat16)
    torch.cuda.synchronize()


if "--fused-only" not in sys.argv:  # --fused-only: the fused cases alone
    # medium M: the compute-bound launches (GR00T's LLM gate/up at 1024 tokens)
    case("w8 1024 kind3 2,1,256", 1024, 2048, 12288, 8, 3, (2, 1, 256))
    case("w4 1024 auto (kind 10)", 1024, 2048, 12288, 4)
    case("w4 1024 kind3 2,1,256", 1024, 2048, 12288, 4, 3, (2, 1, 256))
    cublas("1024 x 2048 -> 12288", 1024, 2048, 12288)
    # small M: the weight-streaming launches
    case("w4 64 auto (kind 10 split)", 64, 2048, 4096, 4)
    case("w8 64 auto", 64, 2048, 4096, 8)
    cublas("64 x 2048 -> 4096", 64, 2048, 4096)
    case("w4 16 auto", 16, 2048, 32768, 4)
    cublas("16 x 2048 -> 32768", 16, 2048, 32768)
    # the policies' own token counts (GR00T's DiT at 41, pi0.5's expert at 50)
    case("w4 41 auto", 41, 1536, 4608, 4)
    case("w4 50 auto", 50, 1024, 8192, 4)
# the fused prologue (one launch) against the same site in two launches
if "--fused" in sys.argv or "--fused-only" in sys.argv:
    for M, K, N in ((64, 1536, 4608), (16, 2048, 32768)):
        fused(f"{M} x {K} -> {N}", M, K, N, 1)
        fused(f"{M} x {K} -> {N}", M, K, N, 0)
print("profile_kernels: ok")
