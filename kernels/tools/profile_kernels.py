"""A few representative launches for Nsight Compute (kernels/tools/device_session.sh profile):
    ncu --section SpeedOfLight ... python kernels/tools/profile_kernels.py"""
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from fq import kernels  # noqa: E402
from fq.quant import pack_int4  # noqa: E402

kernels.load()
dev = "cuda"
torch.manual_seed(0)


def case(M, K, N, bits, kind=0, p=(0, 0, 0)):
    x = torch.randn(M, K, device=dev, dtype=torch.bfloat16)
    codes, delta = torch.ops.fq.prologue(x, None, 64, bits, 1.0)
    q = 2 ** (bits - 1) - 1
    w = torch.randint(-q, q + 1, (N, K), device=dev, dtype=torch.int8)
    wq = pack_int4(w) if bits == 4 else w
    s = torch.rand(N, device=dev)
    torch.ops.fq.linear_cfg(codes, delta, wq, s, None, bits, kind, *p, None)
    torch.cuda.synchronize()


torch.ops.fq.prologue(torch.randn(1024, 16384, device=dev, dtype=torch.bfloat16), None, 64, 4, 1.0)
case(16, 2048, 32768, 4)
case(16, 2048, 4096, 4)
case(64, 2048, 32768, 4)
case(16, 16384, 2048, 4)
case(1024, 2048, 32768, 8, 3, (2, 1, 256))
case(1024, 2048, 32768, 4, 3, (2, 1, 256))
# the launches the policies spend most fq time in (docs/latency.md): pi0.5's expert at 50 tokens
# (auto: 64-row groups), GR00T's DiT at 41 tokens with 64- and 48-token groups
case(50, 1024, 2560, 4)
case(50, 4096, 1024, 4)
case(41, 1536, 1536, 4)
case(41, 1536, 1536, 4, 1, (6, 2, 1))
case(41, 6144, 1536, 4)
case(41, 6144, 1536, 4, 1, (6, 2, 4))
print("profile_kernels: ok")
