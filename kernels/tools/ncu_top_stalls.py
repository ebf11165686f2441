"""The SASS instructions with the most warp-stall samples in an Nsight Compute source-page export,
and the stall reasons summed over the kernel:
    ncu --import-source no --section SourceCounters --section WarpStateStats --launch-count 1 \\
        -k regex:wgmma_ra --page source --print-source sass --csv python ... > sass.csv
    python kernels/tools/ncu_top_stalls.py sass.csv [--top 45]
(docs/kernels.md, the fused prologue: how its profile was read)."""
import argparse
import csv
import gzip
import sys
from collections import Counter


def read_rows(path: str) -> tuple[list[str], list[list[str]]]:
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt", errors="replace") as f:
        rows = list(csv.reader(f))
    for i, r in enumerate(rows):
        if "Source" in r and "Address" in r:
            return r, rows[i + 1:]
    raise SystemExit(f"{path}: no header row with 'Address' and 'Source' (an ncu --page source --csv export?)")


def number(cell: str) -> float | None:
    try:
        return float(cell.replace(",", ""))
    except ValueError:
        return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("csv", help="ncu --page source --print-source sass --csv output (.csv or .csv.gz)")
    p.add_argument("--top", type=int, default=45)
    a = p.parse_args(argv)
    hdr, data = read_rows(a.csv)
    col = next((i for i, c in enumerate(hdr) if c.startswith("Warp Stall Sampling (All")), None)
    if col is None:
        raise SystemExit(f"{a.csv}: no 'Warp Stall Sampling (All Samples)' column (profile with --section SourceCounters)")
    src, addr = hdr.index("Source"), hdr.index("Address")
    samples = [(v, r[addr], r[src]) for r in data if len(r) > col and (v := number(r[col])) is not None]
    total = sum(v for v, _, _ in samples) or 1.0
    reasons = Counter()
    for r in data:
        for i, c in enumerate(hdr):
            if c.startswith("stall_") and "Not Issued" not in c and i < len(r) and (v := number(r[i])):
                reasons[c] += v
    print(f"{a.csv}: {total:.0f} samples over {len(samples)} instructions")
    print("stall reasons: " + ", ".join(f"{k[6:]} {100 * v / total:.1f}%" for k, v in reasons.most_common(8)))
    for v, ad, s in sorted(samples, reverse=True)[:a.top]:
        print(f"{v:8.0f} {100 * v / total:5.1f}%  {ad[-6:]}  {s[:110]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
