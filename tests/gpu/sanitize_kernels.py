"""One run of each kernel on small, tile-unaligned shapes, for compute-sanitizer memcheck
(tests/gpu/test_kernels.py::test_compute_sanitizer_memcheck runs this under the sanitizer)."""
import json
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from fq import kernels  # noqa: E402
from fq.quant import pack_int4  # noqa: E402

kernels.load()
# --kinds 1,3,5: run only these linear_cfg kinds (the prologue and W4A16 always run), so a kind
# that faults can be told apart from the rest, each in its own process; "10w3" is kind 10's
# three-consumer tiles, which "10" leaves out (fq.kernels.KIND_UNITS).
units = set(kernels.KIND_UNITS) - {"6"}
if "--kinds" in sys.argv:
    units = set(kernels.parse_kind_units(sys.argv[sys.argv.index("--kinds") + 1], "--kinds"))


def cfg(kind, *args):  # args: codes, delta, w, scale, bias, bits, p0, p1, p2, dtype[, p3]
    if kernels.kind_unit(kind, args[7]) in units:
        torch.ops.fq.linear_cfg(*args[:5], args[5], kind, *args[6:])
        torch.cuda.synchronize()


torch.manual_seed(0)
dev = "cuda"
M, K, N = 37, 1056, 200
x = torch.randn(M, K, device=dev, dtype=torch.bfloat16)
inv = torch.rand(K, device=dev) + 0.5
for bits in (4, 8):
    codes, delta = torch.ops.fq.prologue(x, inv, 32, bits, 1.0)
    c16, d16 = torch.ops.fq.prologue(x[:16], inv, 32, bits, 1.0)
    q = 2 ** (bits - 1) - 1
    w = torch.randint(-q, q + 1, (N, K), device=dev, dtype=torch.int8)
    wq = pack_int4(w.cpu()).to(dev) if bits == 4 else w
    s = torch.rand(N, device=dev) + 0.1
    b = torch.randn(N, device=dev)
    cfg(1, codes, delta, wq, s, b, bits, 8, 4, 3, torch.bfloat16)      # small M, split 3
    cfg(1, codes, delta, wq, s, b, bits, 2, 1, 1, torch.float32)       # token groups
    cfg(1, codes, delta, wq, s, b, bits, 6, 2, 2, torch.bfloat16)      # 48-token groups
    cfg(9, codes, delta, wq, s, b, bits, 8, 4, 3, torch.bfloat16)      # lean stage issue, split 3
    cfg(9, codes, delta, wq, s, b, bits, 2, 1, 1, torch.float32)
    cfg(5, codes, delta, wq, s, b, bits, 8, 2, 3, torch.bfloat16)      # resident activations
    cfg(8, c16, d16, wq, s, b, bits, 2, 2, 5, torch.bfloat16)          # the same, deep ring
    if bits == 4:
        cfg(2, codes, delta, wq, s, b, bits, 4, 2, 2, torch.float16)   # sm_8x INT4-MMA path
    if torch.cuda.get_device_capability() == (9, 0):
        big = torch.ops.fq.prologue(torch.randn(300, K, device=dev, dtype=torch.bfloat16), None, 32, bits, 1.0)
        cfg(3, big[0], big[1], wq, s, b, bits, 2, 1, 256, torch.bfloat16)  # wgmma
        cfg(3, big[0], big[1], wq, s, None, bits, 1, 2, 64, torch.bfloat16)
        cfg(4, big[0], big[1], wq, s, b, bits, 2, 1, 256, torch.bfloat16)  # 2-CTA clusters
        cfg(7, big[0], big[1], wq, s, b, bits, 2, 1, 256, torch.bfloat16)  # unpacker warps
        cfg(3, codes, delta, wq, s, b, bits, 1, 1, 64, torch.bfloat16, 3)  # split-K across CTAs
        cfg(7, codes, delta, wq, s, b, bits, 1, 2, 64, torch.bfloat16, 5)
        if bits == 4:  # INT4 weights as wgmma's register operand
            cfg(10, big[0], big[1], wq, s, b, bits, 1, 2, 256, torch.bfloat16)
            cfg(10, big[0], big[1], wq, s, None, bits, 1, 1, 64, torch.float32)
            cfg(10, codes, delta, wq, s, b, bits, 1, 2, 64, torch.bfloat16, 5)  # split-K
            cfg(10, big[0], big[1], wq, s, b, bits, 1, 3, 128, torch.bfloat16)  # three consumers
            cfg(10, codes, delta, wq, s, None, bits, 1, 3, 64, torch.float32)
            cfg(10, codes, delta, wq, s, b, bits, 1, 3, 64, torch.bfloat16, 3)
            cfg(11, big[0], big[1], wq, s, None, bits, 1, 2, 256, torch.float32)  # persistent, one tile a CTA
            # and with more tiles than SMs (300 tokens x 4100 rows: 165 tiles of 64 x 128)
            w2 = pack_int4(torch.randint(-7, 8, (4100, K), dtype=torch.int8)).to(dev)
            s2, b2 = torch.rand(4100, device=dev) + 0.1, torch.randn(4100, device=dev)
            cfg(11, big[0], big[1], w2, s2, b2, bits, 1, 2, 64, torch.bfloat16)
            cfg(11, big[0], big[1], w2, s2, None, bits, 1, 2, 128, torch.float16)  # 99 tiles of 128 x 128
        if bits == 4 and "10" in units:  # the fused prologue (fq::quant_linear, fuse=1), tiles by a table entry
            for wgn, bt, split in ((1, 48, 1), (2, 16, 3), (1, 64, 2)):
                m = min(M, bt - 3)
                table = Path(tempfile.mkdtemp()) / "fused.json"
                table.write_text(json.dumps({"device": torch.cuda.get_device_name(), "configs": [
                    {"bits": 4, "M": m, "K": K, "N": N, "kind": 10, "p": [1, wgn, bt], "split": split}]}))
                kernels.install_tuning([table])
                assert kernels.quant_linear_fuses(dev, 4, m, K, N), (wgn, bt, split)
                kernels.quant_linear(x[:m], inv, 32, 4, wq, s, b, fuse=1)
                torch.cuda.synchronize()
            kernels.install_tuning()
w4 = pack_int4(torch.randint(-7, 8, (N, K), dtype=torch.int8)).to(dev)
torch.ops.fq.w4a16_linear(x[:5], w4, torch.rand(N, device=dev), None)
torch.ops.fq.w4a16_cfg(x, w4, torch.rand(N, device=dev), torch.randn(N, device=dev), 8, 2)
torch.ops.fq.w4a16_cfg(x[:3], w4, torch.rand(N, device=dev), None, 1, 2, 4, 1)  # lean, 64-row CTAs
torch.cuda.synchronize()
print(f"sanitize_kernels: ok (kinds {sorted(units, key=lambda u: (len(u), u))})")
