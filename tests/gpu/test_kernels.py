"""Correctness of the native kernels against the fq reference (docs/numerics.md).

- prologue codes and delta: bit-identical to fq.quant.site_prologue (any dtype, beta, clip,
  fold-before scale, zero tokens, huge outliers);
- W4A4 / W8A8 GEMMs: float32 outputs bit-identical to fq.integer.integer_linear (the kernels
  keep its rescale order), other dtypes one rounding of it, on every kernel path (small-M
  split-K, the sm_8x INT4-MMA path run on this GPU, wgmma) and on shapes with K, N, M off the tiles;
- W4A16 within bf16 rounding of x (s q)^T + b;
- CUDA-graph capture and torch.compile of the ops;
- compute-sanitizer memcheck clean on one run of each kernel (tests/gpu/sanitize_kernels.py).
Marked gpu: skipped where there is no CUDA device or the kernels are not built.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fq import kernels
from fq.errors import KernelTuningError
from fq.integer import integer_linear
from fq.quant import pack_int4, site_prologue

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not kernels.available(), reason="needs a CUDA device and kernels/build.sh"),
]
DEV = "cuda"
HERE = Path(__file__).resolve().parent


def _rand_x(g, m, k, dtype, outliers=True, zero_rows=True):
    x = torch.randn(m, k, generator=g) * torch.exp(torch.randn(m, 1, generator=g))
    if outliers and k >= 8:
        idx = torch.randint(0, k, (max(1, k // 64),), generator=g)
        x[:, idx] *= 500.0  # huge outlier channels
        x[0, 0] = 3.0e4 if dtype != torch.float16 else 6.0e4
    if dtype == torch.float16:
        x = x.clamp(-6.0e4, 6.0e4)
    if zero_rows and m >= 3:
        x[1] = 0.0  # zero token
        x[m - 1] = 0.0
    return x.to(dtype)


PROLOGUE_CASES = [
    # m, k, dtype, bits, beta, inv_scale, clip
    (1, 64, torch.bfloat16, 4, 64, False, 1.0),
    (7, 192, torch.bfloat16, 4, 64, True, 1.0),
    (16, 2048, torch.bfloat16, 4, 64, True, 1.0),
    (33, 1536, torch.float16, 8, 64, True, 0.9),
    (64, 6144, torch.float32, 4, 64, False, 0.75),
    (257, 16384, torch.bfloat16, 8, 64, True, 1.0),
    (5, 4096, torch.bfloat16, 4, 256, True, 1.0),
    (9, 1024, torch.float32, 8, 16, True, 1.0),
    (3, 96, torch.bfloat16, 4, 32, False, 1.0),
    (4, 202, torch.bfloat16, 8, 0, True, 1.0),   # no rotation, K % 8 != 0 (scalar path)
    (3, 106, torch.float32, 4, 2, True, 1.0),    # beta = 2, scalar path
    (6, 1000, torch.float16, 4, 8, False, 0.5),
    (300, 2048, torch.bfloat16, 4, 0, False, 1.0),
    (2, 32768, torch.bfloat16, 4, 64, True, 1.0),
    (5, 520, torch.bfloat16, 4, 8, True, 1.0),     # two-piece groups, a partial last group
    (6, 1032, torch.float16, 8, 8, False, 1.0),    # four-piece groups wider than beta, partial last one
]


@pytest.mark.parametrize("m,k,dtype,bits,beta,use_inv,clip", PROLOGUE_CASES)
def test_prologue_bit_identical(rng, m, k, dtype, bits, beta, use_inv, clip):
    x = _rand_x(rng, m, k, dtype)
    inv = (torch.rand(k, generator=rng) * 3 + 0.05) if use_inv else None
    ref_codes, ref_delta = site_prologue(x, bits, inv_scale=inv, beta=beta or None, clip_ratio=clip)
    codes, delta = kernels.prologue(x.to(DEV), None if inv is None else inv.to(DEV), beta, bits, clip)
    assert codes.dtype == torch.int8 and delta.dtype == torch.float32
    c, d = codes.cpu(), delta.cpu()
    bad = (c != ref_codes).nonzero()
    assert bad.numel() == 0, f"{bad.shape[0]} codes differ, first at {bad[:5].tolist()}"
    assert torch.equal(d, ref_delta), f"delta differs at {(d != ref_delta).nonzero()[:5].tolist()}"
    if m >= 3:
        assert float(d[1]) == 0.0 and not c[1].any()


@pytest.mark.parametrize("bits", [4, 8])
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_prologue_ties_and_extreme_rows(rng, bits, dtype):
    """Quotients exactly halfway between codes (rounded to even), and rows whose delta lies on
    either side of the range where the kernel divides by one reciprocal per row (2^-90 .. 2^90;
    outside it, IEEE division per element): the same codes as the reference."""
    q = 2 ** (bits - 1) - 1
    k = 2048
    rows = []
    for j in (-3, 0, 5):  # delta = 2^j exactly: amax q 2^j, elements (n + 1/2) 2^j
        halves = torch.randint(-q - 1, q + 1, (k,), generator=rng).float() + 0.5
        row = halves.clamp(-q + 0.5, q - 0.5) * 2.0 ** j
        row[0] = q * 2.0 ** j
        rows.append(row)
    for e in (-125, -100, -92, -88, 0, 88, 92, 100):  # amax ~ 2^e around the fast path's limits
        rows.append(torch.randn(k, generator=rng) * 2.0 ** e)
    x = torch.stack(rows).to(dtype)
    assert bool((site_prologue(x[:3], bits, beta=None)[0][:, 1:] % 2 == 0).all())  # ties went to even
    for beta in (0, 64):
        ref_codes, ref_delta = site_prologue(x, bits, beta=beta or None)
        codes, delta = kernels.prologue(x.to(DEV), None, beta, bits)
        bad = (codes.cpu() != ref_codes).nonzero()
        assert bad.numel() == 0, f"beta {beta}: {bad.shape[0]} codes differ, first at {bad[:5].tolist()}"
        assert torch.equal(delta.cpu(), ref_delta)


@pytest.mark.parametrize("beta,clip", [(64, 1.0), (0, 1.0), (64, 0.9)])
def test_reference_prologue_through_inductor_keeps_the_codes_and_comes_within_two_ulps_of_delta(rng, beta, clip):
    """The reference prologue (fq.quant.site_prologue) compiled by Inductor for the GPU (Triton),
    against the reference on the CPU, which fq::prologue matches bit for bit (asserted here too):
    whether FQ_PROLOGUE=compiler can keep the kernel's bits. Measured on an H200 (2026-12-25,
    64c3fe4): the codes were equal, ties and zero tokens included, and delta was not: Inductor
    lowers the division by the constant q to a multiply by fl(1/q) (as eager CUDA does for a
    Python-number divisor), so without a rotation delta is exactly ref_amax * fl(1/q), one ulp
    from the IEEE quotient at about half the tokens; with beta = 64 a few tokens' amax moved as
    well (the fold-before multiply contracted into the first butterfly's add), up to two ulps.
    tools/device/compiled_prologue_probe.py measures the settings that could remove both."""
    from fq.quant import qmax
    x = _rand_x(rng, 41, 1536, torch.bfloat16)
    x[5] = 0.5 + torch.randint(-7, 7, (1536,), generator=rng)  # unrotated, unclipped: quotients on ties
    x[5, 0] = 7.0
    inv = torch.rand(1536, generator=rng) + 0.5
    ref_codes, ref_delta = site_prologue(x, 4, inv_scale=inv, beta=beta or None, clip_ratio=clip)
    xd, invd = x.to(DEV), inv.to(DEV)
    want_codes, want_delta = kernels.prologue(xd, invd, beta, 4, clip)
    assert torch.equal(want_codes.cpu(), ref_codes) and torch.equal(want_delta.cpu(), ref_delta)
    f = torch.compile(lambda t, s: site_prologue(t, 4, inv_scale=s, beta=beta or None, clip_ratio=clip),
                      backend="inductor", fullgraph=True)
    codes, delta = (t.cpu() for t in f(xd, invd))
    bad = (codes != ref_codes).nonzero()
    assert bad.numel() == 0, f"{bad.shape[0]} codes differ, first at {bad[:5].tolist()}"
    ulp = (delta.view(torch.int32) - ref_delta.view(torch.int32)).abs()
    assert int(ulp.max()) <= 2 and int((ulp > 0).sum()) > 0, ulp
    if beta == 0 and clip == 1.0:  # amax is exact here: delta is the reciprocal multiply, bit for bit
        amax = (x.float() * inv).abs().amax(dim=-1)
        assert torch.equal(ref_delta, amax / qmax(4))  # the CPU reference: the IEEE quotient
        assert torch.equal(delta, amax * torch.tensor(1.0 / qmax(4), dtype=torch.float32))


def test_prologue_3d_and_noncontiguous(rng):
    x = _rand_x(rng, 24, 512, torch.bfloat16).reshape(2, 12, 512)
    ref_codes, ref_delta = site_prologue(x, 4, beta=64)
    codes, delta = kernels.prologue(x.to(DEV), None, 64, 4)
    assert codes.shape == x.shape and delta.shape == x.shape[:-1]
    assert torch.equal(codes.cpu(), ref_codes) and torch.equal(delta.cpu(), ref_delta)
    xt = _rand_x(rng, 256, 64, torch.bfloat16).t()  # [64, 256] non-contiguous
    ref_codes, ref_delta = site_prologue(xt, 8, beta=64)
    codes, delta = kernels.prologue(xt.to(DEV), None, 64, 8)
    assert torch.equal(codes.cpu(), ref_codes) and torch.equal(delta.cpu(), ref_delta)


def _gemm_inputs(g, m, k, n, bits, with_bias=True):
    q = 2 ** (bits - 1) - 1
    a = torch.randint(-q, q + 1, (m, k), generator=g, dtype=torch.int8)
    delta = torch.rand(m, generator=g) * 1e-2 + 1e-4
    if m >= 3:
        a[1] = 0
        delta[1] = 0.0  # zero token: y = b exactly
    if m >= 2:
        a[0] = q  # extreme codes
    w = torch.randint(-q, q + 1, (n, k), generator=g, dtype=torch.int8)
    if n >= 2:
        w[n - 1] = -q
    s = torch.rand(n, generator=g) * 1e-2 + 1e-3
    b = torch.randn(n, generator=g) if with_bias else None
    wq = pack_int4(w) if bits == 4 else w
    return a, delta, w, wq, s, b


def _check_linear(y, a, delta, w, s, b, out_dtype):
    ref = integer_linear(a, delta, w, s, b)  # float32, CPU
    yc = y.cpu()
    assert yc.dtype == out_dtype and yc.shape == ref.shape
    want = ref.to(out_dtype)
    if not torch.equal(yc, want):
        diff = (yc.float() - want.float()).abs()
        i = int(diff.argmax())
        pytest.fail(f"{int((yc != want).sum())} of {yc.numel()} outputs differ; worst at {divmod(i, yc.shape[1])}: "
                    f"{float(yc.flatten()[i])} vs {float(want.flatten()[i])}")
    if delta.numel() >= 3:
        exp_b = (b if b is not None else torch.zeros_like(s)).to(out_dtype)
        assert torch.equal(yc[1], exp_b)


GEMM_SHAPES = [  # m, k, n
    (1, 128, 64), (16, 2048, 4096), (16, 96, 100), (7, 160, 1000), (32, 1024, 8192 // 8),
    (33, 1536, 464), (64, 6144, 1536), (64, 4096, 1030), (5, 1056, 96), (64, 32, 64),
    (41, 1536, 1536), (50, 4096, 1024), (50, 2048, 2560),  # the policies' token counts (split-K wgmma)
]
GEMM_SHAPES_MEDIUM = [(65, 2048, 2048), (130, 1536, 4608 // 4), (256, 1024, 1000), (300, 1056, 520), (1024, 2048, 768)]


@pytest.mark.parametrize("bits", [4, 8])
@pytest.mark.parametrize("m,k,n", GEMM_SHAPES + GEMM_SHAPES_MEDIUM)
def test_linear_auto(rng, bits, m, k, n):
    a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, bits)
    op = kernels.w4a4_linear if bits == 4 else kernels.w8a8_linear
    y = op(a.to(DEV), delta.to(DEV), wq.to(DEV), s.to(DEV), b.to(DEV), out_dtype=torch.float32)
    _check_linear(y, a, delta, w, s, b, torch.float32)


def _odd_offset(t: torch.Tensor) -> torch.Tensor:
    """``t`` on the device as a contiguous view one element into its storage (not 16-byte aligned)."""
    flat = torch.empty(t.numel() + 1, dtype=t.dtype, device=DEV)
    flat[1:] = t.flatten().to(DEV)
    v = flat[1:].view(t.shape)
    assert v.is_contiguous() and v.data_ptr() % 16 != 0
    return v


@pytest.mark.parametrize("bits", [4, 8])
def test_linear_and_w4a16_take_inputs_at_an_odd_storage_offset(rng, bits):
    """cp.async and TMA read 16-byte pieces; a contiguous view that does not start on 16 bytes is
    copied by the binding, with the same output bits."""
    m, k, n = 41, 1536, 512
    a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, bits)
    op = kernels.w4a4_linear if bits == 4 else kernels.w8a8_linear
    y = op(_odd_offset(a), delta.to(DEV), _odd_offset(wq), s.to(DEV), b.to(DEV), out_dtype=torch.float32)
    _check_linear(y, a, delta, w, s, b, torch.float32)
    if bits == 4:
        x = torch.randn(4, k, generator=rng).to(torch.bfloat16)
        want = kernels.w4a16_linear(x.to(DEV), wq.to(DEV), s.to(DEV), b.to(DEV))
        assert torch.equal(kernels.w4a16_linear(_odd_offset(x), _odd_offset(wq), s.to(DEV), b.to(DEV)), want)


@pytest.mark.parametrize("out_dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("bits", [4, 8])
def test_linear_out_dtypes_and_no_bias(rng, bits, out_dtype):
    for m, k, n in [(16, 512, 256), (200, 512, 384)]:
        a, delta, w, wq, s, _ = _gemm_inputs(rng, m, k, n, bits, with_bias=False)
        op = kernels.w4a4_linear if bits == 4 else kernels.w8a8_linear
        y = op(a.to(DEV), delta.to(DEV), wq.to(DEV), s.to(DEV), None, out_dtype=out_dtype)
        _check_linear(y, a, delta, w, s, None, out_dtype)
    y = op(a.to(DEV), delta.to(DEV), wq.to(DEV), s.to(DEV), None)  # default bf16
    assert y.dtype == torch.bfloat16


# Kinds found to fault in this session's smoke run (kernels/tools/device_session.sh sets it), so
# one faulting kernel does not poison the CUDA context for every test after it.
# Units of fq.kernels.KIND_UNITS: linear_cfg kinds as strings, and "10w3" for kind 10's
# three-consumer tiles alone.
SKIP_KINDS = kernels.parse_kind_units(os.environ.get("FQ_GPU_SKIP_KINDS", ""), "FQ_GPU_SKIP_KINDS")


def _cfg(a, delta, wq, s, b, bits, kind, p0=0, p1=0, p2=0, p3=0):
    if kernels.left_out(SKIP_KINDS, kind, p1):
        pytest.skip(f"{kernels.kind_unit(kind, p1)} faulted in this session's smoke run (FQ_GPU_SKIP_KINDS)")
    return torch.ops.fq.linear_cfg(a.to(DEV), delta.to(DEV), wq.to(DEV), s.to(DEV), None if b is None else b.to(DEV),
                                   bits, kind, p0, p1, p2, torch.float32, p3)


SKINNY_CFGS = [(2, 1, 1), (2, 1, 3), (4, 2, 8), (8, 4, 1), (8, 4, 4), (8, 2, 2), (4, 1, 5), (2, 2, 2), (2, 4, 3), (4, 4, 1),
               (6, 2, 1), (6, 4, 3)]


@pytest.mark.parametrize("bits,kind", [(4, 1), (4, 2), (8, 1), (4, 9), (8, 9)])  # 2: the sm_8x INT4 MMA; 9: lean issue
@pytest.mark.parametrize("nt,wr,split", SKINNY_CFGS)
def test_skinny_paths(rng, bits, kind, nt, wr, split):
    for m, k, n in [(nt * 8, 1280, 320), (nt * 8 - 3, 1056, 200), (3 * nt * 8 + 1, 2048, 128)]:
        a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, bits)
        y = _cfg(a, delta, wq, s, b, bits, kind, nt, wr, min(split, (k + 127) // 128))
        _check_linear(y, a, delta, w, s, b, torch.float32)


def _resident_smem(bits, nt, wr, deep, k):
    """Shared memory of the resident-activation kernel (gemm_skinny.cu, RTr), written out again
    so the host-side size check is tested against an independent count."""
    ks, bm = 8 // wr, 16 * wr
    ring = ks * bm * (64 if bits == 4 else 144)
    stages = (6 if bits == 4 else 4) * (2 if deep else 1)
    red = ks * nt * 8 * (bm + 4) * 4
    return stages * ring + red + -(-k // 128) * nt * 8 * 144


@pytest.mark.parametrize("bits,kind", [(4, 5), (4, 6), (8, 5), (4, 8), (8, 8)])
@pytest.mark.parametrize("nt,wr", [(2, 2), (4, 2), (8, 2), (8, 4)])
@pytest.mark.parametrize("ctas", [0, 3, 1000])
def test_skinny_resident_paths(rng, bits, kind, nt, wr, ctas):
    """Kinds 5/6/8: activations resident in shared memory, row tiles streamed by ctas CTAs (0: one
    wave; 3: many tiles per CTA; 1000: more CTAs than tiles). Kind 6 takes the native s4 MMA (a
    slow software path on sm_90, still exact), kind 8 the ring twice as deep; a shape whose codes
    do not fit beside the ring is refused."""
    for m, k, n in [(nt * 8, 1280, 320), (nt * 8 - 3, 1056, 200), (1, 2048 if nt < 8 else 1024, 1000),
                    (nt * 8, 96, 40)]:
        a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, bits)
        if _resident_smem(bits, nt, wr, kind == 8, k) > 220 * 1024:
            with pytest.raises(RuntimeError, match="resident-activation"):
                _cfg(a, delta, wq, s, b, bits, kind, nt, wr, ctas)
            continue
        _check_linear(_cfg(a, delta, wq, s, b, bits, kind, nt, wr, ctas), a, delta, w, s, b, torch.float32)


def test_skinny_resident_refuses_what_does_not_fit(rng):
    a, delta, w, wq, s, b = _gemm_inputs(rng, 64, 16384, 64, 8)
    with pytest.raises(RuntimeError, match="resident-activation"):
        _cfg(a, delta, wq, s, b, 8, 5, 8, 2, 0)
    a, delta, w, wq, s, b = _gemm_inputs(rng, 40, 1024, 64, 4)
    with pytest.raises(RuntimeError, match="resident-activation"):
        _cfg(a, delta, wq, s, b, 4, 5, 4, 2, 0)  # 40 tokens > 32


@pytest.mark.parametrize("bits", [4, 8])
@pytest.mark.parametrize("wgm,wgn,bn", [(2, 1, 256), (2, 1, 128), (1, 2, 128), (1, 2, 64), (1, 1, 128), (1, 1, 64)])
def test_wgmma_paths(rng, bits, wgm, wgn, bn):
    if torch.cuda.get_device_capability() != (9, 0) or "wgmma=1" not in kernels.build_info():
        pytest.skip("wgmma needs an sm_90 device and an sm_90 build")
    for m, k, n in [(64 * wgm, 1024, bn * wgn), (300, 1056, 520), (1024, 2048, 2 * bn * wgn + 8), (65, 96, 30),
                    (130, 4096, 3 * bn * wgn)]:
        a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, bits)
        y = _cfg(a, delta, wq, s, b, bits, 3, wgm, wgn, bn)
        _check_linear(y, a, delta, w, s, b, torch.float32)
        if bits == 4 and "7" not in SKIP_KINDS:  # kind 7: INT4 unpacked by the producer warpgroup's warps
            _check_linear(_cfg(a, delta, wq, s, b, bits, 7, wgm, wgn, bn), a, delta, w, s, b, torch.float32)
    # 16-bit outputs (the staged epilogue's 4-output stores, and N % 4 != 0 its 1-output ones), no bias
    for n in (136, 30):
        a, delta, w, wq, s, b = _gemm_inputs(rng, 77, 512, n, bits, with_bias=False)
        for dt in (torch.bfloat16, torch.float16):
            y = torch.ops.fq.linear_cfg(a.to(DEV), delta.to(DEV), wq.to(DEV), s.to(DEV), None, bits, 3, wgm, wgn, bn, dt, 0)
            _check_linear(y, a, delta, w, s, None, dt)


@pytest.mark.parametrize("bits,kind", [(4, 3), (4, 7), (8, 3)])
@pytest.mark.parametrize("wgm,wgn,bn", [(1, 1, 64), (1, 2, 64), (1, 1, 128), (2, 1, 128)])
@pytest.mark.parametrize("split", [2, 3, 8])
def test_wgmma_split_k_paths(rng, bits, kind, wgm, wgn, bn, split):
    """wgmma with K split across CTAs (linear_cfg's p3): partials through the workspace, the
    last CTA of a tile sums them; ragged chunk counts, several token tiles, N off the tile."""
    if torch.cuda.get_device_capability() != (9, 0) or "wgmma=1" not in kernels.build_info():
        pytest.skip("wgmma needs an sm_90 device and an sm_90 build")
    for m, k, n in [(41, 1024, 1000), (50, 4096, 1024), (64, 1056, 200), (130, 2080, 520), (3, 32 * 128 + 96, 72)]:
        if split > (k + 127) // 128:
            continue
        a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, bits)
        _check_linear(_cfg(a, delta, wq, s, b, bits, kind, wgm, wgn, bn, split), a, delta, w, s, b, torch.float32)
    # the same tile twice in a row: the tickets were reset by the last CTA of each tile
    a, delta, w, wq, s, b = _gemm_inputs(rng, 50, 2048, 1024, bits)
    for _ in range(2):
        _check_linear(_cfg(a, delta, wq, s, b, bits, kind, wgm, wgn, bn, split), a, delta, w, s, b, torch.float32)


@pytest.mark.parametrize("wgn,bt", [(w, t) for t in (16, 32, 48, 64, 128, 256) for w in (1, 2)] + [(3, 64), (3, 128)])
def test_wgmma_register_a_paths(rng, wgn, bt):
    """Kind 10 (INT4 weights as wgmma's register operand, tokens on its N side): the reference's
    bits on the tile's own shape, with M, N and K off the tile (TMA zero-fills past each edge),
    a single 128-channel chunk and an odd chunk count (the two register sets alternate), one
    token and far more tokens than one tile."""
    if torch.cuda.get_device_capability() != (9, 0) or "wgmma=1" not in kernels.build_info():
        pytest.skip("wgmma needs an sm_90 device and an sm_90 build")
    if kernels.left_out(SKIP_KINDS, 10, wgn):
        pytest.skip(f"{kernels.kind_unit(10, wgn)} faulted in this session's smoke run (FQ_GPU_SKIP_KINDS)")
    for m, k, n in [(bt, 1024, 64 * wgn), (300, 1056, 520), (1024, 2048, 128 * wgn + 8), (65, 96, 30),
                    (130, 4096, 192 * wgn), (1, 128, 64), (41, 1536, 1536), (167, 2048, 2048), (7, 32 * 3, 8)]:
        a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, 4)
        _check_linear(_cfg(a, delta, wq, s, b, 4, 10, 1, wgn, bt), a, delta, w, s, b, torch.float32)
    # other output dtypes and no bias: one rounding of the float32 result
    for n in (136, 30):  # the staged epilogue's 4-output stores, and (N % 4 != 0) its 1-output ones
        a, delta, w, wq, s, b = _gemm_inputs(rng, 77, 512, n, 4, with_bias=False)
        for dt in (torch.bfloat16, torch.float16):
            y = torch.ops.fq.linear_cfg(a.to(DEV), delta.to(DEV), wq.to(DEV), s.to(DEV), None, 4, 10, 1, wgn, bt, dt, 0)
            _check_linear(y, a, delta, w, s, None, dt)


@pytest.mark.parametrize("wgn,bt", [(1, 16), (2, 48), (1, 64), (2, 64), (1, 128), (2, 128), (3, 128)])
@pytest.mark.parametrize("split", [2, 3, 8])
def test_wgmma_register_a_split_k_paths(rng, wgn, bt, split):
    """Kind 10 with K split across CTAs: ragged chunk counts, several tiles, the tickets reset."""
    if torch.cuda.get_device_capability() != (9, 0) or "wgmma=1" not in kernels.build_info():
        pytest.skip("wgmma needs an sm_90 device and an sm_90 build")
    if kernels.left_out(SKIP_KINDS, 10, wgn):
        pytest.skip(f"{kernels.kind_unit(10, wgn)} faulted in this session's smoke run (FQ_GPU_SKIP_KINDS)")
    for m, k, n in [(41, 1024, 1000), (50, 4096, 1024), (64, 1056, 200), (130, 2080, 520), (3, 32 * 128 + 96, 72)]:
        if split > (k + 127) // 128:
            continue
        a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, 4)
        _check_linear(_cfg(a, delta, wq, s, b, 4, 10, 1, wgn, bt, split), a, delta, w, s, b, torch.float32)
    a, delta, w, wq, s, b = _gemm_inputs(rng, 50, 2048, 1024, 4)
    for _ in range(2):
        _check_linear(_cfg(a, delta, wq, s, b, 4, 10, 1, wgn, bt, split), a, delta, w, s, b, torch.float32)


@pytest.mark.parametrize("bt", [64, 128, 256])
def test_wgmma_register_a_persistent_paths(rng, bt):
    """Kind 11 (kind 10's persistent form, one CTA per SM walking the tiles): the reference's bits
    where every CTA has one tile, where some have two (136 tiles of 128 tokens for 132 SMs) and
    where each has several, the ring's slots and phases running on across tiles (K of 9 chunks
    against a ring of 4-8 stages, and of 32), M, N and K off the tile; back to back on one output
    buffer size, and in other output dtypes."""
    if torch.cuda.get_device_capability() != (9, 0) or "wgmma=1" not in kernels.build_info():
        pytest.skip("wgmma needs an sm_90 device and an sm_90 build")
    if "11" in SKIP_KINDS:
        pytest.skip("kind 11 faulted in this session's smoke run (FQ_GPU_SKIP_KINDS)")
    for m, k, n in [(bt, 1024, 128), (65, 96, 30), (1, 128, 64), (1024, 2048, 2048 + 8), (600, 1056, 4104),
                    (bt * 3 - 7, 4096, 1500), (167, 2048, 12288),
                    # more tiles than 132 SMs at every bt (165 at 256 tokens): several a CTA at K of
                    # 9 chunks, and at one chunk (each tile moves the ring by one slot)
                    (1100, 1056, 4104), (1100, 96, 4104)]:
        a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, 4)
        for _ in range(2):
            _check_linear(_cfg(a, delta, wq, s, b, 4, 11, 1, 2, bt), a, delta, w, s, b, torch.float32)
    for n in (136 * 40, 30 * 40 + 2):  # 4-output stores; N % 4 != 0: 1-output ones (215 / 50 tiles at 256)
        a, delta, w, wq, s, b = _gemm_inputs(rng, 1100, 512, n, 4, with_bias=False)
        for dt in (torch.bfloat16, torch.float16):
            y = torch.ops.fq.linear_cfg(a.to(DEV), delta.to(DEV), wq.to(DEV), s.to(DEV), None, 4, 11, 1, 2, bt, dt, 0)
            _check_linear(y, a, delta, w, s, None, dt)


def test_wgmma_register_a_persistent_refuses_a_split_and_other_tiles(rng):
    if torch.cuda.get_device_capability() != (9, 0) or "wgmma=1" not in kernels.build_info():
        pytest.skip("wgmma needs an sm_90 device and an sm_90 build")
    a, delta, w, wq, s, b = _gemm_inputs(rng, 300, 1024, 4096, 4)
    with pytest.raises(RuntimeError, match="kind 11 .* takes no split"):
        _cfg(a, delta, wq, s, b, 4, 11, 1, 2, 128, 2)
    with pytest.raises(RuntimeError, match=r"no wgmma instance \(wgm, wgn, bn\) = \(1, 1, 128\) for kind 11"):
        _cfg(a, delta, wq, s, b, 4, 11, 1, 1, 128)
    a, delta, w, wq, s, b = _gemm_inputs(rng, 300, 1024, 4096, 8)
    with pytest.raises(RuntimeError, match="INT4 weights only"):
        _cfg(a, delta, wq, s, b, 8, 11, 1, 2, 128)


def test_wgmma_register_a_refuses_int8_and_unknown_tiles(rng):
    if torch.cuda.get_device_capability() != (9, 0) or "wgmma=1" not in kernels.build_info():
        pytest.skip("wgmma needs an sm_90 device and an sm_90 build")
    a, delta, w, wq, s, b = _gemm_inputs(rng, 50, 256, 128, 8)
    with pytest.raises(RuntimeError, match="INT4 weights only"):
        _cfg(a, delta, wq, s, b, 8, 10, 1, 1, 64)
    a, delta, w, wq, s, b = _gemm_inputs(rng, 50, 256, 128, 4)
    with pytest.raises(RuntimeError, match=r"no wgmma instance \(wgm, wgn, bn\) = \(2, 1, 64\) for kind 10"):
        _cfg(a, delta, wq, s, b, 4, 10, 2, 1, 64)


def test_wgmma_split_k_refuses_bad_splits(rng):
    if torch.cuda.get_device_capability() != (9, 0) or "wgmma=1" not in kernels.build_info():
        pytest.skip("wgmma needs an sm_90 device and an sm_90 build")
    a, delta, w, wq, s, b = _gemm_inputs(rng, 50, 256, 128, 8)
    with pytest.raises(RuntimeError, match="split-K"):
        _cfg(a, delta, wq, s, b, 8, 3, 1, 1, 64, 3)  # 3 CTAs for 2 chunks
    with pytest.raises(RuntimeError, match="split-K"):
        _cfg(a, delta, wq, s, b, 8, 4, 2, 1, 128, 2)  # clusters do not split


def test_a_small_m_configuration_without_an_instance_is_named():
    """An explicit (nt, wr) with no template instance is refused naming it, not as a CUDA error."""
    a, delta, w, wq, s, b = _gemm_inputs(torch.Generator().manual_seed(3), 16, 256, 128, 4)
    with pytest.raises(RuntimeError, match=r"no lean instance \(nt, wr\) = \(3, 2\)"):
        _cfg(a, delta, wq, s, b, 4, 9, 3, 2, 1)
    x = torch.randn(40, 256).to(torch.bfloat16).to(DEV)
    with pytest.raises(RuntimeError, match=r"no lean instance \(nt, wr\) = \(8, 4\)"):
        torch.ops.fq.w4a16_cfg(x, wq.to(DEV), s.to(DEV), b.to(DEV), 8, 1, 4, 1)


@pytest.mark.parametrize("bits", [4, 8])
@pytest.mark.parametrize("wgm,wgn,bn", [(2, 1, 256), (2, 1, 128), (1, 2, 128)])
def test_wgmma_cluster_paths(rng, bits, wgm, wgn, bn):
    """Kind 4: two CTAs of a cluster share (multicast) the weight tile; odd token-tile counts
    leave the second CTA of the last cluster past M."""
    if torch.cuda.get_device_capability() != (9, 0) or "wgmma=1" not in kernels.build_info():
        pytest.skip("wgmma needs an sm_90 device and an sm_90 build")
    bmt = 64 * wgm
    for m, k, n in [(2 * bmt, 1024, bn * wgn), (bmt, 2048, 2 * bn * wgn), (3 * bmt - 5, 1056, 520),
                    (1024, 4096, 3 * bn * wgn + 8), (65, 96, 30), (5 * bmt + 1, 6144, 256)]:
        a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, bits)
        y = _cfg(a, delta, wq, s, b, bits, 4, wgm, wgn, bn)
        _check_linear(y, a, delta, w, s, b, torch.float32)


def test_odd_k_padding_path(rng):
    for bits in (4, 8):
        a, delta, w, wq, s, b = _gemm_inputs(rng, 20, 100, 72, bits)  # K % 32 != 0 -> padded copy
        op = kernels.w4a4_linear if bits == 4 else kernels.w8a8_linear
        y = op(a.to(DEV), delta.to(DEV), wq.to(DEV), s.to(DEV), b.to(DEV), out_dtype=torch.float32)
        _check_linear(y, a, delta, w, s, b, torch.float32)


def _w4a16_ref(x, w, s, b):
    y = x.float() @ (w.float() * s[:, None]).T
    return y + b if b is not None else y


def _w4a16_tol(ref, dtype=torch.bfloat16):
    """One rounding of the activations' dtype relative, plus a floor for outputs near zero."""
    return ref.abs() * (2.0 ** -7 if dtype == torch.bfloat16 else 2.0 ** -10) + 1e-3 * (ref.abs().max() + 1) / 64


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("m,k,n,nt,split", [(1, 1536, 9216, 0, 0), (4, 1536, 3072, 1, 2), (16, 1024, 200, 2, 1),
                                            (33, 2048, 512, 8, 4), (100, 96, 64, 0, 0), (8, 100, 40, 0, 0)])
def test_w4a16(rng, dtype, m, k, n, nt, split):
    x = (torch.randn(m, k, generator=rng)).to(dtype)
    w = torch.randint(-7, 8, (n, k), generator=rng, dtype=torch.int8)
    s = torch.rand(n, generator=rng) * 1e-2 + 1e-3
    b = torch.randn(n, generator=rng)
    wq = pack_int4(w)
    if nt or split:
        y = torch.ops.fq.w4a16_cfg(x.to(DEV), wq.to(DEV), s.to(DEV), b.to(DEV), nt, split)
    else:
        y = kernels.w4a16_linear(x.to(DEV), wq.to(DEV), s.to(DEV), b.to(DEV))
    ref = _w4a16_ref(x, w, s, b)
    assert y.dtype == dtype
    err = (y.cpu().float() - ref).abs()
    tol = _w4a16_tol(ref, dtype)
    assert bool((err <= tol).all()), f"max err {float(err.max())} (ref scale {float(ref.abs().max())})"


@pytest.mark.parametrize("m,k,n,split", [(1, 1024, 3072, 1), (5, 1056, 200, 3), (16, 1536, 1000, 2), (1, 4096, 520, 4)])
def test_w4a16_configurations_and_lean_issue(rng, m, k, n, split):
    """Every W4A16 configuration of the modulation GEMVs (nt, wr) in {(1,1) (1,2) (1,4) (2,1)},
    with and without the lean stage issue: within bf16 rounding of the float reference, and the
    lean kernel bit-identical to the generic one of the same configuration (same chunk function,
    same stage and reduction order), on K tails, N off the row tile and split-K."""
    x = torch.randn(m, k, generator=rng).to(torch.bfloat16)
    w = torch.randint(-7, 8, (n, k), generator=rng, dtype=torch.int8)
    s = torch.rand(n, generator=rng) * 1e-2 + 1e-3
    b = torch.randn(n, generator=rng)
    args = [t.to(DEV) for t in (x, pack_int4(w), s, b)]
    ref = _w4a16_ref(x, w, s, b)
    tol = _w4a16_tol(ref)
    for nt, wr in ((1, 1), (1, 2), (1, 4), (2, 1)):
        sp = min(split, (k + 127) // 128)
        y = torch.ops.fq.w4a16_cfg(*args, nt, sp, wr, 0)
        y_lean = torch.ops.fq.w4a16_cfg(*args, nt, sp, wr, 1)
        err = (y.cpu().float() - ref).abs()
        assert bool((err <= tol).all()), f"nt={nt} wr={wr}: max err {float(err.max())}"
        assert torch.equal(y_lean, y), f"nt={nt} wr={wr}: lean differs at {int((y_lean != y).sum())} outputs"



@pytest.mark.parametrize("m", [17, 41, 64])
def test_w4a16_lean_with_the_heuristic_group_above_16_tokens(rng, m):
    """Lean W4A16 with nt and wr left to the heuristic at 17-64 tokens (whose own group has no
    lean instance) runs the lean (2, 1) instance over several M tiles: bit-identical to the
    generic kernel of that configuration and within bf16 rounding of the float reference."""
    k, n = 1536, 1000
    x = torch.randn(m, k, generator=rng).to(torch.bfloat16)
    w = torch.randint(-7, 8, (n, k), generator=rng, dtype=torch.int8)
    s = torch.rand(n, generator=rng) * 1e-2 + 1e-3
    b = torch.randn(n, generator=rng)
    args = [t.to(DEV) for t in (x, pack_int4(w), s, b)]
    y_lean = torch.ops.fq.w4a16_cfg(*args, 0, 1, 0, 1)
    y = torch.ops.fq.w4a16_cfg(*args, 2, 1, 1, 0)
    ref = _w4a16_ref(x, w, s, b)
    err = (y_lean.cpu().float() - ref).abs()
    assert bool((err <= _w4a16_tol(ref)).all()), f"max err {float(err.max())}"
    assert torch.equal(y_lean, y), f"lean differs at {int((y_lean != y).sum())} outputs"

def test_cuda_graph_and_compile(rng):
    m, k, n = 32, 2048, 1024
    x = _rand_x(rng, m, k, torch.bfloat16).to(DEV)
    inv = (torch.rand(k, generator=rng) + 0.5).to(DEV)
    _, _, w, wq, s, b = _gemm_inputs(rng, m, k, n, 4)
    wq, s, b = wq.to(DEV), s.to(DEV), b.to(DEV)

    def f(xx):
        codes, delta = torch.ops.fq.prologue(xx, inv, 64, 4, 1.0)
        return torch.ops.fq.w4a4_linear(codes, delta, wq, s, b, torch.float32)

    eager = f(x)
    ref_codes, ref_delta = site_prologue(x.cpu(), 4, inv_scale=inv.cpu(), beta=64)
    assert torch.equal(eager.cpu(), integer_linear(ref_codes, ref_delta, w, s.cpu(), b.cpu()))
    static_x = x.clone()
    f(static_x)
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = f(static_x)
    x2 = _rand_x(rng, m, k, torch.bfloat16).to(DEV)
    static_x.copy_(x2)
    graph.replay()
    torch.cuda.synchronize()
    assert torch.equal(out, f(x2))
    compiled = torch.compile(f, fullgraph=True)
    assert torch.equal(compiled(x2), f(x2))


# ---- the fused prologue (fq::quant_linear: prologue and register-A GEMM in one launch) ----------
FUSED_RE = r"wgmma_ra_kernel<\d, \d+, false, true>"


def _site_inputs(g, m, k, n, beta, use_inv, zero_rows=True):
    x = _rand_x(g, m, k, torch.bfloat16, zero_rows=zero_rows).to(DEV)
    inv = (torch.rand(k, generator=g) + 0.5).to(DEV) if use_inv else None
    _, _, w, wq, s, b = _gemm_inputs(g, m, k, n, 4)
    return x, inv, w, wq.to(DEV), s.to(DEV), b.to(DEV), s, b


def test_compiled_prologue_by_the_compiler_launches_only_fq_gemms(rng):
    """set_prologue_impl("compiler") on the GPU: a fused gate/up site behind an RMSNorm-like
    scaling, compiled with CUDA graphs, runs no fq prologue kernel and one fq GEMM. Its outputs, on
    a bf16 input the graph takes as it is, stay within one bf16 rounding of the eager kernel path
    (codes equal, delta within two ulps: test_reference_prologue_through_inductor_...). Behind the
    norm the eager path is no reference: run so on an H200 (2026-12-25, 64c3fe4), 47% of the
    outputs moved by more than that, because the compiled norm is not the eager norm (on the CPU
    it differs at 26% of its bf16 outputs) and the norm fused with the prologue is not the norm
    compiled alone (tools/device/compiled_prologue_probe.py, docs/kernels.md)."""
    from fq.qlinear import QuantLinear, SitePrologue, fuse_site_gemms, set_prologue_impl
    from fq.transforms import BlockHadamard, Transform
    d = 1024
    pro = SitePrologue("blk.gateup", Transform.fold_before(torch.rand(d, generator=rng) + 0.5, BlockHadamard(64)),
                       bits=4).to(DEV)
    mods = [QuantLinear(f"c{i}", torch.randint(-7, 8, (4096, d), generator=rng, dtype=torch.int8),
                        torch.rand(4096, generator=rng) * 1e-2 + 1e-3, None, 4, pro, torch.bfloat16).to(DEV)
            for i in range(2)]
    assert fuse_site_gemms(torch.nn.ModuleList(mods)) == 1
    gain = (torch.rand(d, generator=rng) + 0.5).to(DEV, torch.bfloat16)

    def behind_norm(x):
        h = (x.float() * torch.rsqrt(x.float().pow(2).mean(-1, keepdim=True) + 1e-6)).to(x.dtype) * gain
        return [m(h) for m in mods]

    def plain(x):
        return [m(x) for m in mods]
    x = _rand_x(rng, 50, d, torch.bfloat16, zero_rows=False).to(DEV)
    set_prologue_impl("compiler")
    try:
        _, names = _compiled_and_profiled(behind_norm, x)
        eager = plain(x)
        got, plain_names = _compiled_and_profiled(plain, x)
    finally:
        set_prologue_impl("kernel")
    for ns in (names, plain_names):
        fq_names = [n for n in ns if "fqk::" in n]
        assert not [n for n in fq_names if "prologue_kernel" in n] and len(fq_names) == 1, fq_names
    for a, b in zip(got, eager):
        torch.testing.assert_close(a.float(), b.float(), rtol=2 ** -7, atol=1e-5)


@pytest.fixture
def heuristic_dispatch():
    """The automatic kernel choice alone (no dispatch table), the same on every 132-SM GPU; the
    shipped tables again afterwards."""
    kernels.install_tuning([])
    yield
    kernels.install_tuning()


def _site_reference(x, inv, w, s, b, beta, clip, bits=4):
    codes, delta = site_prologue(x.cpu(), bits, inv_scale=None if inv is None else inv.cpu(), beta=beta or None,
                                 clip_ratio=clip)
    return integer_linear(codes, delta, w, s, b)


@pytest.mark.parametrize("wgn,bt", [(w, t) for t in (16, 32, 48, 64) for w in (1, 2)])
@pytest.mark.parametrize("split", [1, 3])
def test_quant_linear_fused_instances(rng, tmp_path, wgn, bt, split):
    """Every fused instance, reached through a dispatch-table entry of kind 10: one launch (no
    prologue kernel), float32 outputs bit-identical to the reference prologue and eq. (integer),
    tokens off the tile, N off the 64-row tiles, zero tokens and outlier channels included."""
    import json
    import re
    m, k, n = max(1, bt - 3), 2048, 1000
    x, inv, w, wq, s, b, s_cpu, b_cpu = _site_inputs(rng, m, k, n, 64, True)
    table = tmp_path / "t.json"
    table.write_text(json.dumps({"device": torch.cuda.get_device_name(), "configs": [
        {"bits": 4, "M": m, "K": k, "N": n, "kind": 10, "p": [1, wgn, bt], "split": split}]}))
    try:
        kernels.install_tuning([table])
        assert kernels.quant_linear_fuses(DEV, 4, m, k, n, fuse=1)
        y, names = _kernel_names(lambda: kernels.quant_linear(x, inv, 64, 4, wq, s, b, out_dtype=torch.float32, fuse=1))
    finally:
        kernels.install_tuning()
    assert any(re.search(FUSED_RE, nm) for nm in names) and not any("prologue_kernel" in nm for nm in names), names
    assert torch.equal(y.cpu(), _site_reference(x, inv, w, s_cpu, b_cpu, 64, 1.0))


FUSED_AUTO_CASES = [  # m, k, n, beta, inv, clip, whether fuse=1 takes one launch (the automatic choice)
    (41, 1536, 4608, 64, True, 1.0, True),     # GR00T's DiT q/k/v at 41 tokens: 72 CTAs, a row each
    (41, 1536, 1536, 64, True, 1.0, True),     # its attention output: 24 CTAs, two rows each
    (41, 6144, 1536, 64, True, 0.9, True),     # its FF down: split-K
    (50, 1024, 8192, 256, True, 1.0, True),    # pi0.5's expert gate/up
    (50, 4096, 1024, 128, False, 1.0, True),   # its down (split-K), no fold-before scale
    (33, 2048, 2560, 0, True, 0.75, True),     # no rotation, clipped
    (64, 8192, 2048, 64, True, 1.0, True),     # the longest rows one warpgroup holds
    (16, 2048, 8192, 64, True, 1.0, True),     # kind 10 at 16 tokens (wide N): two warpgroups
    (41, 1536, 64, 64, True, 1.0, True),       # one CTA quantizes all 41 rows
    (50, 16384, 2048, 64, True, 1.0, False),   # K past one warpgroup's rows: two launches
    (7, 2048, 1024, 64, True, 1.0, False),     # the small-M kernel's shape: two launches
]


@pytest.mark.parametrize("m,k,n,beta,use_inv,clip,fused", FUSED_AUTO_CASES)
def test_quant_linear_auto(rng, heuristic_dispatch, m, k, n, beta, use_inv, clip, fused):
    """fq::quant_linear with the automatic kernel choice: two launches by default, one with fuse=1
    where its plan says (quant_linear_fuses), and every way the same bits as the reference."""
    import re
    x, inv, w, wq, s, b, s_cpu, b_cpu = _site_inputs(rng, m, k, n, beta, use_inv)
    want = _site_reference(x, inv, w, s_cpu, b_cpu, beta, clip)
    assert kernels.quant_linear_fuses(DEV, 4, m, k, n) is fused
    assert not kernels.quant_linear_fuses(DEV, 4, m, k, n, fuse=0)
    for fuse in (0, 1):
        y, names = _kernel_names(lambda: kernels.quant_linear(x, inv, beta, 4, wq, s, b, clip_ratio=clip,
                                                              out_dtype=torch.float32, fuse=fuse))
        one = any(re.search(FUSED_RE, nm) for nm in names)
        assert one is (fused and fuse == 1), (fuse, names)
        assert one is not any("prologue_kernel" in nm for nm in names), names
        assert torch.equal(y.cpu(), want), f"fuse={fuse}"
    yb = kernels.quant_linear(x, inv, beta, 4, wq, s, b, clip_ratio=clip, fuse=1)  # bf16: one rounding of the same
    assert torch.equal(yb.cpu(), want.to(torch.bfloat16))


def test_quant_linear_takes_two_launches_where_it_cannot_fuse(rng):
    """W8A8, and float32 or float16 inputs: the prologue kernel and the GEMM, with the same bits."""
    m, k, n = 41, 1536, 4608
    _, _, w8, _, s, b = _gemm_inputs(rng, m, k, n, 8)
    x = _rand_x(rng, m, k, torch.bfloat16).to(DEV)
    inv = (torch.rand(k, generator=rng) + 0.5).to(DEV)
    assert not kernels.quant_linear_fuses(DEV, 8, m, k, n, fuse=1)
    y = kernels.quant_linear(x, inv, 64, 8, w8.to(DEV), s.to(DEV), b.to(DEV), out_dtype=torch.float32)
    assert torch.equal(y.cpu(), _site_reference(x, inv, w8, s, b, 64, 1.0, bits=8))
    _, _, w4, wq, s4, b4 = _gemm_inputs(rng, m, k, n, 4)
    for dt in (torch.float32, torch.float16):
        xd = _rand_x(rng, m, k, dt).to(DEV)
        yd, names = _kernel_names(lambda: kernels.quant_linear(xd, inv, 64, 4, wq.to(DEV), s4.to(DEV), b4.to(DEV),
                                                               out_dtype=torch.float32, fuse=1))
        assert any("prologue_kernel" in nm for nm in names), names
        assert torch.equal(yd.cpu(), _site_reference(xd, inv, w4, s4, b4, 64, 1.0))


def test_quant_linear_fused_back_to_back_and_in_a_cuda_graph(rng, heuristic_dispatch):
    """Fused launches one after another (each resets the counters the next takes its tickets from,
    and programmatic dependent launch lets the next start early), eagerly and captured in one CUDA
    graph replayed on new inputs: every output the reference's, every replay the eager result."""
    shapes = [(41, 1536, 4608), (41, 1536, 1536), (41, 6144, 1536), (50, 1024, 8192), (41, 1536, 4608)]
    ops = []
    for m, k, n in shapes:
        x, inv, w, wq, s, b, s_cpu, b_cpu = _site_inputs(rng, m, k, n, 64, True)
        assert kernels.quant_linear_fuses(DEV, 4, m, k, n)
        ops.append((x, inv, w, wq, s, b, s_cpu, b_cpu))

    def run(xs):
        return [kernels.quant_linear(xx, inv, 64, 4, wq, s, b, out_dtype=torch.float32, fuse=1)
                for xx, (_, inv, _, wq, s, b, _, _) in zip(xs, ops)]
    xs = [o[0] for o in ops]
    for _ in range(3):
        ys = run(xs)
    for y, (x, inv, w, _, _, _, s_cpu, b_cpu) in zip(ys, ops):
        assert torch.equal(y.cpu(), _site_reference(x, inv, w, s_cpu, b_cpu, 64, 1.0))
    static = [x.clone() for x in xs]
    run(static)
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        outs = run(static)
    for _ in range(2):
        fresh = [_rand_x(rng, x.shape[0], x.shape[1], torch.bfloat16).to(DEV) for x in xs]
        for st, f in zip(static, fresh):
            st.copy_(f)
        graph.replay()
        torch.cuda.synchronize()
        for o, e in zip(outs, run(fresh)):
            assert torch.equal(o, e)


def test_quant_linear_compiles(rng, heuristic_dispatch):
    m, k, n = 41, 1536, 4608
    x, inv, w, wq, s, b, s_cpu, b_cpu = _site_inputs(rng, m, k, n, 64, True)

    def f(xx):
        return torch.ops.fq.quant_linear(xx, inv, 64, 4, 1.0, wq, s, b, torch.float32, 1)
    torch._dynamo.reset()
    out, names = _compiled_and_profiled(f, x)
    import re
    assert any(re.search(FUSED_RE, nm) for nm in names), names
    assert torch.equal(out.cpu(), _site_reference(x, inv, w, s_cpu, b_cpu, 64, 1.0))


def test_require_names_the_op():
    kernels.require("w4a4_linear")
    with pytest.raises(Exception, match="does not exist"):
        kernels.require("w2a2_linear")


@pytest.mark.skipif(shutil.which("compute-sanitizer") is None, reason="compute-sanitizer not on PATH")
def test_compute_sanitizer_memcheck():
    env = dict(os.environ, PYTHONPATH=str(HERE.parents[1]))
    kinds = ",".join(u for u in kernels.KIND_UNITS if u != "6" and u not in SKIP_KINDS)
    proc = subprocess.run(["compute-sanitizer", "--tool", "memcheck", "--error-exitcode", "3", sys.executable,
                           str(HERE / "sanitize_kernels.py"), "--kinds", kinds], capture_output=True, text=True,
                          env=env, timeout=900)
    tail = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0, tail
    assert "ERROR SUMMARY: 0 errors" in proc.stdout + proc.stderr, tail
    assert "sanitize_kernels: ok" in proc.stdout, tail


def _compiled_and_profiled(f, x):
    """f compiled with CUDA graphs (reduce-overhead), run three times; then the outputs of one more
    call and the names of the CUDA kernels it ran."""
    torch._dynamo.reset()
    g = torch.compile(f, mode="reduce-overhead")
    for _ in range(3):
        torch.compiler.cudagraph_mark_step_begin()
        g(x)

    def once():
        torch.compiler.cudagraph_mark_step_begin()
        return g(x)
    return _kernel_names(once)


def _kernel_names(fn):
    from torch.profiler import ProfilerActivity, profile
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        out = fn()
        torch.cuda.synchronize()
    return out, [e.name for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA]


@pytest.mark.parametrize("bits", [4, 8])
def test_dispatch_table_is_taken_and_changes_no_bit(rng, bits, tmp_path):
    """An entry of the measured dispatch table (fq.kernels.install_tuning) sends exactly its
    (device, bits, M, K, N) to the named configuration: here the wgmma kernel at 16 tokens, where
    the heuristics take the small-M kernel; the output bits stay those of the reference, and
    another M, or clearing the table, goes back to the heuristics."""
    import json
    m, k, n = 16, 1024, 512
    a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, bits)
    args = [t.to(DEV) for t in (a, delta, wq, s, b)]
    op = kernels.w4a4_linear if bits == 4 else kernels.w8a8_linear
    table = tmp_path / "t.json"
    table.write_text(json.dumps({"device": torch.cuda.get_device_name(), "configs": [
        {"bits": bits, "M": m, "K": k, "N": n, "kind": 3, "p": [1, 1, 64], "split": 2}]}))
    try:
        assert kernels.install_tuning([table]) == {torch.cuda.get_device_name(): 1}
        y, names = _kernel_names(lambda: op(*args, out_dtype=torch.float32))
        _check_linear(y, a, delta, w, s, b, torch.float32)
        assert any("wgmma" in nm for nm in names) and not any("skinny" in nm for nm in names), names
        a2, d2 = args[0][:m - 1], args[1][:m - 1]  # M = 15: not in the table
        y2, names2 = _kernel_names(lambda: op(a2, d2, *args[2:], out_dtype=torch.float32))
        assert torch.equal(y2, y[:m - 1]) and not any("wgmma" in nm for nm in names2), names2
        kernels.install_tuning([])
        y3, names3 = _kernel_names(lambda: op(*args, out_dtype=torch.float32))
        assert torch.equal(y3, y) and not any("wgmma" in nm for nm in names3), names3
    finally:
        kernels.install_tuning()


def test_dispatch_table_w4a16_entry_is_taken(rng, tmp_path):
    """A bits-16 entry of the dispatch table sends fq::w4a16_linear at exactly its (M, K, N) to the
    named W4A16 configuration (here the lean 64-row one): the same output bits as that
    configuration called explicitly, and the heuristic's kernel again once the table is cleared."""
    import json
    m, k, n = 1, 1024, 3072
    x = torch.randn(m, k, generator=rng).to(torch.bfloat16).to(DEV)
    wq = pack_int4(torch.randint(-7, 8, (n, k), generator=rng, dtype=torch.int8)).to(DEV)
    s, b = (torch.rand(n, generator=rng) * 1e-2 + 1e-3).to(DEV), torch.randn(n, generator=rng).to(DEV)
    table = tmp_path / "t.json"
    table.write_text(json.dumps({"device": torch.cuda.get_device_name(), "configs": [
        {"bits": 16, "M": m, "K": k, "N": n, "kind": 9, "p": [1, 4, 1]}]}))
    want = torch.ops.fq.w4a16_cfg(x, wq, s, b, 1, 1, 4, 1)
    try:
        assert kernels.install_tuning([table]) == {torch.cuda.get_device_name(): 1}
        y, names = _kernel_names(lambda: kernels.w4a16_linear(x, wq, s, b))
        assert torch.equal(y, want)
        assert any("skinny_kernel<3" in nm and ", 1, 4, true>" in nm for nm in names), names
        kernels.install_tuning([])
        _, names2 = _kernel_names(lambda: kernels.w4a16_linear(x, wq, s, b))
        assert not any(", 1, 4, true>" in nm for nm in names2), names2
    finally:
        kernels.install_tuning()


@pytest.mark.parametrize("entry, says", [
    ({"bits": 16, "M": 1, "K": 1024, "N": 3072, "kind": 9, "p": [4, 2, 1]}, "no such (nt, wr) instance"),
    ({"bits": 4, "M": 16, "K": 1024, "N": 512, "kind": 1, "p": [3, 2, 1]}, "no such (nt, wr) instance"),
    ({"bits": 4, "M": 16, "K": 1024, "N": 512, "kind": 1, "p": [2, 2, 9]}, "exceeds the 128-channel chunks"),
    ({"bits": 4, "M": 16, "K": 1024, "N": 512, "kind": 3, "p": [2, 2, 64]}, "no such wgmma tile"),
    ({"bits": 8, "M": 16, "K": 1024, "N": 512, "kind": 4, "p": [2, 1, 256], "split": 2}, "no such wgmma tile"),
    ({"bits": 8, "M": 16, "K": 1024, "N": 512, "kind": 5, "p": [4, 4, 0]}, "resident kernel"),
    # an instance that exists, at a shape it cannot hold (every call would fail): refused at install
    ({"bits": 4, "M": 40, "K": 1024, "N": 512, "kind": 5, "p": [4, 2, 0]}, "cannot hold M tokens"),
    ({"bits": 8, "M": 64, "K": 16384, "N": 512, "kind": 8, "p": [8, 2, 0]}, "cannot hold M tokens"),
])
def test_dispatch_table_refuses_a_configuration_without_an_instance(tmp_path, entry, says):
    """The extension checks every entry against the launchers' own instance lists when the table
    is installed (not at the first GEMM of that shape), names the file and entry, and keeps the
    table it held."""
    import json
    good = {"bits": 4, "M": 32, "K": 1024, "N": 512, "kind": 3, "p": [1, 1, 64], "split": 2}  # no entry's shape
    table = tmp_path / "t.json"
    table.write_text(json.dumps({"device": torch.cuda.get_device_name(), "configs": [good, entry]}))
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps({"device": torch.cuda.get_device_name(), "configs": [good]}))
    try:
        assert kernels.install_tuning([ok]) == {torch.cuda.get_device_name(): 1}
        with pytest.raises(KernelTuningError) as ex:
            kernels.install_tuning([table])
        assert f"{table}: configs[1]" in str(ex.value) and says in str(ex.value), str(ex.value)
        assert kernels.tuning_state()["entries"] == {torch.cuda.get_device_name(): 1}
    finally:
        kernels.install_tuning()


def test_sweep_refuses_a_configuration_with_wrong_outputs(monkeypatch):
    """The dispatch-table sweep checks every configuration's output against the integer reference
    before timing it: a kernel that is fast but wrong (stood in here for the lean kind 9 by
    flipping one output) is recorded with an error and no time, the others are timed, and the
    table built from the sweep cannot take it."""
    from fq.bench import kernels as kb
    real = kb._linear_cfg

    def wrong_kind9(*args):
        y = real(*args)
        if args[6] == 9:
            y = y.clone()
            y[0, 0] = -y[0, 0] if y[0, 0] != 0 else 1.0
        return y

    if {"1", "9"} & SKIP_KINDS:
        pytest.skip(f"kinds {sorted({'1', '9'} & SKIP_KINDS)} faulted in this session's smoke run (FQ_GPU_SKIP_KINDS)")
    monkeypatch.setattr(kb, "_linear_cfg", wrong_kind9)
    # the other kinds the smoke run saw fault stay out, as in the lease's sweep
    recs = kb.run_sweep({"t": (512, 256)}, [16], log=lambda *_: None, skip_kinds=SKIP_KINDS)
    nine = [r for r in recs if r["kind"] == 9]
    one = [r for r in recs if r["kind"] == 1]
    assert nine and all(r["us"] is None and r["err"].startswith("wrong output: 1 of") for r in nine), nine[:2]
    assert one and all(r["us"] and "err" not in r for r in one), one[:2]
    auto = [r for r in recs if r["kind"] == "auto"]
    assert len(auto) == 2 and all(r["us"] and "err" not in r for r in auto)
    assert all(e["kind"] != 9 for e in kb.tuning_from_sweep(recs, min_gain=-1.0))


def test_sweep_with_prologue_times_the_pair_and_checks_each_output(monkeypatch):
    """`run_sweep(with_prologue=True)`: each timed closure runs the prologue on the activations and
    then its GEMM on those codes (one prologue kernel per call in the profiler; none without the
    option), every output is still checked against the integer reference, and the records say so."""
    from fq.bench import kernels as kb
    real, seen = kb.sweep_point, []

    def spy(base, cands, auto, weights, *a, **kw):
        seen.append((cands, auto, weights))
        return real(base, cands, auto, weights, *a, **kw)
    monkeypatch.setattr(kb, "sweep_point", spy)
    for with_prologue, prologues in ((True, 1), (False, 0)):
        seen.clear()
        recs = kb.run_sweep({"t": (512, 256)}, [96], log=lambda *_: None, skip_kinds=SKIP_KINDS | {"4", "7"},
                            with_prologue=with_prologue)
        assert all(r.get("prologue", False) is with_prologue for r in recs)
        assert not [r for r in recs if str(r.get("err", "")).startswith("wrong output")], recs
        assert {r["bits"] for r in recs if r["kind"] == "auto" and r["us"]} == {4, 8}
        if torch.cuda.get_device_capability() == (9, 0):
            assert any(r["kind"] == 10 and r["us"] for r in recs)
        for cands, auto, weights in seen:  # one candidate and the automatic choice of each bit width
            for run in (cands[0][1], auto):
                _, names = _kernel_names(lambda run=run: run(weights[1]))
                assert sum("prologue" in n for n in names) == prologues, names


def test_compiled_site_runs_one_prologue_for_its_consumers(rng):
    """q/k/v behind one SitePrologue, under torch.compile (CUDA graphs): one prologue kernel per
    call (fq.compile_passes merges the consumers' identical prologue calls), same outputs."""
    from fq.qlinear import QuantLinear, SitePrologue
    from fq.transforms import BlockHadamard, Transform
    d = 1024
    pro = SitePrologue("blk.qkv", Transform.fold_before(torch.rand(d, generator=rng) + 0.5, BlockHadamard(64)),
                       bits=4).to(DEV)
    mods = []
    for i, n in enumerate((1024, 256, 256)):
        codes = torch.randint(-7, 8, (n, d), generator=rng, dtype=torch.int8)
        mods.append(QuantLinear(f"c{i}", codes, torch.rand(n, generator=rng) * 1e-2 + 1e-3, None, 4, pro,
                                torch.bfloat16).to(DEV))

    def f(x):
        return [m(x) for m in mods]
    x = _rand_x(rng, 50, d, torch.bfloat16).to(DEV)
    eager = f(x)
    got, names = _compiled_and_profiled(f, x)
    for a, b in zip(got, eager):
        assert torch.equal(a, b)
    assert sum("prologue_kernel" in n for n in names) == 1, [n for n in names if "fq" in n]


@pytest.mark.parametrize("bits", [4, 8])
def test_fused_site_gemm_matches_per_consumer_kernels_eager_and_compiled(rng, bits):
    """fuse_site_gemms: one GEMM for a q/k/v site gives each consumer the same bits as its own
    GEMM, eagerly and under torch.compile (CUDA graphs), where the site costs one prologue and
    one GEMM launch per call."""
    from fq.qlinear import QuantLinear, SitePrologue, fuse_site_gemms
    from fq.transforms import BlockHadamard, Transform
    d, q = 1024, 2 ** (bits - 1) - 1
    pro = SitePrologue("blk.qkv", Transform.fold_before(torch.rand(d, generator=rng) + 0.5, BlockHadamard(64)),
                       bits=bits).to(DEV)
    mods = [QuantLinear(f"c{i}", torch.randint(-q, q + 1, (n, d), generator=rng, dtype=torch.int8),
                        torch.rand(n, generator=rng) * 1e-2 + 1e-3, None if i == 1 else torch.randn(n, generator=rng),
                        bits, pro, torch.bfloat16).to(DEV) for i, n in enumerate((1024, 256, 256))]

    def f(x):
        return [m(x) for m in mods]
    xs = [_rand_x(rng, m_tokens, d, torch.bfloat16).to(DEV) for m_tokens in (50, 300)]  # small-M and wgmma
    separate = [f(x) for x in xs]
    assert fuse_site_gemms(torch.nn.ModuleList(mods)) == 1
    for x, sep in zip(xs, separate):
        for a, b in zip(f(x), sep):
            assert torch.equal(a, b)
    x, separate = xs[-1], separate[-1]
    got, names = _compiled_and_profiled(f, x)
    for a, b in zip(got, separate):
        assert torch.equal(a, b)
    # fq kernels by their namespace only: Inductor names a float kernel after the op it feeds
    fq_names = [n for n in names if "fqk::" in n]
    assert sum("prologue_kernel" in n for n in fq_names) == 1, fq_names
    assert sum("prologue_kernel" not in n for n in fq_names) == 1, fq_names


@pytest.fixture
def heuristic_dispatch():
    """No measured dispatch table for the test (the shipped one back after it)."""
    kernels.install_tuning([])
    yield
    kernels.install_tuning()


def test_fused_weight_only_site_matches_per_consumer_kernels_eager_and_compiled(rng, heuristic_dispatch):
    """fuse_site_gemms on a weight-only (AdaLN) site: one stacked W4A16 GEMV gives each consumer
    the same bits as its own launch (at M <= 8 and K < 4096 the automatic choice has no split-K
    whatever N, so the stacked width changes no sum), eagerly and under torch.compile (CUDA
    graphs), where the site is one launch per call even when every consumer recomputes its
    input from a shared one, as GR00T's blocks do with silu(temb). With the heuristic dispatch:
    a measured table may give the stacked and the own-rows widths different CTAs or splits, and
    W4A16's float sums then round differently."""
    from fq.qlinear import WeightOnlyLinear, fuse_site_gemms
    d = 1536
    mods = [WeightOnlyLinear(f"blk{i}.norm1.linear", torch.randint(-7, 8, (n, d), generator=rng, dtype=torch.int8),
                             torch.rand(n, generator=rng) * 1e-2 + 1e-3,
                             None if i == 1 else torch.randn(n, generator=rng), 4, "auto", torch.bfloat16,
                             site="dit.adaln").to(DEV) for i, n in enumerate((3072, 3072, 3072))]

    def f(temb):  # relu, not GR00T's silu: exact in eager and in Inductor's kernels alike
        return [m(torch.relu(temb)) for m in mods]
    temb = torch.randn(1, d, generator=rng).to(DEV, torch.bfloat16)
    separate = f(temb)
    x = torch.relu(temb)
    shared_separate = [m(x) for m in mods]
    assert fuse_site_gemms(torch.nn.ModuleList(mods)) == 1
    for a, b in zip(f(temb), separate):  # eager, a fresh tensor per consumer: each its own rows
        assert torch.equal(a, b)
    for a, b in zip([m(x) for m in mods], shared_separate):  # eager, one tensor: the stacked launch
        assert torch.equal(a, b)
    got, names = _compiled_and_profiled(f, temb)
    for a, b in zip(got, separate):
        assert torch.equal(a, b)
    fq_names = [n for n in names if "fqk::" in n]  # not "..._fused_relu_w4a16_linear_..." (a float kernel)
    assert len(fq_names) == 1, fq_names


def _kernel_grids(fn, tmp_path):
    """fn's output and the (name, grid) of each CUDA kernel it launched, from the profiler's trace."""
    import json
    from torch.profiler import ProfilerActivity, profile
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        out = fn()
        torch.cuda.synchronize()
    path = tmp_path / "trace.json"
    prof.export_chrome_trace(str(path))
    events = json.loads(path.read_text())["traceEvents"]
    return out, [(e["name"], tuple(e["args"]["grid"])) for e in events
                 if e.get("cat") == "kernel" and "grid" in e.get("args", {})]


@pytest.mark.parametrize("bits,m,k,n,split", [
    (4, 256, 6144, 2048, 2),   # 64 tiles of 64 x 128: two CTAs per tile
    (4, 256, 4096, 1024, 4),   # 32 tiles: four
    (4, 167, 2048, 2048, 2),
    (4, 256, 2048, 4096, 1),   # 128 tiles, about one wave: unsplit
    (8, 256, 6144, 2048, 2),
    (8, 256, 2048, 2048, 1),   # INT8 splits from K = 4096 only
])
def test_auto_wgmma_split_k(rng, bits, m, k, n, split, heuristic_dispatch, tmp_path):
    """Above 64 tokens the automatic choice splits K across CTAs (the wgmma grid's z) where the
    64 x 128 output tiles fill at most half the machine and K is long enough (docs/kernels.md,
    Dispatch); every split gives the reference's bits."""
    if torch.cuda.get_device_properties(DEV).multi_processor_count != 132:
        pytest.skip("the expected splits are those of a 132-SM device")
    op = kernels.w4a4_linear if bits == 4 else kernels.w8a8_linear
    a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, bits)
    y, grids = _kernel_grids(lambda: op(*(t.to(DEV) for t in (a, delta, wq, s, b)), out_dtype=torch.float32),
                             tmp_path)
    _check_linear(y, a, delta, w, s, b, torch.float32)
    wg = [g for nm, g in grids if "wgmma" in nm]
    assert len(wg) == 1 and wg[0][2] == split, grids


@pytest.mark.parametrize("m,k,n,bt,split,wgn", [
    (256, 2048, 4096, 64, 1, 2),     # 128 tiles of 64 tokens x 128 rows: one wave
    (256, 1536, 4608, 128, 1, 2),    # 144 tiles of 64 would take two waves, 72 of 128 one
    (1024, 2048, 12288, 256, 1, 2),  # 384 tiles of 256 (3 waves) against 768 of 128 (6)
    (1024, 4096, 1024, 64, 1, 2),
    (1024, 2048, 2048, 128, 1, 2),
    (167, 6144, 2048, 64, 2, 2),     # 48 tiles: split-K in two
    (100, 4096, 1024, 64, 4, 2),     # 16 tiles: four
    (167, 2048, 12288, 64, 1, 2),    # no 256-token tile for 167 tokens
    (16, 2048, 12288, 16, 1, 2),     # at 32 tokens or fewer: wide outputs,
    (16, 16384, 2048, 16, 8, 2),     # long K (split 8),
    (41, 1536, 4608, 48, 1, 1),      # 33-64 tokens: every shape, 64-row tiles where they make one wave
    (41, 6144, 1536, 48, 4, 1),      # 24 tiles: split 4
    (50, 1024, 2560, 64, 1, 1),
    (64, 2048, 4096, 64, 2, 1),      # 64 tiles: split 2
    (50, 2048, 32768, 64, 1, 2),     # 512 tiles of 64 rows: two warpgroups
])
def test_auto_register_a_tiles(rng, m, k, n, bt, split, wgn, heuristic_dispatch, tmp_path):
    """INT4 runs kind 10 (the register-A wgmma) above 32 tokens and at wide outputs or long K below
    (`auto_takes_ra`), with two consumer warpgroups (one at 33-64 tokens where its 64-row tiles make
    one wave), the token tile of the fewest efficiency-weighted tile-waves (one tile that holds the
    batch at 64 tokens or fewer) and split-K where the tiles fill at most half the machine
    (`wgmma_ra_auto`, docs/kernels.md, Dispatch); the grid (token tiles, weight-row tiles, split)
    shows the choice, and the output has the reference's bits."""
    import re
    if torch.cuda.get_device_properties(DEV).multi_processor_count != 132:
        pytest.skip("the expected tiles are those of a 132-SM device")
    a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, 4)
    y, grids = _kernel_grids(lambda: kernels.w4a4_linear(*(t.to(DEV) for t in (a, delta, wq, s, b)),
                                                         out_dtype=torch.float32), tmp_path)
    _check_linear(y, a, delta, w, s, b, torch.float32)
    wg = [(nm, g) for nm, g in grids if "wgmma" in nm]
    assert len(wg) == 1, grids
    tmpl = re.search(r"wgmma_ra_kernel<(\d+), (\d+)[,>]", wg[0][0])
    assert tmpl and (int(tmpl.group(1)), int(tmpl.group(2))) == (wgn, bt), wg
    assert wg[0][1] == (-(-m // bt), -(-n // (64 * wgn)), split), wg


@pytest.mark.parametrize("bits", [8])
def test_auto_small_m_token_groups(rng, bits, heuristic_dispatch):
    """The automatic small-M choice at 33-48 tokens runs the 48-token groups (nt = 6 in the
    kernel's template arguments), above 48 the 64-token ones, and both give the reference's bits
    (docs/kernels.md, Dispatch). INT8 with N = 1536 and K >= 12 288 stays on the small-M kernel
    (shorter INT8 rows go to wgmma from 33 tokens; INT4 from 33 tokens takes kind 10 on sm_90,
    test_auto_register_a_tiles)."""
    import re
    k, n = 12288, 1536
    op = kernels.w8a8_linear
    for m, nt in ((41, 6), (48, 6), (49, 8)):
        a, delta, w, wq, s, b = _gemm_inputs(rng, m, k, n, bits)
        y, names = _kernel_names(lambda: op(*(t.to(DEV) for t in (a, delta, wq, s, b)), out_dtype=torch.float32))
        _check_linear(y, a, delta, w, s, b, torch.float32)
        groups = [int(g.group(1)) for g in (re.search(r"skinny_kernel<[^,<>]+, [^,<>]+, (\d+), \d+", nm)
                                            for nm in names) if g]
        assert groups == [nt], (m, names)  # the template's NT: tokens per CTA / 8
