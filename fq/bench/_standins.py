"""CPU stand-ins for fq's native kernels: custom ops that compute the fq reference math and
count their calls. Inside :func:`stand_in_kernels`, ``fq.kernels``' Python entry points
(prologue, W4A4 / W8A8 GEMM, prologue and GEMM together, W4A16) call them instead of the CUDA
extension, so a model on the kernel backend runs, traces and compiles on a machine with no GPU:
the CPU twin of the GPU benchmark's launch count (tests/test_compiled_launches.py) and the
CPU-overhead benchmark (``python -m fq.bench overhead``). They are never a fallback: nothing outside this context
reaches them."""
from __future__ import annotations

import collections
import contextlib

import torch

CALLS: collections.Counter = collections.Counter()  # "prologue", "quant_linear" and (op, M, K, N) -> calls


@torch.library.custom_op("fqcpu::prologue", mutates_args=())
def _prologue(x: torch.Tensor, inv_scale: torch.Tensor | None, beta: int, bits: int,
              clip_ratio: float) -> tuple[torch.Tensor, torch.Tensor]:
    from ..hadamard import block_fwht
    from ..quant import quantize_activations
    CALLS["prologue"] += 1
    z = x.float() if inv_scale is None else x.float() * inv_scale
    if beta:
        z = block_fwht(z, beta)
    codes, delta = quantize_activations(z, bits, clip_ratio)
    return codes, delta.float()


@_prologue.register_fake
def _(x, inv_scale, beta, bits, clip_ratio):
    return torch.empty_like(x, dtype=torch.int8), x.new_empty(x.shape[:-1], dtype=torch.float32)


@torch.library.custom_op("fqcpu::gemm", mutates_args=())
def _gemm(codes: torch.Tensor, delta: torch.Tensor, w: torch.Tensor, w_scale: torch.Tensor,
          bias: torch.Tensor | None, bits: int) -> torch.Tensor:
    from ..integer import integer_linear
    from ..qlinear import unpack_int4
    CALLS[(f"w{bits}a{bits}", codes.shape[0], codes.shape[1], w.shape[0])] += 1
    return integer_linear(codes, delta, unpack_int4(w) if bits == 4 else w, w_scale, bias)


@_gemm.register_fake
def _(codes, delta, w, w_scale, bias, bits):
    return codes.new_empty((codes.shape[0], w.shape[0]), dtype=torch.float32)


@torch.library.custom_op("fqcpu::quant_linear", mutates_args=())
def _quant_linear(x: torch.Tensor, inv_scale: torch.Tensor | None, beta: int, bits: int, clip_ratio: float,
                  w: torch.Tensor, w_scale: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """fq::quant_linear's stand-in: the prologue and the GEMM above, counted as one of each (and
    under "quant_linear")."""
    CALLS["quant_linear"] += 1
    codes, delta = _prologue(x, inv_scale, beta, bits, clip_ratio)
    return _gemm(codes, delta, w, w_scale, bias, bits)


@_quant_linear.register_fake
def _(x, inv_scale, beta, bits, clip_ratio, w, w_scale, bias):
    return x.new_empty((x.shape[0], w.shape[0]), dtype=torch.float32)


@torch.library.custom_op("fqcpu::w4a16", mutates_args=())
def _w4a16(x: torch.Tensor, w: torch.Tensor, w_scale: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    from ..qlinear import _weight_only_reference
    CALLS[("w4a16", x.shape[0], x.shape[1], w.shape[0])] += 1
    return _weight_only_reference(x, w, w_scale, bias, 4)


@_w4a16.register_fake
def _(x, w, w_scale, bias):
    return x.new_empty((x.shape[0], w.shape[0]))


def _flat(op, x, *args):
    """fq.kernels' entry points flatten the leading token dimensions; so do the stand-ins."""
    lead = x.shape[:-1]
    out = op(x.reshape(-1, x.shape[-1]), *args)
    return out.reshape(*lead, out.shape[-1])


def _prologue_entry(x, inv_scale, beta, bits, clip_ratio=1.0):
    lead, k = x.shape[:-1], x.shape[-1]
    codes, delta = torch.ops.fqcpu.prologue(x.reshape(-1, k), inv_scale, int(beta or 0), int(bits), float(clip_ratio))
    return codes.reshape(*lead, k), delta.reshape(lead)


def _linear_entry(bits):
    def linear(codes, delta, w, w_scale, bias=None, out_dtype=None):
        return _flat(lambda c, d: torch.ops.fqcpu.gemm(c, d, w, w_scale, bias, bits), codes, delta.reshape(-1))
    return linear


def _quant_linear_entry(x, inv_scale, beta, bits, w, w_scale, bias=None, clip_ratio=1.0, out_dtype=None, fuse=0):
    return _flat(lambda v: torch.ops.fqcpu.quant_linear(v, inv_scale, int(beta or 0), int(bits), float(clip_ratio),
                                                        w, w_scale, bias), x)


def _w4a16_entry(x, w, w_scale, bias=None):
    return _flat(lambda v: torch.ops.fqcpu.w4a16(v, w, w_scale, bias), x)


@contextlib.contextmanager
def stand_in_kernels():
    """``fq.kernels``' entry points replaced by the counting CPU ops above while the block runs
    (restored after it, also on error); yields the call counter, cleared on entry."""
    from .. import kernels
    patch = {"require": lambda *a, **k: None, "prologue": _prologue_entry, "w4a4_linear": _linear_entry(4),
             "w8a8_linear": _linear_entry(8), "w4a16_linear": _w4a16_entry, "quant_linear": _quant_linear_entry}
    saved = {name: getattr(kernels, name) for name in patch}
    for name, fn in patch.items():
        setattr(kernels, name, fn)
    CALLS.clear()
    try:
        yield CALLS
    finally:
        for name, fn in saved.items():
            setattr(kernels, name, fn)
