"""Benchmark of the native kernels: ``python -m fq.bench kernels [--out DIR] [--sweep] ...``.

Times, at the policies' GEMM shapes (the anchors' list) and M in {16, 32, 64, 256, 1024}:
W4A4 and W8A8 linears with their prologue (block FWHT beta=64, fold-before scale, per-token
quantization) and without it, the prologue alone, and in the same run the stock baselines:
cuBLAS BF16 (F.linear), torch._int_mm (int8) and torch._scaled_mm (FP8 e4m3, rowwise scales).
The timing method is the anchors' (shared/anchors/stock_gemm_bench.py): each call captured 60
times into one CUDA graph, 7 timed replays, median per call; 6 weight copies rotate so L2 does
not hold them (the prologue-only timing rotates 6 activation copies). Rooflines: weight bytes at
the measured copy bandwidth, and 2MKN at the measured int8 tensor-core rate (torch._int_mm at
8192^3), whichever is larger.

Writes results/bench/kernels-<device>-<date>.json and prints a table plus the target checks.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import re
import statistics
import sys
from pathlib import Path

import torch

SHAPES = {  # name: (K, N), as in the anchors
    "n17.llm.qkv": (2048, 4096), "n17.llm.o": (2048, 2048), "n17.llm.gateup": (2048, 12288),
    "n17.llm.down": (6144, 2048), "n17.dit.qkv": (1536, 4608), "n17.dit.ff_up": (1536, 6144),
    "n17.dit.ff_down": (6144, 1536), "pi05.llm.gateup": (2048, 32768), "pi05.llm.down": (16384, 2048),
    "pi05.exp.gateup": (1024, 8192), "pi05.exp.down": (4096, 1024),
}
MS = [16, 32, 64, 256, 1024]
NCOPY = 6
REPO = Path(__file__).resolve().parents[2]


def bench(fn, reps=60, warm=5, graph=True):
    """Median per-call device time in us; calls captured in one CUDA graph (the anchors' method)."""
    for _ in range(warm):
        fn()
    torch.cuda.synchronize()
    if graph:
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g):
            for _ in range(reps):
                fn()
        run = g.replay
    else:
        def run():
            for _ in range(reps):
                fn()
    run()
    torch.cuda.synchronize()
    s = torch.cuda.Event(enable_timing=True)
    e = torch.cuda.Event(enable_timing=True)
    ts = []
    for _ in range(7):
        s.record()
        run()
        e.record()
        torch.cuda.synchronize()
        ts.append(s.elapsed_time(e) / reps * 1e3)
    ts.sort()
    return ts[len(ts) // 2]


def _try(fn):
    try:
        return bench(fn), None
    except Exception as ex:  # noqa: BLE001 - a baseline that cannot run at this shape
        torch.cuda.synchronize()
        return None, str(ex).splitlines()[0][:100]


def copy_bandwidth():
    x = torch.empty(2 ** 30, dtype=torch.uint8, device="cuda")
    y = torch.empty_like(x)
    t = bench(lambda: y.copy_(x), reps=10, warm=2, graph=False)
    del x, y
    torch.cuda.empty_cache()
    return 2 * 2 ** 30 / (t * 1e-6) / 1e12


def int8_rate():
    n = 8192
    a = torch.randint(-7, 8, (n, n), device="cuda", dtype=torch.int8)
    b = torch.randint(-7, 8, (n, n), device="cuda", dtype=torch.int8).t().contiguous().t()
    t = bench(lambda: torch._int_mm(a, b), reps=10, warm=3)
    del a, b
    torch.cuda.empty_cache()
    return 2 * n ** 3 / (t * 1e-6) / 1e12


def launch_floor(log=print) -> dict:
    """Per-launch floor, us: each op at its smallest shape (one 64-channel token, a 64 x 128
    weight), timed as every row is (60 dependent calls in one CUDA graph, median of 7 replays), so
    the time is launch, fill and drain with no work to speak of. It bounds what any kernel of the
    kind costs at batch 1, and with a policy's launch counts what its launches cost before a byte
    moves. Keys: "elementwise" (x + 1 on 64 bf16 values: the smallest kernel node), "bf16_linear"
    (cuBLAS, 16 tokens), "prologue" (1 token, beta 64, INT4), "w4a4_gemm" (automatic choice, 16
    tokens, K 128, N 64), "w4a4_ra" (kind 10 with one consumer warpgroup, the policies' kernel at 41-50
    tokens, at its 16-token tile) and "w4a4_linear" (prologue then GEMM, as a policy's site)."""
    from fq import kernels
    from fq.quant import pack_int4
    g = torch.Generator(device="cuda").manual_seed(7)
    M, K, N = 16, 128, 64
    x = torch.randn(M, K, device="cuda", dtype=torch.bfloat16, generator=g)
    x1 = x[:1, :64].contiguous()
    wb = torch.randn(N, K, device="cuda", dtype=torch.bfloat16, generator=g)
    w4 = pack_int4(torch.randint(-7, 8, (N, K), device="cuda", dtype=torch.int8, generator=g))
    s = torch.rand(N, device="cuda", generator=g) * 1e-2 + 1e-3
    b = torch.randn(N, device="cuda", generator=g)
    inv = torch.rand(K, device="cuda", generator=g) + 0.5
    C, D = torch.ops.fq.prologue(x, inv, 64, 4, 1.0)
    fns = {
        "elementwise": lambda: x1.add(1),
        "bf16_linear": lambda: torch.nn.functional.linear(x, wb),
        "prologue": lambda: torch.ops.fq.prologue(x1, inv[:64], 64, 4, 1.0),
        "w4a4_gemm": lambda: torch.ops.fq.w4a4_linear(C, D, w4, s, b, None),
        "w4a4_ra": lambda: _linear_cfg(C, D, w4, s, b, 4, 10, 1, 1, 16, None, 0),
        "w4a4_linear": lambda: kernels.quant_linear(x, inv, 64, 4, w4, s, b),
    }
    out = {}
    for key, fn in fns.items():
        out[key], err = _try(fn)
        if err:
            out[f"{key}_err"] = err
        log(f"launch floor {key}: {out[key]} us" + (f" ({err})" if err else ""))
    return out


def device_slug(name: str) -> str:
    """The short device name in result file names (NVIDIA H100 80GB HBM3 -> h100)."""
    s = name.lower().replace("nvidia", "").strip()
    m = re.search(r"(h100|h200|a100|l40s|l4|a10g|rtx ?\d+|gh200|b200)", s)
    return (m.group(1) if m else re.sub(r"[^a-z0-9]+", "-", s).strip("-")).replace(" ", "")


def run_shapes(shapes, ms, bw, rate, pdl_ab=False, log=print):
    from fq import kernels
    from fq.quant import pack_int4
    rows = []
    for name, (K, N) in shapes.items():
        g = torch.Generator(device="cuda").manual_seed(1234)
        Wb = [torch.randn(N, K, device="cuda", dtype=torch.bfloat16, generator=g) / K ** 0.5 for _ in range(NCOPY)]
        Wi = [torch.randint(-7, 8, (K, N), device="cuda", dtype=torch.int8, generator=g).t().contiguous().t()
              for _ in range(NCOPY)]
        W8f = [w.to(torch.float8_e4m3fn).t() for w in Wb]
        codes4 = [torch.randint(-7, 8, (N, K), device="cuda", dtype=torch.int8, generator=g) for _ in range(NCOPY)]
        W4 = [pack_int4(c) for c in codes4]
        del codes4
        W8 = [torch.randint(-127, 128, (N, K), device="cuda", dtype=torch.int8, generator=g) for _ in range(NCOPY)]
        s = torch.rand(N, device="cuda", generator=g) * 1e-2 + 1e-3
        b = torch.randn(N, device="cuda", generator=g)
        inv = torch.rand(K, device="cuda", generator=g) + 0.5
        for M in ms:
            X = torch.randn(M, K, device="cuda", dtype=torch.bfloat16, generator=g)
            Xs = [torch.randn(M, K, device="cuda", dtype=torch.bfloat16, generator=g) for _ in range(NCOPY)]
            Xi = torch.randint(-7, 8, (M, K), device="cuda", dtype=torch.int8, generator=g)
            X8 = X.to(torch.float8_e4m3fn)
            sa = torch.ones(M, 1, device="cuda")
            sb = torch.ones(1, N, device="cuda")
            C4, D4 = torch.ops.fq.prologue(X, inv, 64, 4, 1.0)
            C8, D8 = torch.ops.fq.prologue(X, inv, 64, 8, 1.0)
            it = [0]

            def nxt():
                it[0] = (it[0] + 1) % NCOPY
                return it[0]

            fns = {
                "bf16": lambda: torch.nn.functional.linear(X, Wb[nxt()]),
                "int8": lambda: torch._int_mm(Xi, Wi[nxt()]),
                "fp8": lambda: torch._scaled_mm(X8, W8f[nxt()], scale_a=sa, scale_b=sb, out_dtype=torch.bfloat16),
                "w4a4": lambda: kernels.quant_linear(X, inv, 64, 4, W4[nxt()], s, b),
                "w4a4_fused": lambda: kernels.quant_linear(X, inv, 64, 4, W4[nxt()], s, b, fuse=1),
                "w4a4_gemm": lambda: torch.ops.fq.w4a4_linear(C4, D4, W4[nxt()], s, b, None),
                "w8a8": lambda: kernels.quant_linear(X, inv, 64, 8, W8[nxt()], s, b),
                "w8a8_gemm": lambda: torch.ops.fq.w8a8_linear(C8, D8, W8[nxt()], s, b, None),
                "prologue": lambda: torch.ops.fq.prologue(Xs[nxt()], inv, 64, 4, 1.0),
            }
            # w4a4: fq::quant_linear as a site with one GEMM runs it (the prologue kernel, then the
            # GEMM); w4a4_fused: its one-launch form (fuse=1), timed where it holds the shape
            fuses = _fuses(M, K, N)
            r = {"shape": name, "M": M, "K": K, "N": N, "w4a4_fuses": fuses}
            if not fuses:
                fns.pop("w4a4_fused")
            for key, fn in fns.items():
                r[f"{key}_us"], err = _try(fn)
                if err:
                    r[f"{key}_err"] = err
            if pdl_ab:
                os.environ["FQ_KERNELS_PDL"] = "0"
                r["w4a4_nopdl_us"], _ = _try(fns["w4a4"])
                r["w8a8_nopdl_us"], _ = _try(fns["w8a8"])
                os.environ.pop("FQ_KERNELS_PDL", None)
            flops = 2 * M * K * N
            r["roof_w4_us"] = max(K * N * 0.5 / (bw * 1e12) * 1e6, flops / (rate * 1e12) * 1e6)
            r["roof_w8_us"] = max(K * N * 1.0 / (bw * 1e12) * 1e6, flops / (rate * 1e12) * 1e6)
            r["roof_w4_bytes_us"] = K * N * 0.5 / (bw * 1e12) * 1e6
            pbytes = M * K * 2 + M * K + M * 4 + K * 4
            r["prologue_bytes"] = pbytes
            if r.get("prologue_us"):
                r["prologue_TBps"] = pbytes / (r["prologue_us"] * 1e-6) / 1e12
                r["prologue_frac_copy_bw"] = r["prologue_TBps"] / bw
            for key in ("w4a4", "w4a4_gemm", "w8a8", "w8a8_gemm", "int8", "fp8"):
                if r.get(f"{key}_us") and r.get("bf16_us"):
                    r[f"{key}_speedup"] = r["bf16_us"] / r[f"{key}_us"]
            rows.append(r)
            log(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}))
            del X, Xs, Xi, X8, C4, D4, C8, D8
        del Wb, Wi, W8f, W4, W8
        torch.cuda.empty_cache()
    return rows


