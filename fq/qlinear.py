"""Quantized modules: the shared per-site prologue and the consumers that read its codes.

- :class:`SitePrologue`  runtime z = T x then eq. (quant); one per site, shared by its
  consumers, and computed once per input tensor (the q/k/v or gate/up consumers reuse it).
- :class:`QuantLinear`   eq. (integer) with packed INT4 or INT8 weight codes.
- :class:`SiteGemm`      eq. (integer) for all consumers of a site in one GEMM (their weight
  rows stacked; :func:`fuse_site_gemms` builds them for deployment).
- :class:`WeightOnlyLinear` W4A16: float activations times dequantized INT4 weights.
- :class:`SiteWeightOnly` the weight-only form for all consumers of a site in one GEMV (their
  rows stacked; :func:`fuse_site_gemms` builds these too: the AdaLN/adaRMS modulation linears).
- :class:`FoldedLinear`  the float transformed projection W~ (T x) + b (no rounding), used to
  check Prop. 1 on whole policies.

Backends: ``reference`` (the integer reference of :mod:`fq.integer`, any device) and
``kernel`` (the CUDA ops of :mod:`fq.kernels`). ``auto`` picks the kernels for CUDA inputs and
raises if they are not built: there is no silent fallback to the slow path.
Where the kernel path's prologue runs under torch.compile: :func:`set_prologue_impl`.
"""
from __future__ import annotations

import os

import torch
from torch import nn
from torch.nn import functional as F

from .errors import KernelUnavailableError, SiteError
from .integer import integer_linear
from .quant import pack_int4, qmax, quantize_activations, quantize_activations_static, site_prologue, unpack_int4
from .transforms import BlockHadamard, IdentityRotation, Transform
from .compile_passes import install as _install_compile_pass

BACKENDS = ("auto", "reference", "kernel")
PROLOGUE_IMPLS = ("kernel", "compiler")
_prologue_impl = "kernel"


def set_prologue_impl(impl: str) -> None:
    """Where the kernel path's prologue runs inside torch.compile: ``"kernel"`` (default), one
    fq::prologue launch a site; ``"compiler"``, the reference's torch operations
    (:func:`fq.quant.site_prologue`), which the compiler may fuse with the operation before the
    site (its norm or residual add), with only the GEMM launched by fq. Eager calls launch
    fq::prologue either way. **Not the kernel's bits** (H200 and CPU, 2026-12-25): on a bf16 input
    as it is, Inductor's GPU code gives fq::prologue's codes, and delta within two ulps (it
    multiplies by 1/q where the kernel divides by q); fused behind a norm it quantizes the norm's
    output as the fused kernel computes it, a few codes in a thousand away from the separately
    compiled norm's (docs/kernels.md, tests/gpu/test_kernels.py). Not the default.
    Read when a consumer's launch plan is made (each eager call); ``FQ_PROLOGUE`` sets it at
    import. An experiment for the whole-policy latency (docs/latency.md)."""
    global _prologue_impl
    if impl not in PROLOGUE_IMPLS:
        raise ValueError(f"prologue implementation '{impl}': expected one of {', '.join(PROLOGUE_IMPLS)} "
                         f"(FQ_PROLOGUE)")
    _prologue_impl = impl


set_prologue_impl(os.environ.get("FQ_PROLOGUE", "kernel"))


def _kernel_prologue(flat: torch.Tensor, inv_scale: torch.Tensor | None, beta: int, bits: int, clip: float,
                     by_compiler: bool, site: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(codes int8 [M, d], delta [M]) of flat x [M, d] on the kernel path: fq::prologue, or inside
    torch.compile with ``by_compiler`` the reference's operations for the compiler to fuse
    (:func:`set_prologue_impl`)."""
    if by_compiler and torch.compiler.is_compiling():
        return site_prologue(flat, bits, inv_scale=inv_scale, beta=beta or None, clip_ratio=clip, site=site)
    from . import kernels
    return kernels.prologue(flat, inv_scale, beta, bits, clip)


def _integer_gemm(owner: nn.Module, codes: torch.Tensor, delta: torch.Tensor, use_kernel: bool,
                  out_dtype: torch.dtype, unpacked) -> torch.Tensor:
    """Eq. (integer) on ``owner``'s weights (``weight_codes``, ``weight_scale``, ``bias``,
    ``bits``) for codes [..., d]: the fq kernel, or the reference on ``unpacked()`` codes.
    Returns [M, n] (float32 on the reference path, ``out_dtype`` from the kernel)."""
    flat, d = codes.reshape(-1, owner.in_features), delta.reshape(-1)
    if not use_kernel:
        return integer_linear(flat, d, unpacked(), owner.weight_scale.to(d.dtype), owner.bias)
    if not owner._op_checked:
        from . import kernels
        kernels.require("w4a4_linear" if owner.bits == 4 else "w8a8_linear")
        owner._op_checked = True
    return _kernel_gemm(owner, owner.bits, flat, d, out_dtype)


def _kernel_gemm(owner: nn.Module, bits: int, flat: torch.Tensor, d: torch.Tensor,
                 out_dtype: torch.dtype) -> torch.Tensor:
    """The fq W{bits}A{bits} kernel on ``owner``'s weight buffers for flat codes [M, d]."""
    from . import kernels
    op = kernels.w4a4_linear if bits == 4 else kernels.w8a8_linear
    out = out_dtype if out_dtype in (torch.bfloat16, torch.float16, torch.float32) else None
    return op(flat, d, owner.weight_codes, owner.weight_scale, owner.bias, out_dtype=out)


