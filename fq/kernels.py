"""Native CUDA kernels of the kit, exposed as torch custom ops in the ``fq`` namespace.

Build them once with ``kernels/build.sh`` (see docs/kernels.md); this module finds
``kernels/build/libfq_kernels.so`` (or the file named by ``FQ_KERNELS_LIB``), loads it and
registers fake (meta) implementations so the ops work under ``torch.compile`` and CUDA-graph
capture. The numerical contract is docs/numerics.md: integer codes are bit-identical to
:func:`fq.quant.site_prologue`; float32 outputs of the integer GEMMs equal
:func:`fq.integer.integer_linear` (same rescale order), other output dtypes are one rounding of it.

Ops (``torch.ops.fq.*``):

- ``prologue(x [M,K] bf16/fp16/fp32, inv_scale [K]?, beta, bits, clip_ratio) -> (codes int8 [M,K], delta f32 [M])``
  (``beta=0``: no rotation)
- ``w4a4_linear(codes, delta, w_packed uint8 [N,K/2], w_scale f32 [N], bias f32 [N]?, out_dtype=bf16) -> [M,N]``
- ``w8a8_linear(codes, delta, w int8 [N,K], w_scale, bias?, out_dtype=bf16) -> [M,N]``
- ``w4a16_linear(x bf16/fp16 [M,K], w_packed, w_scale, bias?) -> [M,N]`` like x
- ``quant_linear(x, inv_scale?, beta, bits, clip_ratio, w, w_scale, bias?, out_dtype=bf16, fuse=0) -> [M,N]``:
  a site's prologue then its one GEMM: the two launches, or with ``fuse=1`` one launch where the
  register-A kernel's fused form holds the configuration ``w4a4_linear`` would run (bf16 x, 1-64
  tokens; ``quant_linear_fuses`` says where). The same bits either way; the fused form is measured
  slower (docs/kernels.md), so it is not the default
- ``linear_cfg`` / ``w4a16_cfg``: the same GEMMs with an explicit kernel choice (tests, benchmark)
- ``set_tuning(device, rows)``: the measured dispatch table (below)

Dispatch. ``w4a4_linear``/``w8a8_linear`` pick their kernel configuration by heuristics tuned on
the H100 sweeps, except where a *measured dispatch table* names the configuration for the exact
(device, bits, M, K, N): one JSON file per device in ``fq/kernel_tuning/`` (written by
``python -m fq.bench kernels --sweep --tune-out FILE``), installed when the extension loads
(``FQ_KERNEL_TUNING``: other files, separated by ``os.pathsep``, or ``off``). Every
configuration computes the same integer sums and the same epilogue, so the table changes the
speed only, never a bit of the output. Entries of bits 16 choose the W4A16 GEMV's configuration
(``w4a16_linear``: nt, wr, split, lean); its float32 accumulation is summed in the order of the
configuration's K slices and splits, so there an entry may move an output by float32 rounding of
the sum (as the heuristic's device-dependent split already does), within the bf16 tolerance
the GPU tests hold every configuration to.

Weights are read in the documented checkpoint layout (``fq.quant.pack_int4``); there is no
re-ordered copy, so :func:`prepare_weight` only moves a tensor to the device, contiguous.
A site with several consumers (q/k/v, gate/up) calls :func:`prologue` once and passes the same
codes to every consumer's GEMM (:class:`fq.qlinear.SitePrologue` caches them).
"""
from __future__ import annotations

import json
import os
import re
import threading
from pathlib import Path

import torch

from .errors import KernelTuningError, KernelUnavailableError

OPS = ("prologue", "w4a4_linear", "w8a8_linear", "w4a16_linear", "linear_cfg", "w4a16_cfg", "quant_linear")
REPO = Path(__file__).resolve().parents[1]
TUNING_DIR = Path(__file__).resolve().with_name("kernel_tuning")
BUILD_HINT = "build them with `kernels/build.sh` (docs/kernels.md), or point FQ_KERNELS_LIB at a built libfq_kernels.so"

_lock = threading.Lock()
_state: dict = {"loaded": False, "error": None, "path": None, "archs": None, "tuning_ok": False}