def _fuses(M: int, K: int, N: int) -> bool | None:
    """Whether fq::quant_linear's one-launch form (fuse=1) holds W4A4 at (M, K, N) here (None: this
    build cannot say)."""
    from fq import kernels
    try:
        return kernels.quant_linear_fuses("cuda", 4, M, K, N)
    except Exception:  # noqa: BLE001 - a build without the op: the row then says nothing of it
        return None


def _linear_cfg(*args):
    """fq::linear_cfg (one indirection, so a test can stand a wrong kernel in for a sweep)."""
    return torch.ops.fq.linear_cfg(*args)


def output_mismatch(y: torch.Tensor, ref: torch.Tensor) -> str | None:
    """None where ``y`` equals ``ref`` element for element (as the GPU tests compare: torch.equal,
    so -0 equals +0), else what differs (for a sweep record)."""
    if y.shape != ref.shape or y.dtype != ref.dtype:
        return f"output {tuple(y.shape)} {y.dtype}, expected {tuple(ref.shape)} {ref.dtype}"
    bad = int((y != ref).sum())  # NaN != NaN counts too: the reference has none
    return None if bad == 0 else f"{bad} of {y.numel()} outputs differ from fq.integer.integer_linear"


def sweep_point(base: dict, cands, auto, weights, check, log=print, label: str = "") -> list[dict]:
    """The records of one (shape, M, bits) of a sweep. ``cands``: (record fields, run) pairs, each
    ``run(w)`` the GEMM on weight copy ``w``; ``auto``: the automatic choice's ``run``. Each is first
    run once on ``weights[0]`` and ``check(y)`` (None, or what is wrong) judges its output: a
    candidate that fails is recorded with ``err`` ("wrong output: ..." or the error it raised) and
    no time; the automatic choice is timed anyway (the table needs it) and its error logged
    loudly. Then each is timed over the rotated weight copies (:func:`bench`). Every record is
    logged as it is made, so a run cut short keeps what it measured."""
    def judge(run):
        try:
            why = check(run(weights[0]))
        except Exception as ex:  # noqa: BLE001 - recorded like a refused configuration
            torch.cuda.synchronize()
            return str(ex).splitlines()[0][:100]
        return None if why is None else "wrong output: " + why

    def timed(run):
        it = [0]

        def fn():
            it[0] = (it[0] + 1) % NCOPY
            return run(weights[it[0]])
        return _try(fn)

    recs = []
    for fields, run in cands:
        err = judge(run)
        t, err = (None, err) if err else timed(run)
        recs.append({**base, **fields, "us": t, **({"err": err} if err else {})})
        log("sweeprec " + json.dumps(recs[-1]))
    auto_err = judge(auto)
    t, _ = timed(auto)
    best = min((r for r in recs if r["us"]), key=lambda r: r["us"], default=None)
    recs.append({**base, "kind": "auto", "us": t, **({"err": auto_err} if auto_err else {})})
    where = f"{base['shape']} M={base['M']} {label}"
    if auto_err:
        log(f"sweep {where}: the AUTOMATIC kernel's {auto_err}")
    log("sweeprec " + json.dumps(recs[-1]))
    wrong = [r for r in recs if str(r.get("err", "")).startswith("wrong output")]
    if wrong:
        log(f"sweep {where}: {len(wrong)} configurations gave wrong outputs, "
            f"first kind={wrong[0]['kind']} p={wrong[0]['p']} ({wrong[0]['err']})")
    if best:
        log(f"sweep {base['shape']:16s} M={base['M']:5d} {label}: auto {t or float('nan'):8.2f} us, best "
            f"{best['us']:8.2f} us kind={best['kind']} p={best['p']}"
            + (f" split={best['split']}" if best.get("split") else ""))
    return recs