def _site_quant_linear(owner: nn.Module, flat: torch.Tensor, inv_scale: torch.Tensor | None, beta: int, bits: int,
                     clip: float, x: torch.Tensor, stacked: bool) -> torch.Tensor:
    """A site's prologue and its one GEMM on ``owner``'s weights (a consumer, or the site's
    :class:`SiteGemm`) in one :func:`fq.kernels.quant_linear` call (its default: the two launches),
    [M, n]. Eagerly a stacked GEMM's output is cached for the same input tensor, so its consumers
    of one call share one launch (compiled graphs merge their identical calls:
    :mod:`fq.compile_passes`)."""
    from . import kernels
    compiling = torch.compiler.is_compiling()
    key = ("quant_linear", x.dtype)
    c = owner._cache if stacked and not compiling else None
    if c is not None and c[0] is x and c[1] == x._version and c[2] == key:
        return c[3]
    out = x.dtype if x.dtype in (torch.bfloat16, torch.float16, torch.float32) else None
    y = kernels.quant_linear(flat, inv_scale, beta, bits, owner.weight_codes, owner.weight_scale, owner.bias,
                             clip, out_dtype=out)
    if stacked and not compiling:
        owner._cache = (x, x._version, key, y)
    return y


class _ModeFlagOnly:
    """train()/eval() for fq's modules, which compute the same in both modes (no dropout, no batch
    statistics): the flag is set on the module and its children without nn.Module's per-module
    ``__setattr__``. lerobot's pi0.5 calls ``eval()`` on the whole policy at every call, and it
    visits a site's shared prologue once per consumer."""

    def train(self, mode: bool = True):
        if not isinstance(mode, bool):
            raise ValueError("training mode is expected to be boolean")
        self.__dict__["training"] = mode
        for m in self._modules.values():
            if m is not None:
                m.train(mode)
        return self


def _plan_field(name: str, doc: str, allowed: tuple | None = None) -> property:
    """A field the kernel path's launch plans (and a prologue's cached codes) are made from.
    Compiled code reads the plan, not the field, so setting the field drops what was derived from
    it (the owner's ``_fields_changed``); the next eager call makes the plan again. ``allowed``:
    the values it may take (anything else raises, naming the module)."""
    slot = "_" + name

    def get(self):
        return getattr(self, slot)

    def set(self, value):
        if allowed is not None and value not in allowed:
            who = getattr(self, "name", None) or getattr(self, "site", None) or type(self).__name__
            raise SiteError(f"'{who}': {name} must be one of {allowed}, got {value!r}")
        setattr(self, slot, value)
        self._fields_changed()
    return property(get, set, doc=doc)


class SitePrologue(_ModeFlagOnly, nn.Module):
    backend = _plan_field("backend", "'auto', 'reference' or 'kernel' (:data:`BACKENDS`).", BACKENDS)
    bits = _plan_field("bits", "activation code width (4 or 8).")
    clip_ratio = _plan_field("clip_ratio", "r of eq. (quant): the activation clipping ratio.")
    transform = _plan_field("transform", "the site transform T = D_o R D_i.")
    granularity = _plan_field("granularity", "'token' (dynamic per-token delta) or 'tensor' (static).")
    static_delta = _plan_field("static_delta", "delta of the 'tensor' granularity, else None.")

    def __init__(self, site: str, transform: Transform, bits: int, clip_ratio: float = 1.0,
                 granularity: str = "token", static_delta: float | None = None, backend: str = "auto"):
        super().__init__()
        qmax(bits, site)
        self._consumers: list[QuantLinear] = []  # their launch plans read this prologue's fields
        self._cache: tuple | None = None
        self._decided: dict = {}
        self.site = site
        self.transform = transform
        self.bits = bits
        self.clip_ratio = float(clip_ratio)
        self.granularity = granularity
        self.static_delta = static_delta
        self.backend = backend
        _install_compile_pass()  # compiled graphs: one prologue for all consumers (fq/compile_passes.py)
        for name in ("d_in", "d_out"):
            v = getattr(transform, name)
            self.register_buffer(name, None if v is None else v.detach().to(torch.float32).clone())

    def _fields_changed(self) -> None:
        """A field changed: the cached codes, the kernel-or-reference decisions and the
        consumers' launch plans were made from the old value."""
        self.clear_cache()
        self._decided = {}
        for c in self._consumers:
            c._launch_plan = None

    def kernel_supported(self) -> bool:
        rot = self.transform.rotation
        return (self.granularity == "token" and self.d_out is None
                and (isinstance(rot, IdentityRotation) or (isinstance(rot, BlockHadamard))))

    def kernel_block(self) -> int:
        """The block size beta of the kernel's FWHT (0: no rotation)."""
        rot = self.transform.rotation
        return rot.beta if isinstance(rot, BlockHadamard) else 0

    def _use_kernel(self, x: torch.Tensor) -> bool:
        """Kernel or reference for this input; decided once per (backend, device type) and
        remembered, so compiled graphs see a constant branch."""
        key = (self.backend, x.device.type)
        hit = self._decided.get(key)
        if hit is not None:
            return hit
        use = False
        if self.backend != "reference" and (self.backend == "kernel" or x.is_cuda):
            from . import kernels
            if not self.kernel_supported():
                raise KernelUnavailableError(
                    f"site '{self.site}': no kernel implements transform '{self.transform.describe()}' with "
                    f"{self.granularity}-granularity scales; use backend='reference'")
            kernels.require("prologue")
            use = True
        self._decided[key] = use
        return use

    def _apply_transform(self, x: torch.Tensor, dtype) -> torch.Tensor:
        """z = D_o R D_i x with this module's (device-resident) diagonals; no per-call objects,
        so compiled graphs trace straight through."""
        z = x.to(dtype)
        if self.d_in is not None:
            z = z * self.d_in.to(dtype)
        z = self.transform.rotation.apply(z)
        if self.d_out is not None:
            z = z * self.d_out.to(dtype)
        return z

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(codes int8 [..., d], delta [...]) for x [..., d]; cached for the same input tensor."""
        # The cache holds x itself, so an identity match cannot come from a recycled address.
        # Inside torch.compile the graph is functional: the identical prologue calls of a site's
        # consumers are merged by fq.compile_passes (the compilers do not merge custom ops).
        compiling = torch.compiler.is_compiling()
        if not compiling and self._cache is not None and self._cache[0] is x and self._cache[1] == x._version:
            return self._cache[2]
        if self._use_kernel(x):
            flat = x.reshape(-1, x.shape[-1])
            codes, delta = _kernel_prologue(flat, self.d_in, self.kernel_block(), self.bits, self.clip_ratio,
                                            _prologue_impl == "compiler", self.site)
            out = codes.reshape(x.shape), delta.reshape(x.shape[:-1])
        else:
            out = self.reference(x)
        if not compiling:
            self._cache = (x, x._version, out)
        return out

    def reference(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The fq reference quantization of x (eq. quant after the site transform), whatever the
        backend, uncached: what the kernel path must reproduce."""
        wd = torch.float64 if x.dtype == torch.float64 else torch.float32
        z = self._apply_transform(x, wd)
        if self.granularity == "tensor":
            return quantize_activations_static(z, self.bits, self.static_delta, self.site)
        return quantize_activations(z, self.bits, self.clip_ratio, self.site)

    def clear_cache(self) -> None:
        self._cache = None
        gemm = self._modules.get("gemm")
        if gemm is not None:
            gemm._cache = None