def library_path() -> Path:
    env = os.environ.get("FQ_KERNELS_LIB")
    return Path(env) if env else REPO / "kernels" / "build" / "libfq_kernels.so"


def _built_archs(path: Path) -> list[str] | None:
    info = path.parent / "BUILD_INFO.json"
    try:
        return [a for a in json.loads(info.read_text())["archs"].split(",") if a]
    except (OSError, ValueError, KeyError):
        return None


def _register_fakes() -> None:
    def out_2d(a: torch.Tensor, n: int, dtype) -> torch.Tensor:
        return a.new_empty((a.shape[0], n), dtype=dtype)

    @torch.library.register_fake("fq::prologue")
    def _prologue(x, inv_scale, beta, bits, clip_ratio):
        return x.new_empty(x.shape, dtype=torch.int8), x.new_empty(x.shape[:1], dtype=torch.float32)

    @torch.library.register_fake("fq::w4a4_linear")
    def _w4a4(codes, delta, w_packed, w_scale, bias, out_dtype=None):
        return out_2d(codes, w_packed.shape[0], out_dtype or torch.bfloat16)

    @torch.library.register_fake("fq::w8a8_linear")
    def _w8a8(codes, delta, w, w_scale, bias, out_dtype=None):
        return out_2d(codes, w.shape[0], out_dtype or torch.bfloat16)

    @torch.library.register_fake("fq::linear_cfg")
    def _cfg(codes, delta, w, w_scale, bias, wbits, kind, p0, p1, p2, out_dtype=None, p3=0):
        return out_2d(codes, w.shape[0], out_dtype or torch.bfloat16)

    @torch.library.register_fake("fq::quant_linear")
    def _quant_linear(x, inv_scale, beta, bits, clip_ratio, w, w_scale, bias, out_dtype=None, fuse=0):
        return out_2d(x, w.shape[0], out_dtype or torch.bfloat16)

    @torch.library.register_fake("fq::w4a16_linear")
    def _w4a16(x, w_packed, w_scale, bias):
        return out_2d(x, w_packed.shape[0], x.dtype)

    @torch.library.register_fake("fq::w4a16_cfg")
    def _w4a16_cfg(x, w_packed, w_scale, bias, nt, split, wr=0, lean=0):
        return out_2d(x, w_packed.shape[0], x.dtype)


def load() -> Path:
    """Load the extension (once) and install the dispatch tables of :func:`tuning_files`. Raises
    KernelUnavailableError naming the fix when the extension is missing, and KernelTuningError on
    every call while a table cannot be installed (it is re-read each time: fix the file, or set
    ``FQ_KERNEL_TUNING=off``); a bad table never lets the kernels run without it unnoticed."""
    path = _load_library()
    if not _state["tuning_ok"]:
        install_tuning()
    return path


def _load_library() -> Path:
    with _lock:
        if _state["loaded"]:
            return _state["path"]
        if _state["error"] is not None:
            raise KernelUnavailableError(_state["error"])
        path = library_path()
        if not path.is_file():
            _state["error"] = f"fq CUDA kernels are not built ({path} does not exist): {BUILD_HINT}"
            raise KernelUnavailableError(_state["error"])
        try:
            torch.ops.load_library(str(path))
            _register_fakes()
        except Exception as ex:  # a stale build, an ABI mismatch, a missing libcudart, ...
            _state["error"] = f"fq CUDA kernels at {path} failed to load ({ex}); rebuild: {BUILD_HINT}"
            raise KernelUnavailableError(_state["error"]) from ex
        _state.update(loaded=True, path=path, archs=_built_archs(path))
    return path


# ---- The measured dispatch table ------------------------------------------------------------------
_TUNING_FIELDS = ("bits", "M", "K", "N", "kind", "p")


# The units a GPU session's smoke run tries one process each (kernels/tools/device_session.sh)
# and leaves out of the tests and sweeps when they fault: the linear_cfg kinds, and "10w3", kind 10
# with three consumer warpgroups (newer than kind 10's other tiles, which a fault of its own must
# not take out with it).
KIND_UNITS = tuple(str(k) for k in range(1, 12)) + ("10w3",)