def wgmma_split_cfgs(M: int, K: int, N: int, sms: int) -> list[tuple]:
    """Split-K configurations of the wgmma kernel (kinds 3 and 7) above 64 tokens: the narrow
    tiles, each split that keeps two 128-channel chunks per CTA, where the unsplit tiles fill
    less than one wave of ``sms`` CTAs and the split ones at most two (a narrow output at 167
    tokens: N = 2048 in 64-row tiles is 96 CTAs for 132 SMs)."""
    chunks = (K + 127) // 128
    out = []
    for wgm, wgn, bn in ((1, 1, 64), (1, 2, 64), (1, 1, 128)):
        tiles = -(-M // (64 * wgm)) * -(-N // (bn * wgn))
        if tiles >= sms:
            continue
        for split in (2, 3, 4, 6, 8):
            if 2 * split <= chunks and tiles * split <= 2 * sms:
                out += [(3, wgm, wgn, bn, split), (7, wgm, wgn, bn, split)]
    return out


RA_TILES = (tuple((1, wgn, bt) for bt in (16, 32, 48, 64, 128, 256) for wgn in (1, 2))  # kind 10: (1, wgn, tokens)
            + ((1, 3, 64), (1, 3, 128)))  # three consumer warpgroups: 192 weight rows a CTA


def ra_cfgs(M: int, K: int, N: int, sms: int) -> list[tuple]:
    """Configurations of the register-A wgmma kernel (kind 10, INT4 weights): the token tiles
    (16-256 per CTA) that hold the batch without a whole idle 64-token block (below 64 tokens only
    those that hold it in one tile), unsplit, and split-K where the unsplit tiles fill less than
    one wave (as :func:`wgmma_split_cfgs`); and the persistent form (kind 11, two warpgroups, 64,
    128 or 256 tokens) where the tiles outnumber the SMs, so that a CTA has more than one."""
    chunks = (K + 127) // 128
    out = []
    for bt in (64, 128, 256):
        if bt < M + 64 and -(-M // bt) * -(-N // 128) > sms:
            out.append((11, 1, 2, bt))
    for p in RA_TILES:
        _, wgn, bt = p
        if bt >= M + 64 or (bt < 64 and bt < M):  # more tokens than needed, or small tiles side by side
            continue
        out.append((10, *p))
        tiles = -(-M // bt) * -(-N // (64 * wgn))
        if tiles >= sms:
            continue
        for split in (2, 3, 4, 6, 8):
            if 2 * split <= chunks and tiles * split <= 2 * sms:
                out.append((10, *p, split))
    return out


def without_units(cfgs, skip) -> list[tuple]:
    """The sweep configurations ``(kind, p0, p1, p2[, split])`` not in the units ``skip``
    (:func:`fq.kernels.left_out`; kind 10's p1 is its consumer warpgroups)."""
    from fq.kernels import left_out
    return [c for c in cfgs if not left_out(skip, c[0], c[2] if c[0] == 10 else 0)]


def run_sweep(shapes, ms, log=print, skip_kinds=(), with_prologue=False):
    """GEMM-only timings of explicit kernel configurations (to tune the dispatch heuristics);
    ``skip_kinds``: kinds left out (e.g. ones that faulted in this session's smoke run; units of
    :data:`fq.kernels.KIND_UNITS`, "10w3" for kind 10's three-consumer tiles alone).
    ``with_prologue``: time each configuration with the runtime prologue in front (prologue, then
    the GEMM on its codes: the pair a policy runs, as the main table's linear columns), so the
    GEMM's start behind a kernel other than itself is in the time; records get ``"prologue": true``.
    Without it consecutive GEMMs of one configuration overlap under programmatic dependent launch
    (the next one's weight loads start during this one's last wave), which a policy never does.
    Every configuration, and the automatic choice, is first run once on the first weight copy
    and its output compared element for element with :func:`fq.integer.integer_linear` (eq.
    integer, float32, rounded once to bfloat16): one that differs is recorded with ``err`` and not
    timed, so the dispatch table can never take a wrong kernel for a fast one."""
    from fq.integer import integer_linear
    from fq.quant import pack_int4
    out = []
    cc = torch.cuda.get_device_capability()
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    for name, (K, N) in shapes.items():
        g = torch.Generator(device="cuda").manual_seed(99)
        w4_codes = [torch.randint(-7, 8, (N, K), device="cuda", dtype=torch.int8, generator=g) for _ in range(NCOPY)]
        W4 = [pack_int4(c) for c in w4_codes]
        w4_first = w4_codes[0]
        del w4_codes
        W8 = [torch.randint(-127, 128, (N, K), device="cuda", dtype=torch.int8, generator=g) for _ in range(NCOPY)]
        s = torch.rand(N, device="cuda", generator=g) + 0.1
        b = torch.randn(N, device="cuda", generator=g)
        for M in ms:
            X = torch.randn(M, K, device="cuda", dtype=torch.bfloat16, generator=g)
            codes = {bits: torch.ops.fq.prologue(X, None, 64, bits, 1.0) for bits in (4, 8)}

            def codes_for(bits, X=X, codes=codes):  # the prologue's (codes, delta): run again, or kept
                return torch.ops.fq.prologue(X, None, 64, bits, 1.0) if with_prologue else codes[bits]
            cfgs = []
            if M <= 64:
                nt = 2 if M <= 16 else (4 if M <= 32 else 8)
                nts = (6, 8) if 32 < M <= 48 else (nt,)  # 48-token groups where they hold the batch
                for nt_, wr in [(n, w) for n in nts for w in {2: (1, 2, 4), 4: (2, 4), 6: (2, 4), 8: (2, 4)}[n]]:
                    for split in (1, 2, 4, 8):
                        if split <= (K + 127) // 128:
                            cfgs += [(1, nt_, wr, split), (9, nt_, wr, split)]  # 9: lean stage issue
                for wr in (2, 4) if nt == 8 else (2,):  # resident activations (5; 8: deep ring), one
                    for kind in (5, 8):                    # wave or half a wave; refused if they do not fit
                        cfgs += [(kind, nt, wr, 0), (kind, nt, wr, 66)]
            if 32 < M <= 64 and cc == (9, 0):  # one token tile: narrow tiles, split-K across CTAs (p3)
                for wgm, wgn, bn in ((1, 1, 64), (1, 2, 64), (1, 1, 128)):
                    for split in (1, 2, 3, 4, 6, 8):
                        if split <= (K + 127) // 128:
                            cfgs += [(3, wgm, wgn, bn, split), (7, wgm, wgn, bn, split)]
            if M > 64 and cc == (9, 0):
                for wgm, wgn, bn in ((2, 1, 256), (2, 1, 128), (1, 2, 128), (1, 2, 64), (1, 1, 128), (1, 1, 64)):
                    cfgs.append((3, wgm, wgn, bn))
                    cfgs.append((7, wgm, wgn, bn))  # INT4 unpacked by producer-warpgroup warps (INT4 only)
                for wgm, wgn, bn in ((2, 1, 256), (2, 1, 128), (1, 2, 128)):  # 2-CTA clusters, shared weights
                    cfgs.append((4, wgm, wgn, bn))
                cfgs += wgmma_split_cfgs(M, K, N, sms)
            if cc == (9, 0):  # INT4 weights as wgmma's register operand
                cfgs += ra_cfgs(M, K, N, sms)
            cfgs = without_units(cfgs, skip_kinds)
            for bits, Ws in ((4, W4), (8, W8)):
                C, D = codes[bits]
                ref = integer_linear(C, D, w4_first if bits == 4 else W8[0], s, b).to(torch.bfloat16)
                cands = []
                for kind, p0, p1, p2, *rest in cfgs:
                    if kind in (7, 10, 11) and bits == 8:  # nothing to unpack (7: kind 3's kernel); 10, 11: INT4 only
                        continue
                    p3 = rest[0] if rest else 0

                    def run(w, kind=kind, p0=p0, p1=p1, p2=p2, p3=p3, bits=bits, codes_for=codes_for):
                        C, D = codes_for(bits)
                        return _linear_cfg(C, D, w, s, b, bits, kind, p0, p1, p2, None, p3)
                    cands.append(({"kind": kind, "p": [p0, p1, p2], **({"split": p3} if p3 else {})}, run))
                auto = {4: torch.ops.fq.w4a4_linear, 8: torch.ops.fq.w8a8_linear}[bits]

                def run_auto(w, auto=auto, bits=bits, codes_for=codes_for):
                    return auto(*codes_for(bits), w, s, b, None)
                base = {"shape": name, "M": M, "K": K, "N": N, "bits": bits, **({"prologue": True} if with_prologue else {})}
                out += sweep_point(base, cands, run_auto, Ws,
                                   lambda y, ref=ref: output_mismatch(y, ref), log, f"W{bits}")
        del W4, W8, w4_first
        torch.cuda.empty_cache()
    return out


W4A16_CONFIGS = ((1, 1), (1, 2), (1, 4), (2, 1))  # (nt, wr) of the small-token W4A16 instances


def w4a16_shape_name(K: int, N: int) -> str:
    """The shape name of a W4A16 GEMV in benchmark rows and sweep records."""
    return f"w4a16.{K}x{N}"


def run_sweep_w4a16(shapes=None, log=print):
    """W4A16 configurations (nt, wr, split; generic and lean stage issue) of the modulation GEMVs
    at their token counts <= 16 (``shapes``: (K, N, token counts) as :data:`W4A16_SHAPES`), in the
    records of :func:`run_sweep` with ``bits`` 16 and kind 1 (generic) or 9 (lean). Float32
    accumulation: each configuration is first checked against the float reference within bf16
    rounding (the GPU tests' tolerance); one outside it is recorded with ``err``, not timed."""
    from fq.quant import pack_int4
    out = []
    for K, N, ms in W4A16_SHAPES if shapes is None else shapes:
        name = w4a16_shape_name(K, N)
        g = torch.Generator(device="cuda").manual_seed(7)
        w_first = torch.randint(-7, 8, (N, K), device="cuda", dtype=torch.int8, generator=g)
        W4 = [pack_int4(w_first)] + [pack_int4(torch.randint(-7, 8, (N, K), device="cuda", dtype=torch.int8,
                                                              generator=g)) for _ in range(NCOPY - 1)]
        s = torch.rand(N, device="cuda", generator=g) * 1e-2 + 1e-3
        b = torch.randn(N, device="cuda", generator=g)
        for M in (m for m in ms if m <= 16):
            X = torch.randn(M, K, device="cuda", dtype=torch.bfloat16, generator=g)
            ref = X.double() @ (w_first.double() * s.double()[:, None]).T + b.double()
            tol = ref.abs() * 2.0 ** -7 + 1e-3 * (float(ref.abs().max()) + 1) / 64

            def check(y, ref=ref, tol=tol):
                bad = int(((y.double() - ref).abs() > tol).sum())
                return None if bad == 0 else f"{bad} of {y.numel()} outputs outside bf16 rounding"

            cands = []
            for nt, wr in W4A16_CONFIGS:
                for split in (1, 2, 4):
                    for lean in (0, 1):
                        if (M > 8 or nt == 1) and split <= (K + 127) // 128:
                            def run(w, nt=nt, wr=wr, split=split, lean=lean, X=X):
                                return torch.ops.fq.w4a16_cfg(X, w, s, b, nt, split, wr, lean)
                            cands.append(({"kind": 9 if lean else 1, "p": [nt, wr, split]}, run))
            out += sweep_point({"shape": name, "M": M, "K": K, "N": N, "bits": 16}, cands,
                               lambda w, X=X: torch.ops.fq.w4a16_linear(X, w, s, b), W4, check, log, "W4A16")
        del W4, w_first
        torch.cuda.empty_cache()
    return out


def tuning_from_sweep(sweep: list[dict], min_gain: float = 0.03, heuristic=None) -> list[dict]:
    """Dispatch-table entries (:func:`fq.kernels.read_tuning`'s format) from a sweep: for each
    (bits, M, K, N) the fastest explicit configuration, kept where it beats the heuristic choice
    ("auto", timed in the same run; or, with ``heuristic``, today's choice: :func:`_decided`) by
    more than ``min_gain``; elsewhere the heuristic stays."""
    out = []
    for (bits, M, K, N), (auto, timed) in sorted(_decided(sweep, heuristic).items()):
        best = min(timed, key=lambda r: r["us"])
        if best["us"] < auto * (1.0 - min_gain):
            out.append({"bits": bits, "M": M, "K": K, "N": N, "kind": best["kind"], "p": list(best["p"]),
                        "split": best.get("split", 0), "us": round(best["us"], 3), "auto_us": round(auto, 3),
                        "shape": best["shape"]})
    return out


def tuning_under_heuristic(sweep: list[dict], heuristic, min_gain: float = 0.03) -> tuple[list[dict], list[list[int]]]:
    """:func:`tuning_from_sweep` and :func:`swept_keys` against the automatic choice the kernels
    make now rather than the one the sweep ran beside (a dispatch rule changed since):
    ``heuristic(bits, M, K, N)`` gives today's choice as ``(kind, p, split)``
    (``fq::heuristic_config``). Returns (entries, keys decided)."""
    return tuning_from_sweep(sweep, min_gain, heuristic), swept_keys(sweep, heuristic)


def _unsplit(split) -> int:
    return split if split and split > 1 else 0  # a split of 1 is no split


def _decided(sweep: list[dict], heuristic=None) -> dict[tuple, tuple[float, list[dict]]]:
    """(bits, M, K, N) -> (the heuristic's time, the timed correct configurations) wherever a sweep
    timed both, i.e. where it can say whether an entry should exist. The heuristic's time is its
    "auto" record; with ``heuristic`` (``(bits, M, K, N) -> (kind, p, split)``, today's choice), the
    time of that configuration's record instead: a key where the sweep did not time it, or a
    W4A16 key (bits 16), is then undecided, so a table merging the result keeps its entry there."""
    groups: dict[tuple, list[dict]] = {}
    for r in sweep:
        groups.setdefault((r["bits"], r["M"], r["K"], r["N"]), []).append(r)
    out = {}
    for k, recs in groups.items():
        timed = [r for r in recs if r["kind"] != "auto" and r.get("us") and not r.get("err")]
        if heuristic is None:
            auto = next((r["us"] for r in recs if r["kind"] == "auto" and r.get("us")), None)
        elif k[0] not in (4, 8):
            auto = None
        else:
            kind, p, split = heuristic(*k)
            auto = next((r["us"] for r in timed if r["kind"] == kind and list(r["p"]) == list(p)
                         and _unsplit(r.get("split")) == _unsplit(split)), None)
        if auto is not None and timed:
            out[k] = (auto, timed)
    return out


def swept_keys(sweep: list[dict], heuristic=None) -> list[list[int]]:
    """The (bits, M, K, N) a sweep decided (:func:`tuning_from_sweep` kept an entry or found the
    heuristic as fast): a table merging this sweep drops its older entries there that did not win."""
    return [list(k) for k in sorted(_decided(sweep, heuristic))]


def sweep_summary(sweep: list[dict]) -> list[dict]:
    """Per (shape, M, bits) of a sweep: the heuristic's time, the best configuration and its time,
    the best of each kind (so kind 9 can be read against kind 1 at the same shape), and the
    configurations whose output was wrong."""
    groups: dict[tuple, list[dict]] = {}
    for r in sweep:
        groups.setdefault((r["shape"], r["M"], r["bits"]), []).append(r)
    out = []
    for (shape, M, bits), recs in groups.items():
        timed = [r for r in recs if r["kind"] != "auto" and r.get("us") and not r.get("err")]
        auto = next((r for r in recs if r["kind"] == "auto"), {})
        best = min(timed, key=lambda r: r["us"], default=None)
        per_kind: dict[str, float] = {}
        for r in timed:
            k = str(r["kind"])
            per_kind[k] = min(per_kind.get(k, float("inf")), r["us"])
        out.append({"shape": shape, "M": M, "bits": bits, "auto_us": auto.get("us"), "auto_err": auto.get("err"),
                    "best_us": best["us"] if best else None,
                    "best": None if best is None else {"kind": best["kind"], "p": best["p"], "split": best.get("split", 0)},
                    "best_per_kind": dict(sorted(per_kind.items())),
                    "wrong": [{"kind": r["kind"], "p": r["p"], "split": r.get("split", 0), "err": r["err"]}
                              for r in recs if str(r.get("err", "")).startswith("wrong output")]})
    return out


def write_tuning(path: Path, entries: list[dict], device: str, meta: dict, swept=()) -> dict:
    """Merge ``entries`` into the dispatch table at ``path`` (same device: an entry of the same
    bits, M, K, N is replaced; another device's file is refused) and write it. ``swept`` are the
    keys the new measurement decided (:func:`swept_keys`): an older entry at one of them that
    ``entries`` does not renew is dropped, since the heuristic was as fast there. They are kept in
    ``meta["swept"]``, so a table merged from this one drops the same entries."""
    doc = {"device": device, "configs": []}
    if path.exists():
        old = json.loads(path.read_text())
        if old.get("device") != device:
            raise ValueError(f"{path}: holds the dispatch table of {old.get('device')!r}, not {device!r}")
        doc = old
    key = lambda e: (e["bits"], e["M"], e["K"], e["N"])  # noqa: E731
    swept = {tuple(k) for k in swept}
    merged = {key(e): e for e in doc["configs"] if key(e) not in swept}
    merged.update({key(e): e for e in entries})
    doc["configs"] = [merged[k] for k in sorted(merged)]
    doc.setdefault("measured", []).append({**meta, "swept": [list(k) for k in sorted(swept)]} if swept else meta)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")  # a sweep part killed mid-write leaves the old table whole
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path)
    return doc


W4A16_SHAPES = (
    (1536, 3072, (1, 8, 32)),   # GR00T N1.7 DiT AdaLN modulation: 1536 -> 2 x 1536
    (1536, 9216, (1, 8, 32)),   # 1536 -> 6 x 1536
    (1024, 37 * 3072, (1,)),    # pi0.5's stacked adaRMS site: 37 modulation linears in one GEMV
    (1536, 33 * 3072, (1,)),    # GR00T N1.7's stacked AdaLN site (32 blocks' norm1.linear + proj_out_1),
)                               # one GEMV per step where a step's blocks share one compiled graph


def w4a16_rows(bw, log=print, shapes=W4A16_SHAPES):
    """Weight-only INT4 against BF16 at ``shapes``, (K, N, token counts) each; by default the
    AdaLN/adaRMS modulation shapes of the policies."""
    from fq import kernels
    from fq.quant import pack_int4
    rows = []
    for K, N, ms in shapes:
        g = torch.Generator(device="cuda").manual_seed(7)
        Wb = [torch.randn(N, K, device="cuda", dtype=torch.bfloat16, generator=g) / K ** 0.5 for _ in range(NCOPY)]
        W4 = [pack_int4(torch.randint(-7, 8, (N, K), device="cuda", dtype=torch.int8, generator=g)) for _ in range(NCOPY)]
        s = torch.rand(N, device="cuda", generator=g) * 1e-2
        b = torch.randn(N, device="cuda", generator=g)
        for M in ms:
            X = torch.randn(M, K, device="cuda", dtype=torch.bfloat16, generator=g)
            it = [0]

            def nxt():
                it[0] = (it[0] + 1) % NCOPY
                return it[0]

            r = {"shape": w4a16_shape_name(K, N), "M": M, "K": K, "N": N,
                 "bf16_us": bench(lambda: torch.nn.functional.linear(X, Wb[nxt()], b.to(torch.bfloat16))),
                 "w4a16_us": bench(lambda: kernels.w4a16_linear(X, W4[nxt()], s, b)),
                 "roof_w4_bytes_us": K * N * 0.5 / (bw * 1e12) * 1e6}
            r["w4a16_speedup"] = r["bf16_us"] / r["w4a16_us"]
            rows.append(r)
            log(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}))
    return rows