class _StackedRows:
    """A consumer whose weight buffers may be views of rows ``columns`` = [n0, n1) of its site's
    stacked module (``_stack``: a :class:`SiteGemm` or :class:`SiteWeightOnly`, built by
    :func:`fuse_site_gemms`). Moving or casting a model applies fn to each buffer on its own and
    would copy the views apart (the weights twice in memory), so after the children (hence the
    stacked module) the views are taken again."""

    _stack = None  # a property of the class that mixes this in: the stacked module, or None

    def _register_weights(self, codes: torch.Tensor, scales: torch.Tensor, bias: torch.Tensor | None,
                          bits: int) -> None:
        """The consumer's own weight buffers (packed INT4 or INT8 codes, float32 scales and bias)
        and its ``columns`` in a stacked module, None until :func:`fuse_site_gemms` sets them.
        The consumer holds its columns, not a lookup by name: compiled layers that share code (a
        graph break in every decoder layer) would otherwise be guarded on each layer's name and
        recompiled per layer."""
        self.out_features, self.in_features = codes.shape
        self.register_buffer("weight_codes", pack_int4(codes) if bits == 4 else codes.clone())
        self.register_buffer("weight_scale", scales.detach().to(torch.float32).clone())
        self.register_buffer("bias", None if bias is None else bias.detach().to(torch.float32).clone())
        self.columns: tuple[int, int] | None = None

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        self.view_stacked()
        return self

    def view_stacked(self) -> None:
        """Point this consumer's weight buffers at its rows of the stacked ones; nothing unfused.
        Its launch plan goes (fusion or a move changes it; the next eager call makes it again)."""
        self._launch_plan = None
        stack = self._stack
        if stack is None:
            return
        n0, n1 = self.columns
        self.weight_codes = stack.weight_codes[n0:n1]
        self.weight_scale = stack.weight_scale[n0:n1]
        if self.bias is not None:
            self.bias = stack.bias[n0:n1]


