"""tools/device/collect_lease.py: what a lease brought back, filed under results/bench."""
import importlib.util
import json
import tarfile
from pathlib import Path

import pytest

from fq import kernels

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("collect_lease", ROOT / "tools" / "device" / "collect_lease.py")
cl = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cl)

DEV = "NVIDIA H100 80GB HBM3"


def _entry(M, us, kind=9):
    return {"bits": 4, "M": M, "K": 1536, "N": 1536, "kind": kind, "p": [6, 2, 1], "us": us, "auto_us": 2 * us}


def _lease(tmp_path, name="lease.tgz", device=DEV, table_device=DEV, entries=(41,), base=3.0, swept=()):
    work = tmp_path / f"work-{name}"
    (work / "sweep-m41").mkdir(parents=True)
    (work / "policy").mkdir()
    (work / "gpu.txt").write_text(f"name, compute_cap, driver_version\n{device}, 9.0, 580.1\n")
    (work / "tests.log").write_text("200 passed in 30.1s\n")
    (work / "layout-tests.log").write_text("3 passed in 41.0s\n")
    (work / "sweep-m41" / "kernels-h100-2026-12-18-no-table.json").write_text(json.dumps({"sweep": [], "device": device}))
    (work / "sweep-m41.log").write_text("sweep 4 41 1536 1536 kind 9 3.4 us\n")
    (work / "sweep-w4a16").mkdir()
    (work / "sweep-w4a16" / "kernels-h100-2026-12-18-no-table.json").write_text(json.dumps({"sweep": [], "device": device}))
    (work / "sweep-main").mkdir()  # a sweep of the main table's shapes (fq.bench kernels --sweep --out sweep-main)
    (work / "sweep-main" / "kernels-h100-2026-12-18.json").write_text(json.dumps({"sweep": [], "device": device}))
    (work / "sweep-main.log").write_text("sweep n17.llm.o M=256 W4: auto 11.0 us\n")
    (work / "tuning.json").write_text(json.dumps({"device": table_device,
                                                  "configs": [_entry(m, base + m / 100) for m in entries],
                                                  "measured": [{"swept": [[4, m, 1536, 1536] for m in swept]}]}))
    (work / "policy" / "policy-pi05.log").write_text("pi05 rc=0\n")
    (work / "policy" / "trace-pi05-fq_w4a4.json.gz").write_bytes(b"\x1f\x8b")
    (work / "policy" / "policy-pi05-h100-2026-12-18.json").write_text(
        json.dumps({"policy": "pi05", "arms": {}, "commit": "abc1234"}))
    (work / "policy-reversed").mkdir()  # the same arms in the reverse order (lease.sh part "reversed")
    (work / "policy-reversed" / "policy-pi05.log").write_text("pi05 rc=0\n")
    (work / "policy-reversed" / "policy-pi05-h100-2026-12-18.json").write_text(
        json.dumps({"policy": "pi05", "arms": {}, "commit": "abc1234", "arm_order": ["fq_w4a4", "compiled_bf16"]}))
    (work / "policy-guards").mkdir()  # the same run with tensor guards only (lease.sh part "guards")
    (work / "policy-guards" / "policy-pi05.log").write_text("pi05 rc=0\n")
    (work / "policy-guards" / "trace-pi05-fq_w4a4.json.gz").write_bytes(b"\x1f\x8b")
    (work / "policy-guards" / "policy-pi05-h100-2026-12-18.json").write_text(
        json.dumps({"policy": "pi05", "arms": {}, "commit": "abc1234", "guards": "tensors"}))
    (work / "policy-stock").mkdir()  # GR00T with lerobot's own backbone forward (lease.sh part "stock")
    (work / "policy-stock" / "policy-groot_n17.log").write_text("groot_n17 rc=0\n")
    (work / "policy-stock" / "policy-groot_n17-stock_forwards-h100-2026-12-18.json").write_text(
        json.dumps({"policy": "groot_n17", "arms": {}, "engine_forwards": False}))
    (work / "ab-base").mkdir()  # tools/device/ab_kernels.sh: the kernel table with another commit's library
    (work / "ab-base" / "kernels-h100-2026-12-18.json").write_text(json.dumps({"rows": [], "commit": "0ld0ld0"}))
    (work / "ab-base" / "bench.log").write_text("n17.llm.o ...\n")
    (work / "ncu.txt").write_text("==PROF== Disconnected\n")
    tgz = tmp_path / name
    with tarfile.open(tgz, "w:gz") as tf:
        tf.add(work, arcname=".")
    return tgz