FQ_US = {"w4a4": "w4a4_us", "w8a8": "w8a8_us", "w4a16": "w4a16_us"}  # a policy GEMM's op -> its timing key


def policy_gemm_shapes(paths) -> dict[str, list[dict]]:
    """The quantized GEMM launches per observation-to-action call that policy-bench JSON files
    recorded (``gemm_shapes`` of each fq arm): ``{"<policy>.<arm>": rows}``. A file that is not a
    policy record, or an arm without them, is named in the error."""
    out = {}
    for path in paths:
        doc = json.loads(Path(path).read_text())
        if "arms" not in doc or "policy" not in doc:
            raise ValueError(f"{path}: not a policy-bench record (no 'policy' and 'arms')")
        for arm, rec in doc["arms"].items():
            if arm.startswith("fq_") and rec.get("gemm_shapes"):
                for r in rec["gemm_shapes"]:
                    if r.get("op") not in FQ_US:
                        raise ValueError(f"{path}: arm {arm}: unknown GEMM op {r.get('op')!r}")
                out[f"{doc['policy']}.{arm}"] = rec["gemm_shapes"]
    if not out:
        raise ValueError(f"no fq arm with gemm_shapes in {', '.join(map(str, paths))} "
                         "(records written before the benchmark kept them have none)")
    return out