def parse_kind_units(text: str, where: str = "kinds") -> frozenset[str]:
    """The kernel units of a comma-separated list such as ``"8,10w3"`` (:data:`KIND_UNITS`);
    ValueError naming ``where`` and the token on anything else."""
    units = frozenset(t.strip() for t in text.split(",") if t.strip())
    bad = sorted(units - set(KIND_UNITS))
    if bad:
        raise ValueError(f"{where}: unknown kernel kind {bad[0]!r} (known: {', '.join(KIND_UNITS)})")
    return units


def kind_unit(kind: int, wgn: int = 0) -> str:
    """The unit a linear_cfg configuration belongs to: its kind, or "10w3" for kind 10's
    three-consumer tiles (``wgn``, its p1)."""
    return "10w3" if kind == 10 and wgn == 3 else str(kind)


def left_out(skip, kind: int, wgn: int = 0) -> bool:
    """Whether a configuration of ``kind`` (kind 10: with ``wgn`` consumer warpgroups) is among the
    units in ``skip`` (strings or ints): a skipped kind takes all its tiles, "10w3" only those."""
    names = {str(u) for u in skip}
    return str(kind) in names or kind_unit(kind, wgn) in names


def tuning_files() -> list[Path]:
    """The dispatch-table files :func:`load` installs: ``FQ_KERNEL_TUNING`` (paths separated by
    ``os.pathsep``; ``off`` for none) or every ``fq/kernel_tuning/*.json``."""
    env = os.environ.get("FQ_KERNEL_TUNING")
    if env is None:
        return sorted(TUNING_DIR.glob("*.json"))
    if env.strip().lower() in ("", "0", "off", "none"):
        return []
    return [Path(p) for p in env.split(os.pathsep) if p.strip()]


