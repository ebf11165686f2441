"""Re-decide a shipped dispatch table from its filed sweeps under today's automatic choice, without
a GPU (after a dispatch rule changed; docs/kernels.md, "The measured dispatch table").

    python tools/device/retune_table.py fq/kernel_tuning/h200.json results/bench/sweep-m*-h200-*.json [--dry-run]

Per (bits, M, K, N) only the newest sweep that timed it counts (the files' "date", then the order
given). Where it timed the configuration the kernels choose now (`fq::heuristic_config`, from the
built extension with the sweep's SM count), the fastest configuration becomes an entry if it beats
that one by more than --min-gain, and an older entry there that does not is dropped; keys where
today's choice was not timed keep what the table says. Prints what changes.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fq.bench.kernels import tuning_under_heuristic, write_tuning  # noqa: E402


def newest_records(paths: list[Path], device: str) -> tuple[list[dict], int]:
    """The records of each (bits, M, K, N) from the newest of ``paths`` that holds it, and the SM
    count they ran with (one per device)."""
    docs = []
    for i, p in enumerate(paths):
        doc = json.loads(p.read_text())
        if doc.get("device") != device:
            raise ValueError(f"{p}: a sweep on {doc.get('device')!r}, the table is {device!r}'s")
        docs.append((doc.get("date", ""), i, p, doc))
    chosen: dict[tuple, list[dict]] = {}
    sms = set()
    for _, _, p, doc in sorted(docs, key=lambda d: d[:2]):
        if doc.get("sms"):
            sms.add(int(doc["sms"]))
        keys: dict[tuple, list[dict]] = {}
        for r in doc.get("sweep", []):
            keys.setdefault((r["bits"], r["M"], r["K"], r["N"]), []).append(r)
        chosen.update(keys)  # a newer file replaces a key's records whole
    if len(sms) != 1:
        raise ValueError(f"the sweeps name SM counts {sorted(sms)}: expected one")
    return [r for recs in chosen.values() for r in recs], sms.pop()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("table", type=Path)
    ap.add_argument("sweeps", type=Path, nargs="+")
    ap.add_argument("--min-gain", type=float, default=0.03)
    ap.add_argument("--dry-run", action="store_true")
    args = ap.parse_args(argv)
    device = json.loads(args.table.read_text())["device"]
    records, sms = newest_records(args.sweeps, device)
    wgmma = any(r["kind"] in (3, 4, 7, 10, 11) for r in records)  # the sweeps time wgmma kinds on sm_90 only

    import torch

    from fq import kernels
    kernels.load()

    def heuristic(bits, M, K, N):
        kind, p0, p1, p2, split = torch.ops.fq.heuristic_config(bits, M, K, N, sms, wgmma, not wgmma)
        return kind, [p0, p1, p2], split

    entries, decided = tuning_under_heuristic(records, heuristic, args.min_gain)
    before = {(e["bits"], e["M"], e["K"], e["N"]): e for e in json.loads(args.table.read_text())["configs"]}
    now = {(e["bits"], e["M"], e["K"], e["N"]): e for e in entries}
    for k in sorted(set(map(tuple, decided))):
        b, a = before.get(k), now.get(k)
        if a and (not b or (a["kind"], a["p"], a["split"]) != (b["kind"], b["p"], b.get("split", 0))):
            print(f"{'replace' if b else 'add'} {k}: kind {a['kind']} p={a['p']} split={a['split']} {a['us']} us "
                  f"(today's choice {a['auto_us']} us)")
        elif b and not a:
            print(f"drop {k}: today's choice is within {args.min_gain:.0%} of the best timed")
    if not args.dry_run:
        meta = {"date": dt.date.today().isoformat(), "retuned_from": [p.name for p in args.sweeps],
                "heuristic": "fq::heuristic_config"}
        doc = write_tuning(args.table, entries, device, meta, swept=decided)
        print(f"{args.table}: {len(doc['configs'])} entries")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