def test_files_each_part_under_its_name_with_device_date_and_commit(tmp_path):
    out, tdir = tmp_path / "bench", tmp_path / "tuning"
    filed = cl.collect(_lease(tmp_path), "f00dbee", "2026-12-18", out, ship_table=True, tuning_dir=tdir)
    names = sorted(p.name for p in filed if p.parent == out)
    assert names == sorted(["gpu-tests-h100-2026-12-18.log", "gpu-tests-layout-h100-2026-12-18.log",
                     "policy-groot_n17-h100-2026-12-18-stock.log",
                     "policy-groot_n17-stock_forwards-h100-2026-12-18.json", "policy-pi05-h100-2026-12-18-guards.json",
                     "policy-pi05-h100-2026-12-18.json",
                     "policy-pi05-h100-2026-12-18-guards.log", "policy-pi05-h100-2026-12-18.log",
                     "policy-pi05-h100-2026-12-18-reversed.json", "policy-pi05-h100-2026-12-18-reversed.log",
                     "sweep-m41-h100-2026-12-18.json", "sweep-m41-h100-2026-12-18.log",
                     "sweep-w4a16-h100-2026-12-18.json",
                     "sweep-main-h100-2026-12-18.json", "sweep-main-h100-2026-12-18.log",
                     "trace-pi05-fq_w4a4-h100-2026-12-18-guards.json.gz",
                     "trace-pi05-fq_w4a4-h100-2026-12-18.json.gz", "tuning-h100-2026-12-18.json",
                     "kernels-h100-2026-12-18-ab-base.json", "bench-h100-2026-12-18-ab-base.log",
                     "ncu-h100-2026-12-18.log"])
    # the other commit's table keeps its own commit
    assert json.loads((out / "kernels-h100-2026-12-18-ab-base.json").read_text())["commit"] == "0ld0ld0"
    assert json.loads((out / "policy-pi05-h100-2026-12-18-guards.json").read_text())["guards"] == "tensors"
    assert json.loads((out / "policy-pi05-h100-2026-12-18-reversed.json").read_text())["arm_order"][0] == "fq_w4a4"
    assert json.loads((out / "sweep-m41-h100-2026-12-18.json").read_text())["commit"] == "f00dbee"
    # a file that names its commit keeps it
    assert json.loads((out / "policy-pi05-h100-2026-12-18.json").read_text())["commit"] == "abc1234"
    dev, rows = kernels.read_tuning(tdir / "h100.json")
    assert dev == DEV and [r[1] for r in rows] == [41] and rows[0][4] == 9


def test_a_second_lease_gets_lettered_names_and_merges_into_the_shipped_table(tmp_path):
    out, tdir = tmp_path / "bench", tmp_path / "tuning"
    cl.collect(_lease(tmp_path, "a.tgz", entries=(41, 50)), "c1", "2026-12-18", out, True, tdir)
    first = (out / "gpu-tests-h100-2026-12-18.log").read_text()
    filed = cl.collect(_lease(tmp_path, "b.tgz", entries=(50,), base=2.0), "c2", "2026-12-18", out, True, tdir)
    assert out / "gpu-tests-h100-2026-12-18b.log" in filed
    assert (out / "gpu-tests-h100-2026-12-18.log").read_text() == first  # nothing overwritten
    doc = json.loads((tdir / "h100.json").read_text())
    assert [(e["M"], e["us"]) for e in doc["configs"]] == [(41, 3.41), (50, 2.5)]  # the later run's entry
    assert [m["commit"] for m in doc["measured"]] == ["c1", "c2"]


def test_compile_caches_beside_the_archive_go_to_the_next_lease_s_carry(tmp_path):
    """compile-<policy>-<device>.bin files that came back beside lease.tgz are copied to the cache
    folder (.lease_in/ by default), replacing an older one, and filed nowhere under results."""
    out, caches = tmp_path / "bench", tmp_path / "lease_in"
    tgz = _lease(tmp_path)
    (tmp_path / "compile-groot_n17-h100.bin").write_bytes(b"new")
    caches.mkdir()
    (caches / "compile-groot_n17-h100.bin").write_bytes(b"old")
    (caches / "compile-pi05-h100.bin").write_bytes(b"kept")
    filed = cl.collect(tgz, "c", "2026-12-18", out, False, tmp_path / "t", cache_dir=caches)
    assert caches / "compile-groot_n17-h100.bin" in filed
    assert (caches / "compile-groot_n17-h100.bin").read_bytes() == b"new"
    assert (caches / "compile-pi05-h100.bin").read_bytes() == b"kept"
    assert not list(out.glob("compile-*"))


def test_a_table_made_on_another_device_is_refused(tmp_path):
    with pytest.raises(ValueError, match="made on 'NVIDIA H200'"):
        cl.collect(_lease(tmp_path, table_device="NVIDIA H200"), "c", "2026-12-18", tmp_path / "b", False,
                   tmp_path / "t")


def test_a_lease_without_its_device_line_is_named(tmp_path):
    work = tmp_path / "w"
    work.mkdir()
    (work / "tests.log").write_text("")
    tgz = tmp_path / "x.tgz"
    with tarfile.open(tgz, "w:gz") as tf:
        tf.add(work, arcname=".")
    with pytest.raises(FileNotFoundError, match="gpu.txt"):
        cl.collect(tgz, "c", "2026-12-18", tmp_path / "b")