def read_tuning(path: Path | str) -> tuple[str, list[tuple[int, ...]]]:
    """(device name, rows) of one dispatch-table file; each row is (bits, M, K, N, kind, p0, p1,
    p2, p3) with p3 the wgmma split (0: none); bits 16 (W4A16) rows are (16, M, K, N, 1 or 9,
    nt, wr, split, 0). Raises KernelTuningError naming the file and the
    entry at fault."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as ex:
        raise KernelTuningError(f"{path}: cannot read the kernel dispatch table ({ex})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("device"), str) or not isinstance(doc.get("configs"), list):
        raise KernelTuningError(f"{path}: a dispatch table is an object with 'device' (a string) and 'configs' (a list)")
    rows = []
    for i, e in enumerate(doc["configs"]):
        where = f"{path}: configs[{i}]"
        if not isinstance(e, dict) or any(f not in e for f in _TUNING_FIELDS):
            raise KernelTuningError(f"{where}: needs the fields {', '.join(_TUNING_FIELDS)}")
        p, split = e["p"], e.get("split", 0)
        ints = [e[f] for f in _TUNING_FIELDS[:5]] + (p if isinstance(p, list) else [None]) + [split]
        if len(ints) != 9 or not all(isinstance(v, int) and not isinstance(v, bool) for v in ints):
            raise KernelTuningError(f"{where}: bits, M, K, N, kind and split are integers, p a list of 3 integers")
        if ints[0] not in (4, 8, 16):
            raise KernelTuningError(f"{where}: bits must be 4, 8 or 16 (W4A16), got {ints[0]}")
        if ints[0] == 16 and ints[4] not in (1, 9):
            raise KernelTuningError(f"{where}: a W4A16 entry (bits 16) takes kind 1 or 9 (lean), got {ints[4]}")
        if min(ints[1:4]) <= 0:
            raise KernelTuningError(f"{where}: M, K and N must be positive")
        if not 1 <= ints[4] <= 11:
            raise KernelTuningError(f"{where}: unknown kernel kind {ints[4]} (linear_cfg kinds are 1-11)")
        if ints[4] in (10, 11) and ints[0] != 4:
            raise KernelTuningError(f"{where}: kind {ints[4]} (register-A wgmma) takes INT4 weights only (bits 4), "
                                    f"got bits {ints[0]}")
        if ints[4] == 11 and ints[8] > 1:
            raise KernelTuningError(f"{where}: kind 11 (the persistent register-A wgmma) takes no split, "
                                    f"got split {ints[8]}")
        if ints[8] and (ints[0] == 16 or ints[4] not in (3, 4, 7, 10, 11)):
            raise KernelTuningError(f"{where}: 'split' is the wgmma kinds' (3, 4, 7, 10, 11); the small-M kernel's "
                                    f"split is p[2] (got split {ints[8]} with kind {ints[4]})")
        rows.append(tuple(ints))
    return doc["device"], rows


def tuning_gains(path: Path | str) -> list[dict]:
    """What one dispatch-table file buys, entry by entry: its device, bits (16: W4A16), M, K, N,
    shape label, kind, and the measured times of the entry and of the automatic choice in the same
    sweep (``us``, ``auto_us``; None where the file has none), with ``speedup`` = auto_us / us.
    The file is checked by :func:`read_tuning` first (its errors name the file and the entry)."""
    device, rows = read_tuning(path)
    out = []
    for e, r in zip(json.loads(Path(path).read_text())["configs"], rows):
        us, auto = e.get("us"), e.get("auto_us")
        timed = all(isinstance(v, (int, float)) and v > 0 for v in (us, auto))
        out.append({"device": device, "bits": r[0], "M": r[1], "K": r[2], "N": r[3], "kind": r[4],
                    "shape": e.get("shape") or f"{r[2]}x{r[3]}", "us": us, "auto_us": auto,
                    "speedup": auto / us if timed else None})
    return out


def install_tuning(files: list[Path] | None = None) -> dict[str, int]:
    """Install the dispatch tables of ``files`` (default :func:`tuning_files`) into the loaded
    extension, replacing what it held for their devices; ``files=[]`` clears every device's
    table. Returns the number of entries per device name."""
    _load_library()
    files = tuning_files() if files is None else files
    per_device: dict[str, list[tuple[int, ...]]] = {}
    where: dict[str, list[str]] = {}  # per device row: the file and entry it came from
    for f in files:
        dev, rows = read_tuning(f)
        per_device.setdefault(dev, []).extend(rows)
        where.setdefault(dev, []).extend(f"{f}: configs[{i}]" for i in range(len(rows)))
    for dev, rows in per_device.items():  # one entry per shape: two would leave the choice to file order
        first: dict[tuple[int, ...], int] = {}
        for i, r in enumerate(rows):
            j = first.setdefault(r[:4], i)
            if j != i:
                raise KernelTuningError(f"{where[dev][i]}: a second entry for device {dev!r}, bits {r[0]}, M {r[1]}, "
                                        f"K {r[2]}, N {r[3]} (the first is {where[dev][j]})")
    if not hasattr(torch.ops.fq, "set_tuning"):
        if per_device:
            raise KernelUnavailableError(f"the fq kernels at {_state['path']} predate the dispatch table "
                                         f"({', '.join(map(str, files))}): {BUILD_HINT}")
        _state["tuning_ok"] = True
        return {}
    with _lock:
        installed, before = {}, dict(_state.get("tuned_rows", {}))
        for dev in sorted(set(before) | set(per_device)):
            rows = per_device.get(dev, [])
            try:
                n = int(torch.ops.fq.set_tuning(dev, [v for r in rows for v in r]))
            except RuntimeError as ex:  # the extension names the row; say which file and entry it is
                for done in installed:  # the devices replaced before this one get their tables back
                    torch.ops.fq.set_tuning(done, [v for r in before.get(done, []) for v in r])
                m = re.search(r"set_tuning: row (\d+)", str(ex))
                at = where[dev][int(m.group(1))] if m else ", ".join(map(str, files))
                raise KernelTuningError(f"{at}: {str(ex).splitlines()[0]}") from None
            installed[dev] = n
        _state["tuned"] = {dev: n for dev, n in installed.items() if per_device.get(dev)}
        _state["tuned_rows"] = {dev: rows for dev, rows in per_device.items() if rows}
        # named relative to the checkout (results must not carry this machine's paths)
        _state["tuning_files"] = [str(Path(f).resolve().relative_to(REPO)) if Path(f).resolve().is_relative_to(REPO)
                                  else Path(f).name for f in files]
        _state["tuning_ok"] = True
    return dict(_state["tuned"])


def tuning_state() -> dict:
    """The installed dispatch table: entries per device name and the files they came from; with
    CUDA, also the current device's name and how many entries it gets (0: a table made on another
    model does not apply here, and the heuristics decide every shape)."""
    st = {"entries": dict(_state.get("tuned", {})), "files": list(_state.get("tuning_files", []))}
    if torch.cuda.is_available():
        name = torch.cuda.get_device_name()
        st.update(device=name, entries_for_device=st["entries"].get(name, 0))
    return st


def _arch_ok(device: torch.device | int | None = None) -> tuple[bool, str]:
    major, minor = torch.cuda.get_device_capability(device)
    cc = major * 10 + minor
    archs = _state["archs"]
    if archs is None:
        return True, ""
    built = sorted(int(a[3:]) for a in archs)
    # A cubin runs on devices of its major version with an equal or higher minor version.
    ok = any(b // 10 == cc // 10 and b <= cc for b in built)
    return ok, f"the kernels were built for {','.join(archs)} but the device is sm_{cc}: rebuild with `kernels/build.sh --arch sm_{cc}`"


def available(device: torch.device | int | None = None) -> bool:
    """True when CUDA is present, the extension loads, and it holds code for the device."""
    if not torch.cuda.is_available():
        return False
    try:
        load()
    except KernelUnavailableError:
        return False
    return _arch_ok(device)[0]


_checked: set = set()


def require(op_name: str, device: torch.device | int | None = None) -> None:
    """Raise KernelUnavailableError naming ``op_name`` and how to build it unless it can run.
    A successful check is remembered per (op, device), so calling it per forward is cheap."""
    key = (op_name, str(device))
    if key in _checked:
        return
    if op_name not in OPS:
        raise KernelUnavailableError(f"fq kernel '{op_name}' does not exist (known: {', '.join(OPS)})")
    if not torch.cuda.is_available():
        raise KernelUnavailableError(f"fq kernel '{op_name}' needs a CUDA device; none is available "
                                     "(use the reference backend on CPU)")
    try:
        load()
    except KernelUnavailableError as ex:
        raise KernelUnavailableError(f"fq kernel '{op_name}' is unavailable: {ex}") from None
    ok, why = _arch_ok(device)
    if not ok:
        raise KernelUnavailableError(f"fq kernel '{op_name}' is unavailable: {why}")
    if not hasattr(torch.ops.fq, op_name):
        raise KernelUnavailableError(f"fq kernel '{op_name}' is missing from {_state['path']}: {BUILD_HINT}")
    _checked.add(key)


def _require_eager(op_name: str, device) -> None:
    # Inside torch.compile regions the Python-side probe is skipped (traceable, and it already
    # ran on the first eager call); a missing library then fails at the op itself.
    if not torch.compiler.is_compiling():
        require(op_name, device)


def build_info() -> str:
    load()
    return torch.ops.fq.build_info()


def prepare_weight(w: torch.Tensor, device: torch.device | str | None = None) -> torch.Tensor:
    """The weight tensor the kernels read: the documented checkpoint layout itself (packed INT4
    uint8 [N, K/2] or int8 [N, K]), contiguous on ``device``. No re-ordered copy is needed."""
    w = w if device is None else w.to(device)
    return w.contiguous()


# ---- Python entry points (flatten leading token dimensions) ---------------------------------------
def prologue(x: torch.Tensor, inv_scale: torch.Tensor | None, beta: int | None, bits: int,
             clip_ratio: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Codes int8 [..., K] and delta float32 [...] of the runtime prologue (eq. quant)."""
    _require_eager("prologue", x.device)
    if x.dtype not in (torch.bfloat16, torch.float16, torch.float32):
        raise KernelUnavailableError(f"fq kernel 'prologue' takes bf16/fp16/fp32 inputs, got {x.dtype}")
    lead, k = x.shape[:-1], x.shape[-1]
    codes, delta = torch.ops.fq.prologue(x.reshape(-1, k), inv_scale, int(beta or 0), int(bits), float(clip_ratio))
    return codes.reshape(*lead, k), delta.reshape(lead)