def weighted_totals(rows: list[dict]) -> dict:
    """One call's quantized projections from per-shape timings: the sum over shapes of launches x
    the fq op's time (prologue included) and of launches x cuBLAS BF16's, in ms, and their ratio
    (BF16 over fq: above 1 means the fq projections are faster)."""
    fq = sum(r["launches"] * r[FQ_US[r["op"]]] for r in rows) / 1e3
    bf = sum(r["launches"] * r["bf16_us"] for r in rows) / 1e3
    out = {"fq_ms_per_call": fq, "bf16_ms_per_call": bf, "bf16_over_fq": bf / fq if fq else None,
           "launches": sum(r["launches"] for r in rows)}
    if any(r.get("w4a4_fused_us") for r in rows):  # the fused prologue's A/B: its one launch where it fits
        one = sum(r["launches"] * (r.get("w4a4_fused_us") or r[FQ_US[r["op"]]]) for r in rows) / 1e3
        out["fq_fused_ms_per_call"] = one
        out["fused_launches"] = sum(r["launches"] for r in rows if r.get("w4a4_fused_us"))
    return out


def run_policy_shapes(sets: dict[str, list[dict]], bw, rate, log=print) -> dict:
    """Times every distinct shape of ``sets`` once (the main table's method: the fq op with its
    prologue, and cuBLAS BF16; one timing serves W4A4 and W8A8 at the same M, K, N), then the
    per-call totals of each set (:func:`weighted_totals`)."""
    def shape(r):
        return r["op"] == "w4a16", r["M"], r["K"], r["N"]

    timed: dict[tuple, dict] = {}
    for key in sorted({shape(r) for rows in sets.values() for r in rows}):
        weight_only, M, K, N = key
        if weight_only:
            timed[key] = w4a16_rows(bw, log=log, shapes=((K, N, (M,)),))[0]
        else:
            timed[key] = run_shapes({f"{K}x{N}": (K, N)}, [M], bw, rate, log=log)[0]
    out = {}
    for name, rows in sets.items():
        timed_rows = []
        for r in rows:
            t = timed[shape(r)]
            extra = {k: t.get(k) for k in ("w4a4_fused_us", "w4a4_fuses")} if r["op"] == "w4a4" else {}
            timed_rows.append({**r, "bf16_us": t["bf16_us"], FQ_US[r["op"]]: t[FQ_US[r["op"]]], **extra})
        out[name] = {"rows": timed_rows, **weighted_totals(timed_rows)}
    return out