def test_a_lease_where_the_heuristic_won_drops_the_shipped_entry_and_ships_no_empty_table(tmp_path):
    out, tdir = tmp_path / "bench", tmp_path / "tuning"
    cl.collect(_lease(tmp_path, "a.tgz", entries=(41, 50)), "c1", "2026-12-18", out, True, tdir)
    # the second lease swept M = 50 again and kept no entry there: the heuristic is as fast now
    cl.collect(_lease(tmp_path, "b.tgz", entries=(), swept=(50,)), "c2", "2026-12-18", out, True, tdir)
    assert [e["M"] for e in json.loads((tdir / "h100.json").read_text())["configs"]] == [41]
    filed = cl.collect(_lease(tmp_path, "c.tgz", entries=(), swept=(41,)), "c3", "2026-12-18", out, True, tdir)
    assert not (tdir / "h100.json").exists() and tdir / "h100.json" not in filed


def test_shipping_into_another_models_table_is_refused_before_anything_is_filed(tmp_path):
    out, tdir = tmp_path / "bench", tmp_path / "tuning"
    cl.collect(_lease(tmp_path, "a.tgz"), "c1", "2026-12-18", out, True, tdir)
    pcie = "NVIDIA H100 PCIe"  # the same slug, another device
    with pytest.raises(ValueError, match="without --ship-table"):
        cl.collect(_lease(tmp_path, "b.tgz", device=pcie, table_device=pcie), "c2", "2026-12-18", out, True, tdir)
    assert not (out / "gpu-tests-h100-2026-12-18b.log").exists()


def test_compare_tables_geomean_per_token_count(tmp_path):
    """tools/device/compare_tables.py against ratios computed here from fresh random times."""
    import math
    import random
    spec2 = importlib.util.spec_from_file_location("compare_tables", ROOT / "tools" / "device" / "compare_tables.py")
    ct = importlib.util.module_from_spec(spec2)
    spec2.loader.exec_module(ct)
    rnd = random.Random()
    shapes, ms = ["a", "b", "c"], [16, 1024]
    base = {"device": DEV, "commit": "b", "rows": [{"shape": s, "M": m, "w4a4_us": rnd.uniform(1, 50)}
                                                    for s in shapes for m in ms]}
    q = {(s, m): rnd.uniform(0.5, 1.5) for s in shapes for m in ms}
    new = {"device": DEV, "commit": "n", "rows": [{"shape": r["shape"], "M": r["M"],
                                                    "w4a4_us": r["w4a4_us"] * q[r["shape"], r["M"]]}
                                                   for r in base["rows"]] + [{"shape": "z", "M": 16, "w4a4_us": 1.0}]}
    res = ct.compare(base, new, ("w4a4_us",))
    for m in ms:
        want = math.prod(q[s, m] for s in shapes) ** (1 / len(shapes))
        assert res["geomean"]["w4a4_us"][m] == pytest.approx(want, rel=1e-12)
    assert len(res["rows"]) == len(shapes) * len(ms)  # the row only one table has is left out
    with pytest.raises(ValueError, match="two devices"):
        ct.compare(base, {**new, "device": "other"})
    (tmp_path / "b.json").write_text(json.dumps(base))
    (tmp_path / "n.json").write_text(json.dumps(new))
    assert ct.main([str(tmp_path / "b.json"), str(tmp_path / "n.json"), "--fields", "w4a4_us"]) == 0


def test_a_lease_without_gpu_txt_takes_the_device_its_policy_records_name(tmp_path):
    """A policy-only lease before lease.sh wrote gpu.txt in every call: the device comes from its
    policy records, the one name they agree on; records naming two devices are refused."""
    device_name = cl.device_name
    work = tmp_path / "w"
    (work / "policy").mkdir(parents=True)
    (work / "policy" / "policy-pi05-h100-2026-12-22.json").write_text(json.dumps({"device": "NVIDIA H100 80GB HBM3"}))
    assert device_name(work) == "NVIDIA H100 80GB HBM3"
    (work / "policy-reversed").mkdir()
    (work / "policy-reversed" / "policy-pi05-h200-2026-12-22.json").write_text(json.dumps({"device": "NVIDIA H200"}))
    with pytest.raises(FileNotFoundError, match="gpu.txt"):
        device_name(work)


def test_an_arms_own_compile_cache_retires_the_policys_file(tmp_path):
    """Per-arm files (compile-<policy>-<arm>-<device>.bin, fq.bench policy since 2026-12-22)
    replace the policy's file of the runs before them in the carry folder; another policy's and
    another device's files stay."""
    out, caches = tmp_path / "bench", tmp_path / "lease_in"
    tgz = _lease(tmp_path)
    (tmp_path / "compile-pi05-fq_w4a4-h100.bin").write_bytes(b"arm")
    caches.mkdir()
    for name in ("compile-pi05-h100.bin", "compile-pi05-h200.bin", "compile-groot_n17-h100.bin"):
        (caches / name).write_bytes(b"old")
    cl.collect(tgz, "c", "2026-12-18", out, False, tmp_path / "t", cache_dir=caches)
    assert sorted(p.name for p in caches.iterdir()) == [
        "compile-groot_n17-h100.bin", "compile-pi05-fq_w4a4-h100.bin", "compile-pi05-h200.bin"]