def _linear(op, codes, delta, w, w_scale, bias, out_dtype):
    lead, k = codes.shape[:-1], codes.shape[-1]
    y = op(codes.reshape(-1, k), delta.reshape(-1), w, w_scale, bias, out_dtype)
    return y.reshape(*lead, y.shape[-1])


def w4a4_linear(codes: torch.Tensor, delta: torch.Tensor, w_packed: torch.Tensor, w_scale: torch.Tensor,
                bias: torch.Tensor | None = None, out_dtype: torch.dtype | None = None) -> torch.Tensor:
    """eq. (integer) with packed INT4 weights; output bf16 unless ``out_dtype`` is given."""
    _require_eager("w4a4_linear", codes.device)
    return _linear(torch.ops.fq.w4a4_linear, codes, delta, w_packed, w_scale, bias, out_dtype)


def w8a8_linear(codes: torch.Tensor, delta: torch.Tensor, w: torch.Tensor, w_scale: torch.Tensor,
                bias: torch.Tensor | None = None, out_dtype: torch.dtype | None = None) -> torch.Tensor:
    """eq. (integer) with int8 weights; output bf16 unless ``out_dtype`` is given."""
    _require_eager("w8a8_linear", codes.device)
    return _linear(torch.ops.fq.w8a8_linear, codes, delta, w, w_scale, bias, out_dtype)