def targets(rows):
    """The issue's targets, evaluated on this run."""
    res = {}
    by_m = {}
    for r in rows:
        by_m.setdefault(r["M"], []).append(r)

    def med(m, key):
        v = [r[key] for r in by_m.get(m, []) if r.get(key)]
        return statistics.median(v) if v else None

    small = [m for m in by_m if m <= 64]
    res["w4a4_median_speedup_by_M"] = {m: med(m, "w4a4_speedup") for m in sorted(by_m)}
    res["w8a8_median_speedup_by_M"] = {m: med(m, "w8a8_speedup") for m in sorted(by_m)}
    meds = [res["w4a4_median_speedup_by_M"][m] for m in small]
    res["T1_w4a4_small_M_median_ge_3.0"] = bool(meds) and all(v is not None and v >= 3.0 for v in meds)
    v1024 = res["w4a4_median_speedup_by_M"].get(1024)
    res["T2_w4a4_M1024_median_ge_1.4"] = v1024 is not None and v1024 >= 1.4
    slower = [(r["shape"], r["M"]) for r in rows if r.get("w4a4_speedup") is not None and r["w4a4_speedup"] < 1.0]
    res["T3_w4a4_never_slower_than_bf16"] = not slower
    res["T3_slower_rows"] = slower
    largest = sorted(SHAPES, key=lambda n: -SHAPES[n][0] * SHAPES[n][1])[:3]
    roof = []
    for r in rows:
        if r["shape"] in largest and r["M"] <= 64 and r.get("w4a4_us"):
            roof.append({"shape": r["shape"], "M": r["M"], "w4a4_over_roof": r["w4a4_us"] / r["roof_w4_bytes_us"],
                         "w4a4_gemm_over_roof": (r["w4a4_gemm_us"] or 0) / r["roof_w4_bytes_us"]})
    res["T4_roofline_rows"] = roof
    res["T4_w4a4_within_1.6x_weight_roofline"] = bool(roof) and all(x["w4a4_over_roof"] <= 1.6 for x in roof)
    w8 = [res["w8a8_median_speedup_by_M"][m] for m in small]
    res["T5a_w8a8_small_M_median_ge_1.6"] = bool(w8) and all(v is not None and v >= 1.6 for v in w8)
    res["T5a_w8a8_small_M_min"] = min((r["w8a8_speedup"] for r in rows if r["M"] <= 64 and r.get("w8a8_speedup")),
                                      default=None)
    fp8_losses = [(r["shape"], r["M"]) for r in rows if r["M"] <= 256 and r.get("w8a8_us") and r.get("fp8_us")
                  and r["w8a8_us"] >= r["fp8_us"]]
    res["T5b_w8a8_faster_than_fp8_all_M_le_256"] = not fp8_losses
    res["T5b_losses"] = fp8_losses
    pro = [(r["shape"], r["M"], r.get("prologue_frac_copy_bw")) for r in rows if r["M"] >= 256]
    res["T6_prologue_ge_60pct_copy_bw_M_ge_256"] = bool(pro) and all(f is not None and f >= 0.6 for _, _, f in pro)
    res["T6_rows"] = pro
    return res