class QuantLinear(_ModeFlagOnly, _StackedRows, nn.Module):
    """y = s_j delta_t sum_c qW_jc qA_ct + b_j (eq. integer) reading a shared :class:`SitePrologue`."""

    def __init__(self, name: str, codes: torch.Tensor, scales: torch.Tensor, bias: torch.Tensor | None,
                 bits: int, prologue: SitePrologue, compute_dtype: torch.dtype = torch.float32):
        super().__init__()
        q = qmax(bits, name)
        if codes.dtype != torch.int8 or codes.dim() != 2:
            raise SiteError(f"consumer '{name}': weight codes must be a 2-D int8 tensor")
        if codes.numel() and int(codes.abs().max()) > q:
            raise SiteError(f"consumer '{name}': weight codes exceed +-{q} for {bits} bits")
        self.name = name
        self.bits = bits
        self._register_weights(codes, scales, bias, bits)
        self.prologue = prologue
        prologue._consumers.append(self)
        self._unpacked: torch.Tensor | None = None
        self._op_checked = False
        self._launch_plan: tuple | None = None
        # Callers that read ``proj.weight.dtype`` / ``.device`` (lerobot's pi0.5 does) see the
        # original compute dtype; the placeholder holds no data and is not saved.
        self.register_buffer("weight", torch.empty(0, dtype=compute_dtype), persistent=False)

    @property
    def stacked_gemm(self) -> "SiteGemm | None":
        """The site's stacked GEMM this consumer reads its columns from, or None (unfused)."""
        gemm = self.prologue._modules.get("gemm")
        return gemm if gemm is not None and self.columns is not None else None

    _stack = stacked_gemm

    def view_stacked(self) -> None:
        super().view_stacked()
        self._unpacked = None

    def codes(self, cache: bool = True) -> torch.Tensor:
        """Unpacked int8 weight codes [n, d] (cached unless ``cache`` is False)."""
        if self._unpacked is not None and self._unpacked.device == self.weight_codes.device:
            return self._unpacked
        codes = unpack_int4(self.weight_codes) if self.bits == 4 else self.weight_codes
        if cache:
            self._unpacked = codes
        return codes

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.compiler.is_compiling():
            plan = self._launch_plan
            if plan is not None and plan[0] == x.device.type:
                return self._planned_forward(x, plan)
        if x.shape[-1] != self.in_features:
            raise SiteError(f"consumer '{self.name}': input has {x.shape[-1]} channels, expected {self.in_features}")
        if not torch.compiler.is_compiling():
            self._launch_plan = plan = self._make_launch_plan(x)
            if plan is not None and plan[-1]:  # the site's one GEMM with its prologue: as compiled code runs it
                return self._planned_forward(x, plan)
        codes, delta = self.prologue(x)
        out_dtype = x.dtype if x.dtype.is_floating_point else torch.float32
        gemm = self.stacked_gemm
        if gemm is not None:
            n0, n1 = self.columns
            return gemm(codes, delta, self.prologue._use_kernel(x), x.dtype)[..., n0:n1].to(out_dtype)
        y = _integer_gemm(self, codes, delta, self.prologue._use_kernel(x), x.dtype, self.codes)
        return y.reshape(*x.shape[:-1], self.out_features).to(out_dtype)

    def _make_launch_plan(self, x: torch.Tensor) -> tuple | None:
        """The constants of this consumer's kernel path for inputs on x's device type, in one
        tuple of literals (None on the reference path). Made at each eager call; compiled code
        reads it as one guarded value instead of the dozen attributes of the consumer, its
        prologue and its GEMM (Dynamo re-checks every attribute a traced call read at every call,
        and pi0.5's sampling loop waits for the GPU before each denoising step: docs/latency.md).
        :func:`set_backend` and fusion drop it, so a compiled call after either traces again.
        The field before the last says whether compiled code takes the prologue as the reference's
        operations (:func:`set_prologue_impl`); the last whether the site's prologue and its GEMM
        go to one :func:`fq.kernels.quant_linear` call (one graph node, no codes between ops): the
        site has one GEMM (stacked, or one consumer) with the prologue's bits, so no other consumer
        needs its codes, and the prologue is fq's."""
        pro = self.prologue
        if not pro._use_kernel(x):
            return None
        gemm = self.stacked_gemm
        owner = gemm if gemm is not None else self
        n0, n1 = self.columns if gemm is not None else (0, self.out_features)
        by_compiler = _prologue_impl == "compiler"
        one_call = (int(owner.bits) == int(pro.bits) and (gemm is not None or len(pro._consumers) == 1)
                    and not by_compiler)
        if one_call:
            from . import kernels
            kernels.require("quant_linear", x.device)  # remembered once it passes
        return (x.device.type, self.in_features, int(pro.kernel_block()), int(pro.bits), float(pro.clip_ratio),
                int(owner.bits), int(owner.out_features), int(n0), int(n1), gemm is not None, by_compiler, one_call)

    def _planned_forward(self, x: torch.Tensor, plan: tuple) -> torch.Tensor:
        """The kernel path of :meth:`forward` from its launch plan (inside torch.compile): the
        same prologue and GEMM calls with the same arguments, so the same bits (with the plan's
        ``by_compiler``, the prologue as the reference's operations, which on the GPU is not yet
        bit-faithful: :func:`set_prologue_impl`)."""
        _, k, beta, abits, clip, wbits, n, n0, n1, stacked, by_compiler, one_call = plan
        if x.shape[-1] != k:
            raise SiteError(f"consumer '{self.name}': input has {x.shape[-1]} channels, expected {k}")
        pro = self.prologue
        owner = pro._modules["gemm"] if stacked else self
        lead = x.shape[:-1]
        if one_call:
            y = _site_quant_linear(owner, x.reshape(-1, k), pro.d_in, beta, abits, clip, x, stacked).reshape(*lead, n)
        else:
            codes, delta = _kernel_prologue(x.reshape(-1, k), pro.d_in, beta, abits, clip, by_compiler, pro.site)
            y = _kernel_gemm(owner, wbits, codes, delta, x.dtype).reshape(*lead, n)
        if stacked:
            y = y[..., n0:n1]
        return y.to(x.dtype if x.dtype.is_floating_point else torch.float32)

    def reference(self, x: torch.Tensor, quantized: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """This consumer's output by the fq reference path (eq. integer on the reference codes),
        whatever the backend; caches nothing (the unpacked weight codes are dropped after use).
        ``quantized``: the site's reference ``(codes, delta)`` for x when the caller has them."""
        codes, delta = self.prologue.reference(x) if quantized is None else quantized
        y = _integer_gemm(self, codes, delta, False, x.dtype, lambda: self.codes(cache=False))
        out_dtype = x.dtype if x.dtype.is_floating_point else torch.float32
        return y.reshape(*x.shape[:-1], self.out_features).to(out_dtype)

    def dequantized_weight(self) -> torch.Tensor:
        return self.codes().to(torch.float32) * self.weight_scale.unsqueeze(1)

    def extra_repr(self) -> str:
        return f"{self.name}: in={self.in_features}, out={self.out_features}, W{self.bits}A{self.prologue.bits}"


def _stack_columns(widths: list[tuple[str, int]]) -> tuple[dict[str, tuple[int, int]], int]:
    """Each consumer's columns [n0, n1) of a stacked output, in order, and the stacked width."""
    columns, n0 = {}, 0
    for name, n in widths:
        columns[name] = (n0, n0 + n)
        n0 += n
    return columns, n0


def _rows_for_reader(owner: nn.Module, x: torch.Tensor, columns: tuple[int, int], all_rows, own_rows) -> torch.Tensor:
    """Eagerly, a consumer's ``columns`` of a stacked site's output for x: the first reader of a
    tensor computes its own rows (``own_rows()``); a second reader of the same tensor (identity
    and ``_version``) computes all rows once (``all_rows()``), kept in ``owner._cache`` for the
    rest. The cache holds x itself, so an identity match is never a recycled address."""
    c = owner._cache
    if c is not None and c[0] is x and c[1] == x._version:
        if c[2] is None:
            owner._cache = c = (x, x._version, all_rows())
        return c[2][..., columns[0]:columns[1]]
    owner._cache = (x, x._version, None)
    return own_rows()


def _register_stacked_weights(owner: nn.Module, consumers: list) -> None:
    """The consumers' weight rows, scales and biases stacked in order as ``owner``'s buffers
    (bias + 0 where a consumer has none: exact), with ``columns[name]`` = each consumer's
    [n0, n1), ``in_features`` and ``out_features``."""
    owner.in_features = consumers[0].in_features
    owner.columns, owner.out_features = _stack_columns([(c.name, c.out_features) for c in consumers])
    dev = consumers[0].weight_codes.device
    owner.register_buffer("weight_codes", torch.cat([c.weight_codes for c in consumers]))
    owner.register_buffer("weight_scale", torch.cat([c.weight_scale for c in consumers]))
    bias = None
    if any(c.bias is not None for c in consumers):
        bias = torch.cat([c.bias if c.bias is not None else torch.zeros(c.out_features, device=dev)
                          for c in consumers])
    owner.register_buffer("bias", bias)


class SiteGemm(_ModeFlagOnly, nn.Module):
    """Eq. (integer) for every consumer of one site in one GEMM: their weight rows stacked, so a
    q/k/v or gate/up site costs one prologue and one GEMM launch instead of one per consumer.
    Each output element is the same integer sum and the same rescale as the consumer's own GEMM,
    so the results are the same bits. Registered as ``prologue.gemm``; a consumer returns its
    columns ``columns[name]`` of the stacked output (a view). Eagerly the output is cached for
    the same codes tensor (the consumers of one call share it); inside ``torch.compile`` the
    consumers' identical calls are merged by :mod:`fq.compile_passes`."""

    def __init__(self, consumers: list["QuantLinear"]):
        super().__init__()
        first = consumers[0]
        for c in consumers:
            if c.bits != first.bits or c.in_features != first.in_features or c.prologue is not first.prologue:
                raise SiteError(f"consumers '{first.name}' and '{c.name}' cannot share one GEMM: "
                                "they need the same site prologue, width and bits")
        self.bits = first.bits
        _register_stacked_weights(self, consumers)
        self._cache: tuple | None = None
        self._unpacked: torch.Tensor | None = None
        self._op_checked = False

    def forward(self, codes: torch.Tensor, delta: torch.Tensor, use_kernel: bool, out_dtype: torch.dtype) -> torch.Tensor:
        compiling = torch.compiler.is_compiling()
        if (not compiling and self._cache is not None and self._cache[0] is codes
                and self._cache[1] == codes._version and self._cache[2] == (use_kernel, out_dtype)):
            return self._cache[3]
        y = _integer_gemm(self, codes, delta, use_kernel, out_dtype, self._codes)
        y = y.reshape(*codes.shape[:-1], self.out_features)
        if not compiling:
            self._cache = (codes, codes._version, (use_kernel, out_dtype), y)
        return y

    def _codes(self) -> torch.Tensor:
        """The stacked weight codes unpacked to int8 (cached: the reference path)."""
        if self._unpacked is None or self._unpacked.device != self.weight_codes.device:
            self._unpacked = unpack_int4(self.weight_codes) if self.bits == 4 else self.weight_codes
        return self._unpacked

    def extra_repr(self) -> str:
        return f"bits={self.bits}, in={self.in_features}, columns={self.columns}"


def _weight_only_reference(x: torch.Tensor, packed: torch.Tensor, scale: torch.Tensor,
                           bias: torch.Tensor | None, bits: int) -> torch.Tensor:
    """y = x (s_j qW_j)^T + b (eq. integer's weight-only form) in float32, float64 for float64 x."""
    codes = unpack_int4(packed) if bits == 4 else packed
    wd = torch.float64 if x.dtype == torch.float64 else torch.float32
    w = codes.to(wd) * scale.to(wd).unsqueeze(1)
    y = x.to(wd) @ w.T
    if bias is not None:
        y = y + bias.to(wd)
    return y.to(x.dtype)


def _weight_only_kernel(owner: nn.Module, x: torch.Tensor, k: int | None = None, n: int | None = None) -> torch.Tensor:
    """The same by the fq W4A16 kernel on ``owner``'s packed INT4 buffers (one launch); ``k``,
    ``n``: its widths where the caller has them (a launch plan), else read from ``owner``."""
    from . import kernels
    k = owner.in_features if k is None else k
    n = owner.out_features if n is None else n
    return kernels.w4a16_linear(x.reshape(-1, k), owner.weight_codes, owner.weight_scale,
                                owner.bias).reshape(*x.shape[:-1], n).to(x.dtype)


class WeightOnlyLinear(_ModeFlagOnly, _StackedRows, nn.Module):
    """W4A16: float activations, y = x (s_j qW_j)^T + b (GR00T and pi0.5 AdaLN/adaRMS modulation).

    ``site``: the name of the site this consumer belongs to (its consumers all read one input
    tensor); :func:`fuse_site_gemms` stacks the consumers of one site into a
    :class:`SiteWeightOnly`. It is not part of the checkpoint (the loader passes the site name
    its layout already records)."""

    backend = _plan_field("backend", "'auto', 'reference' or 'kernel' (:data:`BACKENDS`).", BACKENDS)

    def __init__(self, name: str, codes: torch.Tensor, scales: torch.Tensor, bias: torch.Tensor | None,
                 bits: int = 4, backend: str = "auto", compute_dtype: torch.dtype = torch.float32,
                 site: str | None = None):
        super().__init__()
        qmax(bits, name)
        self._launch_plan: tuple | None = None
        self.register_buffer("weight", torch.empty(0, dtype=compute_dtype), persistent=False)
        self.name = name
        self.site = site
        self.bits = bits
        self.backend = backend
        self._op_checked = False
        self._register_weights(codes, scales, bias, bits)
        self.stacked: SiteWeightOnly | None = None

    @property
    def stacked_gemv(self) -> "SiteWeightOnly | None":
        """The site's stacked weight-only module this consumer reads its columns from, or None."""
        stack = self._modules.get("stacked")
        return stack if stack is not None and self.columns is not None else None

    _stack = stacked_gemv

    def _fields_changed(self) -> None:
        self._launch_plan = None

    def _use_kernel(self, x: torch.Tensor) -> bool:
        use = self.backend != "reference" and (x.is_cuda or self.backend == "kernel") and self.bits == 4
        if use and not self._op_checked:
            from . import kernels
            kernels.require("w4a16_linear")
            self._op_checked = True
        return use

    def _make_launch_plan(self, x: torch.Tensor, use_kernel: bool) -> tuple | None:
        """As :meth:`QuantLinear._make_launch_plan`: the kernel path's constants in one tuple."""
        if not use_kernel:
            return None
        stack = self.stacked_gemv
        owner = stack if stack is not None else self
        n0, n1 = self.columns if stack is not None else (0, self.out_features)
        return (x.device.type, int(owner.in_features), int(owner.out_features), int(n0), int(n1), stack is not None)

    def _planned_forward(self, x: torch.Tensor, plan: tuple) -> torch.Tensor:
        """The kernel path of :meth:`forward` from its launch plan (inside torch.compile)."""
        _, k, n, n0, n1, stacked = plan
        if x.shape[-1] != k:
            raise SiteError(f"consumer '{self.name}': input has {x.shape[-1]} channels, expected {k}")
        y = _weight_only_kernel(self._modules["stacked"] if stacked else self, x, k, n)
        return y[..., n0:n1] if stacked else y

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.compiler.is_compiling():
            plan = self._launch_plan
            if plan is not None and plan[0] == x.device.type:
                return self._planned_forward(x, plan)
        use_kernel = self._use_kernel(x)
        if not torch.compiler.is_compiling():
            self._launch_plan = self._make_launch_plan(x, use_kernel)
        stack = self.stacked_gemv
        if stack is not None:
            return stack(x, use_kernel, self.columns)
        if use_kernel:
            return _weight_only_kernel(self, x)
        return _weight_only_reference(x, self.weight_codes, self.weight_scale, self.bias, self.bits)

    def extra_repr(self) -> str:
        return f"{self.name}: in={self.in_features}, out={self.out_features}, W{self.bits}A16, site={self.site}"


class _Rows:
    """Rows [n0, n1) of a :class:`SiteWeightOnly`'s buffers, shaped like a consumer (views)."""

    def __init__(self, stack: "SiteWeightOnly", n0: int, n1: int):
        self.in_features, self.out_features = stack.in_features, n1 - n0
        self.weight_codes, self.weight_scale = stack.weight_codes[n0:n1], stack.weight_scale[n0:n1]
        self.bias = stack.bias[n0:n1] if stack.with_bias[(n0, n1)] else None


class SiteWeightOnly(_ModeFlagOnly, nn.Module):
    """y = x (s_j qW_j)^T + b (eq. integer's weight-only form) for every weight-only consumer of
    one site at once: their weight rows, scales and biases stacked (zeros where a consumer has no
    bias: exact), so the modulation linears that read one conditioning tensor per denoising step
    (pi0.5's 37 adaRMS ``dense``, GR00T's DiT ``norm1.linear`` and ``proj_out_1``) cost one W4A16
    launch per step instead of one per consumer. Registered as ``stacked`` on each consumer,
    which calls it with its input and its ``columns`` and returns their part of the output.

    Kernel path, inside ``torch.compile`` (the deployment path): one launch over all rows per
    consumer call, and :mod:`fq.compile_passes` merges the consumers' identical calls (and
    GR00T's identical ``silu`` calls before them) into one. Eagerly: the first consumer to read
    a tensor computes its own rows; a second reader of the same tensor (identity and
    ``_version``: pi0.5's ``cond``) computes all rows once and the rest read them from the cache;
    a tensor with one reader (GR00T recomputes ``silu(temb)`` in every block) costs what the
    unfused consumer costs.

    Reference path: the consumer's own rows alone, exactly what the unfused consumer computes. A
    float GEMM's rounding on the CPU depends on its width and operand alignment (a float64 one of
    17 columns differs from the same columns of a wider one), and the reference must keep the
    unfused model's bits; computing all rows for each consumer would also only repeat work where
    the input tensors differ."""

    def __init__(self, consumers: list[WeightOnlyLinear]):
        super().__init__()
        first = consumers[0]
        for c in consumers:
            if (c.bits, c.in_features, c.site, c.weight_codes.device) != (
                    first.bits, first.in_features, first.site, first.weight_codes.device):
                raise SiteError(f"weight-only consumers '{first.name}' and '{c.name}' cannot share one GEMV: "
                                f"they need the same site, width, bits and device (site {first.site!r} vs "
                                f"{c.site!r}, in {first.in_features} vs {c.in_features}, "
                                f"W{first.bits} vs W{c.bits})")
        self.site = first.site
        self.bits = first.bits
        _register_stacked_weights(self, consumers)
        # by columns: which consumers have a bias
        self.with_bias: dict[tuple[int, int], bool] = {self.columns[c.name]: c.bias is not None for c in consumers}
        self._cache: tuple | None = None

    def _apply(self, fn, recurse=True):
        self._cache = None  # computed from the buffers before the move or cast
        return super()._apply(fn, recurse)

    def forward(self, x: torch.Tensor, use_kernel: bool, columns: tuple[int, int]) -> torch.Tensor:
        """Columns ``columns`` = (n0, n1) of y [..., out_features] for x [..., in_features];
        ``use_kernel`` is the consumer's choice of path."""
        if x.shape[-1] != self.in_features:
            raise SiteError(f"site '{self.site}': input has {x.shape[-1]} channels, expected {self.in_features}")
        n0, n1 = columns
        if not use_kernel:
            return _weight_only_reference(x, self.weight_codes[n0:n1], self.weight_scale[n0:n1],
                                          self.bias[n0:n1] if self.with_bias[columns] else None, self.bits)
        if torch.compiler.is_compiling():  # the merge pass makes the consumers' calls one
            return _weight_only_kernel(self, x)[..., n0:n1]
        # a first reader computes its own rows only (GR00T recomputes silu(temb) in every block,
        # so eagerly each tensor has one reader and the stack would repeat the work)
        return _rows_for_reader(self, x, columns, lambda: _weight_only_kernel(self, x),
                                lambda: _weight_only_kernel(_Rows(self, n0, n1), x))

    def extra_repr(self) -> str:
        return f"site={self.site}, bits={self.bits}, in={self.in_features}, columns={self.columns}"


def fuse_site_gemms(model: nn.Module) -> int:
    """Give every site with two or more :class:`QuantLinear` consumers one :class:`SiteGemm`
    (deployment: the q/k/v and gate/up GEMMs become one launch each), and every weight-only site
    with two or more :class:`WeightOnlyLinear` consumers one :class:`SiteWeightOnly` (the
    modulation GEMVs of one denoising step become one launch). The consumers' weight buffers
    become views of the stacked ones (no second copy), and stay views when the model is moved or
    cast afterwards (their ``_apply``). A site whose consumers differ in bits (or, weight-only,
    in width or device) is left unfused. Returns how many sites were fused; calling it again
    fuses nothing more. Fusion is a deployment step after quantizing or loading: checkpoints
    hold each consumer's own tensors either way (:mod:`fq.checkpoint`)."""
    groups: dict[int, list[QuantLinear]] = {}
    weight_only: dict[str, list[WeightOnlyLinear]] = {}
    for m in model.modules():
        if isinstance(m, QuantLinear) and "gemm" not in m.prologue._modules:
            groups.setdefault(id(m.prologue), []).append(m)
        elif isinstance(m, WeightOnlyLinear) and m.site is not None and m.stacked_gemv is None:
            weight_only.setdefault(m.site, []).append(m)
    fused = 0
    for consumers in groups.values():
        if len(consumers) < 2 or len({c.bits for c in consumers}) > 1:
            continue
        gemm = SiteGemm(consumers)
        consumers[0].prologue.gemm = gemm
        for c in consumers:
            c.columns = gemm.columns[c.name]
            c.view_stacked()
        consumers[0].prologue.clear_cache()
        fused += 1
    for consumers in weight_only.values():
        if len(consumers) < 2 or len({(c.bits, c.in_features, c.weight_codes.device) for c in consumers}) > 1:
            continue
        stack = SiteWeightOnly(consumers)
        for c in consumers:
            c.stacked = stack
            c.columns = stack.columns[c.name]
            c.view_stacked()
        fused += 1
    return fused


class FloatSiteStack(_ModeFlagOnly, nn.Module):
    """The float engine's counterpart of :class:`SiteWeightOnly`, for a float control that gets
    the same deployment layout as the fq arms: the ``nn.Linear`` consumers of one weight-only
    site (the modulation linears that read one conditioning tensor) as one stacked float GEMM,
    their weights and biases concatenated (zeros where a consumer has no bias). Each consumer
    becomes a :class:`StackedFloatLinear` that returns its columns. Inside ``torch.compile`` every
    consumer calls the whole GEMM and :mod:`fq.compile_passes` merges the identical calls;
    eagerly a second reader of the same tensor computes all rows once for the rest (as
    :class:`SiteWeightOnly` does). A wider GEMM may round differently from the consumers' own
    (cuBLAS picks by shape): a timing control, not the reference."""

    def __init__(self, site: str, names: list[str], linears: list[nn.Linear]):
        super().__init__()
        first = linears[0]
        for name, lin in zip(names, linears):
            if (lin.in_features, lin.weight.dtype, lin.weight.device) != (
                    first.in_features, first.weight.dtype, first.weight.device):
                raise SiteError(f"site '{site}': consumer '{name}' cannot share one float GEMM with '{names[0]}' "
                                f"(in {lin.in_features} vs {first.in_features}, {lin.weight.dtype} vs "
                                f"{first.weight.dtype}, {lin.weight.device} vs {first.weight.device})")
        self.site, self.in_features = site, first.in_features
        self.columns, self.out_features = _stack_columns([(n, lin.out_features) for n, lin in zip(names, linears)])
        with torch.no_grad():
            self.weight = nn.Parameter(torch.cat([lin.weight for lin in linears]), requires_grad=False)
            bias = None
            if any(lin.bias is not None for lin in linears):
                bias = nn.Parameter(torch.cat([lin.bias if lin.bias is not None else
                                               lin.weight.new_zeros(lin.out_features) for lin in linears]),
                                    requires_grad=False)
            self.bias = bias
        self._cache: tuple | None = None

    def _apply(self, fn, recurse=True):
        self._cache = None
        return super()._apply(fn, recurse)

    def forward(self, x: torch.Tensor, columns: tuple[int, int]) -> torch.Tensor:
        n0, n1 = columns
        if torch.compiler.is_compiling():
            return F.linear(x, self.weight, self.bias)[..., n0:n1]
        own_bias = None if self.bias is None else self.bias[n0:n1]
        return _rows_for_reader(self, x, columns, lambda: F.linear(x, self.weight, self.bias),
                                lambda: F.linear(x, self.weight[n0:n1], own_bias))

    def extra_repr(self) -> str:
        return f"site={self.site}, in={self.in_features}, out={self.out_features}, consumers={len(self.columns)}"


class StackedFloatLinear(_ModeFlagOnly, nn.Module):
    """A float consumer's columns of its site's :class:`FloatSiteStack` (in place of its
    ``nn.Linear``, same in/out features)."""

    def __init__(self, stacked: FloatSiteStack, name: str):
        super().__init__()
        self.stacked, self.name, self.columns = stacked, name, stacked.columns[name]
        self.in_features, self.out_features = stacked.in_features, self.columns[1] - self.columns[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stacked(x, self.columns)


def stack_float_sites(model: nn.Module, sites: dict[str, list[str]]) -> int:
    """Replace the ``nn.Linear`` consumers of each site in ``sites`` ({site: consumer module
    paths}) by columns of one :class:`FloatSiteStack` (a float control laid out as the fq arms
    deploy their weight-only sites, :func:`fuse_site_gemms`); installs the merge pass, which the
    fq arms' compiled graphs get too (it merges any identical pure calls, not only fq's). Sites
    with fewer than two consumers are left alone; returns how many were stacked."""
    _install_compile_pass()
    stacked = 0
    for site, paths in sites.items():
        linears = [model.get_submodule(p) for p in paths]
        bad = [(p, m) for p, m in zip(paths, linears) if type(m) is not nn.Linear]
        if bad:
            raise SiteError(f"site '{site}': consumer '{bad[0][0]}' is {type(bad[0][1]).__name__}, "
                            f"not an nn.Linear (stack the float model before quantizing)")
        if len(paths) < 2:
            continue
        stack = FloatSiteStack(site, paths, linears)
        for p in paths:
            parent, _, leaf = p.rpartition(".")
            setattr(model.get_submodule(parent) if parent else model, leaf, StackedFloatLinear(stack, p))
        stacked += 1
    return stacked


class FoldedLinear(nn.Module):
    """The unrounded transformed projection W~ (T x) + b (Prop. 1 checks on whole models)."""

    def __init__(self, name: str, weight: torch.Tensor, bias: torch.Tensor | None, transform: Transform):
        super().__init__()
        self.name = name
        self.transform = transform
        self.register_buffer("weight", weight.detach().clone())
        self.register_buffer("bias", None if bias is None else bias.detach().clone())
        self.out_features, self.in_features = weight.shape

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.transform.apply(x).to(self.weight.dtype)
        return nn.functional.linear(z, self.weight, None if self.bias is None else self.bias.to(self.weight.dtype)).to(x.dtype)


def set_backend(model: nn.Module, backend: str) -> int:
    """Switch every quantized module of ``model`` to ``backend``; returns how many were switched.
    Every cache derived for the previous backend goes with it: the prologues' codes and the
    unpacked int8 weight codes the reference path keeps (twice the INT4 weight bytes)."""
    if backend not in BACKENDS:
        raise SiteError(f"backend must be one of {BACKENDS}, got {backend!r}")
    n = 0
    for m in model.modules():
        if isinstance(m, (QuantLinear, SiteGemm)):
            m._unpacked = None
        if isinstance(m, SiteWeightOnly):
            m._cache = None
        if isinstance(m, (SitePrologue, WeightOnlyLinear)):
            m.backend = backend  # drops the launch plans and cached codes made for the old one
            n += 1
    return n


def kernel_reference_agreement(model: nn.Module, run, rel_tol: float = 2.0 ** -8,
                               min_code_agreement: float = 0.9999) -> dict:
    """Run ``run()`` once and check, at every :class:`QuantLinear` it calls, that the output
    equals this consumer's reference path (:meth:`QuantLinear.reference`) on the same input:
    activation codes identical (share ``code_agreement``) and outputs within ``rel_tol`` in
    relative L2 (default one bf16 unit in the last place: both sides round once to the output
    dtype). Checking each site on its own input keeps the chaotic growth of 4-bit rounding
    flips through many layers out of the verdict."""
    stats = {"consumers": 0, "calls": 0, "codes": 0, "codes_equal": 0, "worst_rel_l2": 0.0, "worst_consumer": None}
    hooks = []

    def check(mod: QuantLinear, args, out):
        x = args[0]
        with torch.no_grad():
            ck, _ = mod.prologue(x)  # the codes this call used (the prologue's cache)
            cr, dr = mod.prologue.reference(x)
            ref = mod.reference(x, (cr, dr))
            rel = float((out.float() - ref.float()).norm() / ref.float().norm().clamp_min(1e-30))
        stats["calls"] += 1
        stats["codes"] += ck.numel()
        stats["codes_equal"] += int((ck.to(torch.int16) == cr.to(torch.int16)).sum())
        if rel >= stats["worst_rel_l2"]:
            stats["worst_rel_l2"], stats["worst_consumer"] = rel, mod.name

    seen = set()
    for m in model.modules():
        if isinstance(m, QuantLinear):
            hooks.append(m.register_forward_hook(check))
            seen.add(m.name)
    try:
        run()
    finally:
        for h in hooks:
            h.remove()
    stats["consumers"] = len(seen)
    stats["code_agreement"] = stats["codes_equal"] / max(stats["codes"], 1)
    stats["rel_tol"] = rel_tol
    stats["pass"] = bool(stats["calls"] > 0 and stats["worst_rel_l2"] <= rel_tol
                         and stats["code_agreement"] >= min_code_agreement)
    return stats
