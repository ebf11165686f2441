"""Two kernel tables (fq.bench kernels JSON) of one device, side by side: the ratio new / base of
each time per shape and token count, and the geometric mean per token count. For the A/B of a
kernel change (tools/device/ab_kernels.sh files the base as kernels-<device>-<date>-ab-<name>.json).

    python tools/device/compare_tables.py BASE.json NEW.json [--fields w4a4_gemm_us,w4a4_us,...]
"""
import argparse
import json
import math
import sys
from pathlib import Path

FIELDS = ("w4a4_gemm_us", "w4a4_us", "w8a8_gemm_us", "w8a8_us", "prologue_us", "bf16_us")


def compare(base: dict, new: dict, fields=FIELDS) -> dict:
    """{field: {M: geometric mean of new / base}} over the (shape, M) rows both tables time, and
    the per-row ratios under "rows"."""
    if base.get("device") != new.get("device"):
        raise ValueError(f"tables of two devices: {base.get('device')!r} and {new.get('device')!r}")
    old = {(r["shape"], r["M"]): r for r in base.get("rows", [])}
    rows, logs = [], {}
    for r in new.get("rows", []):
        o = old.get((r["shape"], r["M"]))
        if o is None:
            continue
        ratios = {f: r[f] / o[f] for f in fields if r.get(f) and o.get(f)}
        rows.append({"shape": r["shape"], "M": r["M"], **ratios})
        for f, q in ratios.items():
            logs.setdefault(f, {}).setdefault(r["M"], []).append(math.log(q))
    geo = {f: {m: math.exp(sum(v) / len(v)) for m, v in sorted(by_m.items())} for f, by_m in logs.items()}
    return {"base_commit": base.get("commit"), "new_commit": new.get("commit"), "device": new.get("device"),
            "geomean": geo, "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base")
    ap.add_argument("new")
    ap.add_argument("--fields", default=",".join(FIELDS))
    a = ap.parse_args(argv)
    fields = tuple(f for f in a.fields.split(",") if f)
    res = compare(json.loads(Path(a.base).read_text()), json.loads(Path(a.new).read_text()), fields)
    print(f"{res['device']}: {res['base_commit']} -> {res['new_commit']} (new / base; < 1 is faster)")
    for r in res["rows"]:
        print(f"  {r['shape']:18s} M={r['M']:5d}  " + "  ".join(f"{f[:-3]} {r[f]:.3f}" for f in fields if f in r))
    for f, by_m in res["geomean"].items():
        print(f"geomean {f:14s} " + "  ".join(f"M={m}: {q:.3f}" for m, q in by_m.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