def select_shapes(spec: str) -> dict[str, tuple[int, int]]:
    """``--shapes``: every anchor shape when empty, else the named ones and any ``KxN`` (e.g. a
    policy projection the anchors lack: ``2048x1024``), in the order given."""
    if not spec:
        return dict(SHAPES)
    out = {}
    for name in (n.strip() for n in spec.split(",") if n.strip()):
        if name in SHAPES:
            out[name] = SHAPES[name]
        elif re.fullmatch(r"\d+x\d+", name):
            k, n = (int(v) for v in name.split("x"))
            out[name] = (k, n)
        else:
            raise ValueError(f"--shapes: unknown shape {name!r} (names: {', '.join(SHAPES)}; or KxN)")
    return out


def print_table(rows, out=sys.stdout):
    # w4a4: fq::quant_linear (the prologue kernel, then the GEMM); w4fuse: its one-launch form
    hdr = (f"{'shape':16s} {'M':>5s} {'bf16':>7s} {'int8':>7s} {'fp8':>7s} {'w4a4':>7s} {'w4fuse':>7s} {'w4gemm':>7s} {'w8a8':>7s} "
           f"{'w8gemm':>7s} {'prolog':>7s} {'roofW4':>7s} | {'x4/bf':>6s} {'x8/bf':>6s} {'x8/fp8':>6s} {'w4/roof':>7s} {'pro%bw':>6s}")
    print(hdr, file=out)

    def f(v, w=7):
        return f"{v:{w}.1f}" if isinstance(v, (int, float)) else f"{'-':>{w}s}"

    for r in rows:
        x8fp8 = (r["fp8_us"] / r["w8a8_us"]) if r.get("fp8_us") and r.get("w8a8_us") else None
        w4roof = (r["w4a4_us"] / r["roof_w4_bytes_us"]) if r.get("w4a4_us") else None
        print(f"{r['shape']:16s} {r['M']:5d} {f(r.get('bf16_us'))} {f(r.get('int8_us'))} {f(r.get('fp8_us'))} "
              f"{f(r.get('w4a4_us'))} {f(r.get('w4a4_fused_us'))} "
              f"{f(r.get('w4a4_gemm_us'))} {f(r.get('w8a8_us'))} {f(r.get('w8a8_gemm_us'))} "
              f"{f(r.get('prologue_us'))} {f(r.get('roof_w4_us'))} | "
              f"{r.get('w4a4_speedup') or 0:6.2f} {r.get('w8a8_speedup') or 0:6.2f} {x8fp8 or 0:6.2f} "
              f"{w4roof or 0:7.2f} {100 * (r.get('prologue_frac_copy_bw') or 0):6.1f}", file=out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fq.bench kernels", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "results" / "bench"), help="output folder for the JSON")
    ap.add_argument("--shapes", default="", help="comma-separated shape names, or KxN for any other shape")
    ap.add_argument("--ms", default=",".join(map(str, MS)), help="token counts M")
    ap.add_argument("--sweep", action="store_true", help="also time explicit kernel configurations")
    ap.add_argument("--sweep-w4a16", action="store_true", help="also time the W4A16 configurations of the "
                    "modulation GEMVs (W4A16_SHAPES, token counts <= 16)")
    ap.add_argument("--sweep-prologue", action="store_true", help="with --sweep: time each configuration with "
                    "its prologue in front (prologue + GEMM, as the linear columns), not back to back alone")
    ap.add_argument("--pdl-ab", action="store_true", help="also time W4A4/W8A8 with programmatic dependent launch off")
    ap.add_argument("--no-w4a16", action="store_true")
    ap.add_argument("--floor", action="store_true", help="also time each op's per-launch floor (its smallest "
                    "shape: launch, fill and drain; launch_floor)")
    ap.add_argument("--skip-kinds", default="", help="comma-separated linear_cfg kinds the sweep leaves out (10w3: kind 10's three-consumer tiles)")
    ap.add_argument("--no-rows", action="store_true", help="skip the main table (with --sweep: tune only)")
    ap.add_argument("--policy-shapes", default="", help="comma-separated policy-bench JSON files: also time their "
                    "fq arms' recorded GEMM launches (exact M, K, N) and total them per call")
    ap.add_argument("--no-tuning", action="store_true", help="time the heuristic dispatch, without the measured "
                    "dispatch table (fq/kernel_tuning)")
    ap.add_argument("--tune-out", default="", help="with --sweep: merge the configurations that beat the heuristic "
                    "dispatch into this dispatch-table file (implies --no-tuning)")
    args = ap.parse_args(argv)
    if args.tune_out and not (args.sweep or args.sweep_w4a16):
        ap.error("--tune-out needs --sweep or --sweep-w4a16")
    # read first: a bad file fails before any GPU time is spent
    policy_sets = policy_gemm_shapes(args.policy_shapes.split(",")) if args.policy_shapes else {}
    shapes = select_shapes(args.shapes)
    if not torch.cuda.is_available():
        print("fq.bench kernels: needs a CUDA device", file=sys.stderr)
        return 2
    from fq import kernels

    from ..report import checkout_commit
    kernels.require("w4a4_linear")
    tuned = kernels.install_tuning([]) if (args.no_tuning or args.tune_out) else kernels.install_tuning()
    torch.backends.cuda.matmul.allow_tf32 = False
    props = torch.cuda.get_device_properties(0)
    ms = [int(m) for m in args.ms.split(",") if m]
    print(f"device {props.name} SMs {props.multi_processor_count} L2 {getattr(props, 'L2_cache_size', None)} "
          f"kernels {kernels.build_info()} torch {torch.__version__} dispatch table {tuned or 'none'}", flush=True)
    bw = copy_bandwidth()
    rate = int8_rate()
    print(f"copy bandwidth {bw:.3f} TB/s (read+write); int8 torch._int_mm 8192^3 {rate:.0f} TOPS", flush=True)
    floor = launch_floor() if args.floor else {}
    rows = [] if args.no_rows else run_shapes(shapes, ms, bw, rate, pdl_ab=args.pdl_ab)
    skip = kernels.parse_kind_units(args.skip_kinds, "--skip-kinds")
    sweep = []
    parts = [(name, lambda kn=kn, name=name: run_sweep({name: kn}, ms, skip_kinds=skip,
                                                     with_prologue=args.sweep_prologue))
             for name, kn in (shapes.items() if args.sweep else ())]
    parts += [(w4a16_shape_name(*sh[:2]), lambda sh=sh: run_sweep_w4a16([sh]))
              for sh in (W4A16_SHAPES if args.sweep_w4a16 else ())]
    for name, sweep_one in parts:
        part = sweep_one()
        sweep += part
        if args.tune_out:  # after every shape: a run the lease cuts short keeps its entries
            entries = tuning_from_sweep(part)
            write_tuning(Path(args.tune_out), entries, props.name,
                         {"date": _dt.date.today().isoformat(), "commit": checkout_commit(), "shape": name,
                          "ms": ms, "entries": len(entries)}, swept=swept_keys(part))
            for e in entries:
                print(f"tuned {e['shape']:16s} M={e['M']:5d} W{e['bits']}: kind {e['kind']} p={e['p']} "
                      f"split={e['split']} {e['us']:.2f} us (heuristic {e['auto_us']:.2f} us)", flush=True)
    w4a16 = [] if args.no_w4a16 else w4a16_rows(bw)
    pol = run_policy_shapes(policy_sets, bw, rate) if policy_sets else {}
    tg = targets(rows)
    date = _dt.date.today().isoformat()
    res = {"device": props.name, "date": date, "commit": checkout_commit(), "sms": props.multi_processor_count,
           "torch": torch.__version__,
           "kernels": kernels.build_info(), "copy_TBps": bw, "int8_TOPS": rate,
           "method": "CUDA graph of 60 calls, median of 7 replays, 6 weight copies rotated", "rows": rows,
           "launch_floor_us": floor, "w4a16": w4a16, "sweep": sweep, "policy_shapes": pol, "targets": tg, "dispatch_table": tuned}
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    # without the main table the file must not replace the day's full run
    path = outdir / f"kernels-{device_slug(props.name)}-{date}{'-no-table' if args.no_rows else ''}.json"
    path.write_text(json.dumps(res, indent=1))
    print()
    print_table(rows)
    print()
    for k, v in tg.items():
        if not k.endswith("_rows") and k not in ("T3_slower_rows", "T5b_losses"):
            print(f"{k}: {v}")
    for name, p in pol.items():
        two = (f"; with the one-launch form where it fits {p['fq_fused_ms_per_call']:.2f} ms "
               f"({p['fused_launches']} of the launches)") if "fq_fused_ms_per_call" in p else ""
        print(f"{name}: quantized projections per call {p['fq_ms_per_call']:.2f} ms in {p['launches']} launches, "
              f"cuBLAS BF16 {p['bf16_ms_per_call']:.2f} ms ({p['bf16_over_fq']:.2f}x){two}")
    print(f"wrote {path}")
    if args.tune_out:
        print(f"dispatch table {args.tune_out}: {len(kernels.read_tuning(args.tune_out)[1])} entries")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
