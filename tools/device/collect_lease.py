"""File what one `tools/device/lease.sh` call brought back under results/bench/.

    python tools/device/collect_lease.py LEASE.tgz --commit HASH [--date YYYY-MM-DD] [--ship-table]

Names carry the device (from the lease's nvidia-smi line), the date and, where the file itself does
not record it, nothing else: the GPU-test log becomes gpu-tests-<device>-<date>.log (the layout
forward's gpu-tests-layout-<device>-<date>.log), each sweep's
JSON and log sweep-m<M>-<device>-<date>.json/.log (the W4A16 ones sweep-w4a16-..., a sweep of the main
table's shapes sweep-main-...), the dispatch
table tuning-<device>-<date>.json, the kernel and policy benchmark JSONs keep their own names; the
policy logs and the Chrome traces of the profiled calls get device and date
(trace-<policy>-<arm>-<device>-<date>.json.gz). A name already taken gets a letter (b, c, ...), so
nothing recorded before is overwritten. --ship-table also installs the table as
fq/kernel_tuning/<device>.json after checking it with fq.kernels.read_tuning, merging into a table
already shipped for the same device (later entries replace earlier ones of the same shape). The
policies' compile caches that came back beside the archive (compile-<policy>-<arm>-<device>.bin) are
copied to .lease_in/, which the next lease carries (an arm's file retires the policy's older one). Prints what it filed; a JSON that does not name
the commit gets it added under "commit".
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import re
import shutil
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fq.bench.kernels import device_slug, sweep_summary, write_tuning  # noqa: E402
from fq.bench.policy import ARMS  # noqa: E402
from fq.kernels import TUNING_DIR, read_tuning  # noqa: E402


def free_name(dest: Path) -> Path:
    """dest, or dest with a letter before its extension (b, c, ...; x.json.gz -> xb.json.gz) when
    dest exists."""
    if not dest.exists():
        return dest
    ext = ".json.gz" if dest.name.endswith(".json.gz") else dest.suffix
    for c in "bcdefghijklmnopqrstuvwxyz":
        alt = dest.with_name(f"{dest.name[:-len(ext)]}{c}{ext}")
        if not alt.exists():
            return alt
    raise FileExistsError(f"{dest}: every lettered name is taken")


def device_name(work: Path) -> str:
    """The GPU's name from the lease's gpu.txt (nvidia-smi csv: a header, then name, cc, ...), or,
    from a lease before lease.sh wrote one in every call, the "device" of its policy records."""
    gpu = work / "gpu.txt"
    if not gpu.is_file():
        named = {json.loads(p.read_text()).get("device") for p in sorted(work.glob("*/policy-*.json"))} - {None}
        if len(named) == 1:
            return named.pop()
        raise FileNotFoundError(f"{gpu}: the lease wrote no gpu.txt"
                                + (f" and its policy records name {sorted(named)}" if named else ""))
    lines = [ln for ln in gpu.read_text().splitlines() if ln.strip() and not ln.startswith("name")]
    if not lines:
        raise ValueError(f"{gpu}: no device line")
    return lines[0].split(",")[0].strip()


def _with_commit(src: Path, dest: Path, commit: str) -> None:
    doc = json.loads(src.read_text())
    if isinstance(doc, dict) and not doc.get("commit"):
        doc["commit"] = commit
    dest.write_text(json.dumps(doc, indent=1) + "\n")


def collect(tgz: Path, commit: str, date: str, out: Path, ship_table: bool = False,
            tuning_dir: Path = TUNING_DIR, cache_dir: Path = ROOT / ".lease_in") -> list[Path]:
    filed = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        with tarfile.open(tgz) as tf:
            tf.extractall(work, filter="data")
        dev = device_name(work)
        slug = device_slug(dev)
        shipped = tuning_dir / f"{slug}.json"
        if ship_table and shipped.is_file():  # refuse before filing anything, not halfway through
            held = json.loads(shipped.read_text()).get("device")
            if held != dev:
                raise ValueError(f"{shipped}: holds the dispatch table of {held!r}, but the lease ran on {dev!r}; "
                                 f"collect it without --ship-table")
        out.mkdir(parents=True, exist_ok=True)

        def put(src: Path, name: str, json_commit: bool = False) -> Path:
            dest = free_name(out / name)
            if json_commit:
                _with_commit(src, dest, commit)
            else:
                shutil.copyfile(src, dest)
            filed.append(dest)
            return dest

        if (work / "tests.log").is_file():
            put(work / "tests.log", f"gpu-tests-{slug}-{date}.log")
        if (work / "layout-tests.log").is_file():  # GR00T's backbone layout forward on CUDA
            put(work / "layout-tests.log", f"gpu-tests-layout-{slug}-{date}.log")
        for d in sorted(work.glob("sweep-*")):
            m = re.fullmatch(r"sweep-(m\d+|w4a16|main)", d.name)
            if m and d.is_dir():
                for j in sorted(d.glob("*.json")):
                    print_sweep(put(j, f"sweep-{m.group(1)}-{slug}-{date}.json", json_commit=True))
            # the sweep's log keeps a line per measured record: all that a sweep cut short
            # before it wrote its JSON leaves
            m = re.fullmatch(r"sweep-(m\d+|w4a16|main)\.log", d.name)
            if m and d.is_file():
                put(d, f"sweep-{m.group(1)}-{slug}-{date}.log")
        table = work / "tuning.json"
        if table.is_file():
            tdev, _ = read_tuning(table)  # a malformed table stops here, naming the entry
            if tdev != dev:
                raise ValueError(f"{table}: made on {tdev!r}, but the lease ran on {dev!r}")
            kept = put(table, f"tuning-{slug}-{date}.json")
            if ship_table:
                doc = json.loads(table.read_text())
                swept = [k for m in doc.get("measured", []) for k in m.get("swept", [])]
                merged = write_tuning(shipped, doc["configs"], dev, {"date": date, "commit": commit,
                                                                    "from": kept.name}, swept=swept)
                if merged["configs"]:
                    read_tuning(shipped)
                    filed.append(shipped)
                    print(f"shipped {shipped} ({len(merged['configs'])} entries)")
                else:  # the heuristic is as fast wherever this device was swept: no table to ship
                    shipped.unlink()
                    print(f"not shipped: no entry beats the heuristic on {dev} ({shipped.name} removed)")
        for j in sorted(work.glob("kernels-*.json")):
            put(j, j.name, json_commit=True)
        # tools/device/ab_kernels.sh: the same table with the library of another commit (its own
        # commit in the JSON), and its log
        for d in sorted(work.glob("ab-*")):
            for j in sorted(d.glob("kernels-*.json")):
                put(j, f"{j.stem}-{d.name}.json")
            if (d / "bench.log").is_file():
                put(d / "bench.log", f"bench-{slug}-{date}-{d.name}.log")
        # the policy runs: as the protocol says, (part "reversed") its arms again in the reverse order,
        # (lease.sh part "guards") with tensor guards only, and
        # (part "stock") with lerobot's own forwards (their JSON names say so already)
        for sub, tag, json_tag in (("policy", "", ""), ("policy-reversed", "-reversed", "-reversed"),
                                   ("policy-guards", "-guards", "-guards"), ("policy-stock", "-stock", "")):
            for j in sorted((work / sub).glob("policy-*.json")):
                put(j, f"{j.stem}{json_tag}.json", json_commit=True)
            for t in sorted((work / sub).glob("trace-*.json.gz")):  # Chrome traces of profiled calls
                put(t, f"{t.name[:-len('.json.gz')]}-{slug}-{date}{tag}.json.gz")
            for log in sorted((work / sub).glob("policy-*.log")):
                put(log, f"{log.stem}-{slug}-{date}{tag}.log")
        for log in ("bench.log", "smoke.log", "ncu.txt"):  # ncu.txt: kernels/tools/device_session.sh profile
            if (work / log).is_file():
                put(work / log, f"{Path(log).stem}-{slug}-{date}.log")
    # the policies' compile caches (fq.bench policy --compile-cache) come back beside the archive,
    # not in it: not results, but what the next lease carries (lease.sh: carry ".lease_in"), the
    # newest replacing the one before; copied last, so a lease refused above leaves none behind
    for c in sorted(tgz.parent.glob("compile-*.bin")):
        cache_dir.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(c, cache_dir / c.name)
        filed.append(cache_dir / c.name)
        # an arm's own file (compile-<policy>-<arm>-<device>.bin) supersedes the policy's file of
        # the runs before them, which would only take carry space (.lease_in travels whole)
        own = re.fullmatch(rf"compile-(?P<policy>[a-z0-9_]+)-(?:{'|'.join(ARMS)})-(?P<dev>[a-z0-9_]+)\.bin", c.name)
        if own:
            (cache_dir / f"compile-{own['policy']}-{own['dev']}.bin").unlink(missing_ok=True)
    return filed


def print_sweep(path: Path) -> None:
    """One line per (shape, M, bits) of a filed sweep: heuristic, best, best per kind, wrong outputs."""
    for r in sweep_summary(json.loads(path.read_text()).get("sweep", [])):
        fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        kinds = " ".join(f"k{k}={v:.2f}" for k, v in r["best_per_kind"].items())
        wrong = f"  WRONG OUTPUT: {len(r['wrong'])} configurations" if r["wrong"] else ""
        print(f"{path.name}: {r['shape']} M={r['M']} W{r['bits']}: auto {fmt(r['auto_us'])} us, best "
              f"{fmt(r['best_us'])} us {r['best']}; {kinds}{wrong}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tgz", type=Path)
    ap.add_argument("--commit", required=True, help="the commit the lease ran (lease.sh's FQ_COMMIT)")
    ap.add_argument("--date", default=dt.date.today().isoformat())
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench")
    ap.add_argument("--ship-table", action="store_true")
    args = ap.parse_args(argv)
    for p in collect(args.tgz, args.commit, args.date, args.out, args.ship_table):
        print(p.relative_to(ROOT) if p.is_relative_to(ROOT) else p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