def w4a16_linear(x: torch.Tensor, w_packed: torch.Tensor, w_scale: torch.Tensor,
                 bias: torch.Tensor | None = None) -> torch.Tensor:
    """Weight-only INT4: y = x (s_j q_j)^T + b. bf16/fp16 run natively; fp32 inputs are rounded
    to bf16 first and the result is returned as fp32."""
    _require_eager("w4a16_linear", x.device)
    lead, k = x.shape[:-1], x.shape[-1]
    xin = x if x.dtype in (torch.bfloat16, torch.float16) else x.to(torch.bfloat16)
    y = torch.ops.fq.w4a16_linear(xin.reshape(-1, k), w_packed, w_scale, bias)
    return y.reshape(*lead, y.shape[-1]).to(x.dtype if x.dtype.is_floating_point else y.dtype)


def quant_linear(x: torch.Tensor, inv_scale: torch.Tensor | None, beta: int | None, bits: int,
                 w: torch.Tensor, w_scale: torch.Tensor, bias: torch.Tensor | None = None,
                 clip_ratio: float = 1.0, out_dtype: torch.dtype | None = None, fuse: int = 0) -> torch.Tensor:
    """A site with one GEMM: its prologue then the W{bits}A{bits} GEMM (eq. quant, eq. integer) by
    ``fq::quant_linear``: two launches (on sm_90 the GEMM starts streaming its weights while the
    prologue runs, by programmatic dependent launch). ``fuse=1``: one launch where the register-A
    kernel's fused form holds the shape (W4A4, bf16 x, 1-64 tokens; :func:`quant_linear_fuses`),
    its CTAs quantizing the rows and handing them over through global counters; measured slower
    than the two launches on an H100 and an H200 (docs/kernels.md), so it is opt-in. The same bits
    either way."""
    _require_eager("quant_linear", x.device)
    if x.dtype not in (torch.bfloat16, torch.float16, torch.float32):
        raise KernelUnavailableError(f"fq kernel 'quant_linear' takes bf16/fp16/fp32 inputs, got {x.dtype}")
    lead, k = x.shape[:-1], x.shape[-1]
    y = torch.ops.fq.quant_linear(x.reshape(-1, k), inv_scale, int(beta or 0), int(bits), float(clip_ratio),
                                  w, w_scale, bias, out_dtype, int(fuse))
    return y.reshape(*lead, y.shape[-1])


def quant_linear_fuses(device: torch.device | str, bits: int, m: int, k: int, n: int, fuse: int = 1) -> bool:
    """Whether :func:`quant_linear` with ``fuse`` runs (m, k, n) at ``bits`` as one launch on
    ``device`` (the dispatch table installed now included)."""
    require("quant_linear", device)
    like = torch.empty(0, device=device)
    return bool(torch.ops.fq.quant_linear_fuses(like, int(bits), int(m), int(k), int(n), int(fuse)))
