"""The measured kernel dispatch table on CPU: reading and validating its files, choosing its
entries from a sweep, merging runs into one file. (That the extension takes an entry is a GPU
test: tests/gpu/test_kernels.py::test_dispatch_table_is_taken_and_changes_no_bit.)"""
import json

import pytest

from fq import kernels
from fq.bench import kernels as kb
from fq.errors import KernelTuningError

DEV = "NVIDIA H100 80GB HBM3"


def _rec(kind, us, p=(8, 2, 1), split=0, M=41, K=1536, N=1536, bits=4, err=None):
    r = {"shape": "n17.dit.o", "M": M, "K": K, "N": N, "bits": bits, "kind": kind, "p": list(p), "us": us}
    if split:
        r["split"] = split
    if err:
        r["err"] = err
    return r


def test_read_tuning_returns_rows_in_the_extension_order(tmp_path):
    f = tmp_path / "t.json"
    f.write_text(json.dumps({"device": DEV, "configs": [
        {"bits": 4, "M": 41, "K": 1536, "N": 6144, "kind": 3, "p": [1, 2, 64], "split": 3},
        {"bits": 8, "M": 50, "K": 2048, "N": 1024, "kind": 1, "p": [8, 4, 2]},
        {"bits": 16, "M": 1, "K": 1024, "N": 113664, "kind": 9, "p": [1, 4, 1]},
        {"bits": 4, "M": 712, "K": 2048, "N": 2048, "kind": 11, "p": [1, 2, 64], "split": 1}]}))
    dev, rows = kernels.read_tuning(f)
    assert dev == DEV
    assert rows == [(4, 41, 1536, 6144, 3, 1, 2, 64, 3), (8, 50, 2048, 1024, 1, 8, 4, 2, 0),
                    (16, 1, 1024, 113664, 9, 1, 4, 1, 0), (4, 712, 2048, 2048, 11, 1, 2, 64, 1)]


@pytest.mark.parametrize("doc, says", [
    ("{not json", "cannot read"),
    ({"configs": []}, "'device'"),
    ({"device": DEV, "configs": [{"bits": 4, "M": 1, "K": 32, "N": 8, "kind": 1}]}, "configs[0]: needs the fields"),
    ({"device": DEV, "configs": [{"bits": 5, "M": 1, "K": 32, "N": 8, "kind": 1, "p": [2, 1, 1]}]}, "bits must be 4, 8 or 16"),
    ({"device": DEV, "configs": [{"bits": 16, "M": 1, "K": 32, "N": 8, "kind": 3, "p": [1, 1, 64]}]}, "kind 1 or 9"),
    ({"device": DEV, "configs": [{"bits": 4, "M": 0, "K": 32, "N": 8, "kind": 1, "p": [2, 1, 1]}]}, "positive"),
    ({"device": DEV, "configs": [{"bits": 4, "M": 1, "K": 32, "N": 8, "kind": 12, "p": [2, 1, 1]}]}, "kind 12"),
    ({"device": DEV, "configs": [{"bits": 8, "M": 1, "K": 32, "N": 8, "kind": 11, "p": [1, 2, 64]}]},
     "kind 11 (register-A wgmma) takes INT4 weights only"),
    ({"device": DEV, "configs": [{"bits": 4, "M": 300, "K": 512, "N": 8, "kind": 11, "p": [1, 2, 64], "split": 2}]},
     "kind 11 (the persistent register-A wgmma) takes no split"),
    ({"device": DEV, "configs": [{"bits": 8, "M": 1, "K": 32, "N": 8, "kind": 10, "p": [1, 1, 64]}]},
     "kind 10 (register-A wgmma) takes INT4 weights only"),
    ({"device": DEV, "configs": [{"bits": 4, "M": 1, "K": 32, "N": 8, "kind": 1, "p": [2, 1]}]}, "list of 3"),
    ({"device": DEV, "configs": [{"bits": 4, "M": 1.5, "K": 32, "N": 8, "kind": 1, "p": [2, 1, 1]}]}, "integers"),
    ({"device": DEV, "configs": [{"bits": 4, "M": 1, "K": 512, "N": 8, "kind": 1, "p": [2, 1, 1], "split": 4}]},
     "small-M kernel's split is p[2]"),
    ({"device": DEV, "configs": [{"bits": 16, "M": 1, "K": 512, "N": 8, "kind": 9, "p": [1, 4, 1], "split": 2}]},
     "'split' is the wgmma kinds'"),
])
def test_read_tuning_names_the_file_and_the_entry_at_fault(tmp_path, doc, says):
    f = tmp_path / "bad.json"
    f.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    with pytest.raises(KernelTuningError) as ex:
        kernels.read_tuning(f)
    assert str(f) in str(ex.value) and says in str(ex.value)


def test_tuning_files_follow_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv("FQ_KERNEL_TUNING", raising=False)
    assert kernels.tuning_files() == sorted(kernels.TUNING_DIR.glob("*.json"))
    monkeypatch.setenv("FQ_KERNEL_TUNING", "off")
    assert kernels.tuning_files() == []
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    monkeypatch.setenv("FQ_KERNEL_TUNING", f"{a}:{b}")
    assert kernels.tuning_files() == [a, b]


def test_the_shipped_tables_are_valid():
    for f in sorted(kernels.TUNING_DIR.glob("*.json")):
        dev, rows = kernels.read_tuning(f)
        assert dev and rows, f


def test_tuning_from_sweep_keeps_only_clear_wins_over_the_heuristic():
    sweep = [
        _rec(1, 9.0), _rec(3, 5.0, p=(1, 1, 64), split=4), _rec(7, 4.0, p=(1, 1, 64), split=6, err="refused"),
        _rec("auto", 9.1),
        # within min_gain of the heuristic: no entry
        _rec(1, 6.0, N=6144), _rec(3, 5.95, p=(1, 2, 64), N=6144), _rec("auto", 6.05, N=6144),
        # W8 of the first shape: the heuristic is already the fastest
        _rec(1, 7.0, bits=8), _rec("auto", 6.9, bits=8),
        # no heuristic timing (run cut short): no entry
        _rec(3, 1.0, K=6144),
    ]
    got = kb.tuning_from_sweep(sweep, min_gain=0.03)
    assert got == [{"bits": 4, "M": 41, "K": 1536, "N": 1536, "kind": 3, "p": [1, 1, 64], "split": 4,
                    "us": 5.0, "auto_us": 9.1, "shape": "n17.dit.o"}]


def test_write_tuning_merges_runs_and_refuses_another_device(tmp_path):
    f = tmp_path / "h100.json"
    e1 = {"bits": 4, "M": 41, "K": 1536, "N": 1536, "kind": 3, "p": [1, 1, 64], "split": 4}
    e2 = {"bits": 4, "M": 50, "K": 1024, "N": 2560, "kind": 1, "p": [8, 2, 2], "split": 0}
    kb.write_tuning(f, [e1], DEV, {"date": "d1"})
    e1b = dict(e1, split=6)
    doc = kb.write_tuning(f, [e2, e1b], DEV, {"date": "d2"})
    assert doc["configs"] == [e1b, e2] and [m["date"] for m in doc["measured"]] == ["d1", "d2"]
    dev, rows = kernels.read_tuning(f)
    assert dev == DEV and rows == [(4, 41, 1536, 1536, 3, 1, 1, 64, 6), (4, 50, 1024, 2560, 1, 8, 2, 2, 0)]
    with pytest.raises(ValueError, match="NVIDIA H200"):
        kb.write_tuning(f, [e2], "NVIDIA H200", {})


def test_tune_out_needs_a_sweep(tmp_path):
    with pytest.raises(SystemExit):
        kb.main(["--tune-out", str(tmp_path / "t.json")])


def test_output_mismatch_counts_every_differing_output():
    import torch
    ref = torch.tensor([[1.0, -0.0, 2.5]], dtype=torch.bfloat16)
    assert kb.output_mismatch(ref.clone(), ref) is None
    y = ref.clone()
    y[0, 2] = 2.515625  # one bfloat16 ulp away
    assert kb.output_mismatch(y, ref) == "1 of 3 outputs differ from fq.integer.integer_linear"
    y[0, 0] = float("nan")
    assert kb.output_mismatch(y, ref).startswith("2 of 3")
    assert "expected (1, 3)" in kb.output_mismatch(ref.float(), ref)


def test_sweep_summary_reads_the_best_per_kind_and_the_wrong_outputs():
    sweep = [_rec(1, 9.0), _rec(1, 8.0, p=(8, 4, 2)), _rec(9, 6.5), _rec(9, 3.0, err="wrong output: 1 of 5 outputs differ"),
             _rec(3, 7.0, p=(1, 1, 64), split=4), _rec(5, None, err="refused"), _rec("auto", 9.1),
             _rec(1, 5.0, bits=8), _rec("auto", 5.5, bits=8)]
    got = {(r["bits"]): r for r in kb.sweep_summary(sweep)}
    w4 = got[4]
    assert w4["auto_us"] == 9.1 and w4["best_us"] == 6.5 and w4["best"] == {"kind": 9, "p": [8, 2, 1], "split": 0}
    assert w4["best_per_kind"] == {"1": 8.0, "3": 7.0, "9": 6.5}
    assert w4["wrong"] == [{"kind": 9, "p": [8, 2, 1], "split": 0, "err": "wrong output: 1 of 5 outputs differ"}]
    assert got[8]["best_us"] == 5.0 and got[8]["wrong"] == []


def test_sweep_point_times_only_what_the_check_passes(monkeypatch):
    """The per-(shape, M, bits) step of both sweeps on CPU stand-ins: a candidate whose output the
    check refuses, or that raises, is recorded with its error and no time; the automatic choice is
    timed even when its check fails; every record is logged."""
    import torch
    monkeypatch.setattr(kb, "bench", lambda fn: float(fn().sum()))  # 'time' = the output's sum
    monkeypatch.setattr(torch.cuda, "synchronize", lambda *a: None)  # no device here
    weights = [torch.full((2,), float(i)) for i in range(kb.NCOPY)]
    good = lambda w: w + 1  # noqa: E731
    bad = lambda w: w - 100  # noqa: E731

    def boom(w):
        raise ValueError("refused: shared memory\nsecond line")

    logs = []
    base = {"shape": "t", "M": 1, "K": 32, "N": 2, "bits": 4}
    recs = kb.sweep_point(base, [({"kind": 1, "p": [2, 1, 1]}, good), ({"kind": 9, "p": [2, 1, 1]}, bad),
                                 ({"kind": 5, "p": [2, 2, 0], "split": 3}, boom)],
                          bad, weights, lambda y: None if bool((y >= 0).all()) else "negative", logs.append, "W4")
    assert [r["kind"] for r in recs] == [1, 9, 5, "auto"]
    assert recs[0]["us"] == pytest.approx(float((weights[1] + 1).sum())) and "err" not in recs[0]
    assert recs[1]["us"] is None and recs[1]["err"] == "wrong output: negative"
    assert recs[2]["us"] is None and recs[2]["err"] == "refused: shared memory" and recs[2]["split"] == 3
    assert recs[3]["us"] is not None and recs[3]["err"] == "wrong output: negative"
    assert sum(line.startswith("sweeprec ") for line in logs) == 4
    assert any("AUTOMATIC" in line for line in logs)
    assert any("2 configurations gave wrong outputs" in line for line in logs)  # the automatic one among them


@pytest.fixture
def fake_extension(tmp_path, monkeypatch):
    """fq.kernels with a stand-in extension: load_library does nothing and ``set_tuning`` replaces
    a device's table, refusing (as the C++ check does, naming the row) an entry with nt = 99; a
    fresh module state."""
    lib = tmp_path / "libfq_kernels.so"
    lib.write_bytes(b"")
    monkeypatch.setenv("FQ_KERNELS_LIB", str(lib))
    monkeypatch.setattr(kernels, "_state", {"loaded": False, "error": None, "path": None, "archs": None,
                                            "tuning_ok": False})
    monkeypatch.setattr(kernels.torch.ops, "load_library", lambda p: None)
    monkeypatch.setattr(kernels, "_register_fakes", lambda: None)
    tables = {}

    def set_tuning(dev, flat):
        rows = [tuple(flat[i:i + 9]) for i in range(0, len(flat), 9)]
        for i, r in enumerate(rows):
            if r[5] == 99:
                raise RuntimeError(f"fq::set_tuning: row {i} (bits {r[0]}): no such (nt, wr) instance\nC++ trace")
        tables[dev] = {r[:4]: r[4:] for r in rows}
        return len(tables[dev])

    monkeypatch.setattr(kernels.torch.ops, "fq", type("FakeFq", (), {"set_tuning": staticmethod(set_tuning)})())
    return tables


def test_a_bad_table_fails_every_load_until_it_is_fixed(tmp_path, monkeypatch, fake_extension):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    monkeypatch.setenv("FQ_KERNEL_TUNING", str(bad))
    for _ in range(2):  # not only the first call: the kernels never run without the table unnoticed
        with pytest.raises(KernelTuningError, match="bad.json"):
            kernels.load()
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"device": DEV, "configs": [
        {"bits": 4, "M": 41, "K": 1536, "N": 1536, "kind": 9, "p": [6, 2, 1]}]}))
    monkeypatch.setenv("FQ_KERNEL_TUNING", str(good))
    kernels.load()
    assert fake_extension[DEV] == {(4, 41, 1536, 1536): (9, 6, 2, 1, 0)}
    assert kernels.tuning_state()["entries"] == {DEV: 1}
    monkeypatch.setattr(kernels.torch.cuda, "is_available", lambda: True)
    for name, n in ((DEV, 1), ("NVIDIA H100 PCIe", 0)):
        monkeypatch.setattr(kernels.torch.cuda, "get_device_name", lambda *a, name=name: name)
        assert kernels.tuning_state()["device"] == name and kernels.tuning_state()["entries_for_device"] == n


def test_a_later_sweep_where_the_heuristic_wins_drops_the_entry(tmp_path):
    f = tmp_path / "t.json"
    first = [_rec(1, 5.0), _rec("auto", 9.0), _rec(1, 5.0, N=6144), _rec("auto", 9.0, N=6144)]
    kb.write_tuning(f, kb.tuning_from_sweep(first), DEV, {"date": "d1"}, swept=kb.swept_keys(first))
    assert [e["N"] for e in json.loads(f.read_text())["configs"]] == [1536, 6144]
    # N = 1536 again, now with the heuristic fastest; N = 6144 not swept (its entry stays);
    # a shape whose heuristic was not timed decides nothing
    later = [_rec(1, 5.0), _rec("auto", 4.0), _rec(1, 1.0, K=6144)]
    assert kb.swept_keys(later) == [[4, 41, 1536, 1536]]
    doc = kb.write_tuning(f, kb.tuning_from_sweep(later), DEV, {"date": "d2"}, swept=kb.swept_keys(later))
    assert [e["N"] for e in doc["configs"]] == [6144]
    assert doc["measured"][-1]["swept"] == [[4, 41, 1536, 1536]]


def _table(path, device, *entries):
    path.write_text(json.dumps({"device": device, "configs": [
        {"bits": 4, "M": m, "K": 1536, "N": 1536, "kind": 1, "p": [nt, 2, 1]} for m, nt in entries]}))
    return path


def test_two_entries_for_one_shape_are_refused_naming_both(tmp_path, fake_extension):
    """Within a file or across files: which one ran would depend on the order the files are read."""
    a = _table(tmp_path / "a.json", DEV, (41, 8))
    b = _table(tmp_path / "b.json", DEV, (16, 2), (41, 6))
    c = _table(tmp_path / "c.json", DEV, (41, 8), (41, 6))
    for files, second, first in (([a, b], f"{b}: configs[1]", f"{a}: configs[0]"),
                                 ([c], f"{c}: configs[1]", f"{c}: configs[0]")):
        with pytest.raises(KernelTuningError) as ex:
            kernels.install_tuning(files)
        msg = str(ex.value)
        assert msg.startswith(f"{second}: a second entry") and msg.endswith(f"(the first is {first})"), msg
        assert "bits 4, M 41, K 1536, N 1536" in msg, msg
    assert fake_extension == {}  # nothing installed
    # another device may hold the same shape
    assert kernels.install_tuning([a, _table(tmp_path / "d.json", "NVIDIA H200", (41, 6))]) == \
        {DEV: 1, "NVIDIA H200": 1}


def test_a_refused_table_leaves_every_device_as_it_was(tmp_path, fake_extension):
    """A row the extension refuses for one device restores the devices replaced before it."""
    h100, h200 = _table(tmp_path / "h100.json", DEV, (41, 8)), _table(tmp_path / "h200.json", "NVIDIA H200", (16, 2))
    assert kernels.install_tuning([h100, h200]) == {DEV: 1, "NVIDIA H200": 1}
    held = {d: dict(t) for d, t in fake_extension.items()}
    newer = _table(tmp_path / "h100-new.json", DEV, (41, 6), (50, 8))
    bad = _table(tmp_path / "h200-bad.json", "NVIDIA H200", (16, 2), (32, 99))
    with pytest.raises(KernelTuningError, match=r"h200-bad.json: configs\[1\]: fq::set_tuning: row 1"):
        kernels.install_tuning([newer, bad])  # the H100 table is replaced first (devices in name order)
    assert fake_extension == held
    assert kernels.tuning_state()["entries"] == {DEV: 1, "NVIDIA H200": 1}
    assert kernels.install_tuning([]) == {} and all(not t for t in fake_extension.values())


def test_tuning_under_heuristic_decides_against_today_s_choice():
    """After a dispatch rule changed: where the sweep timed today's choice, its time replaces the
    sweep's "auto" record; where it did not, nothing is decided (a table keeps its entry)."""
    sweep = [
        # the old heuristic took 9.0 us; today's choice (kind 10) was timed at 6.0, kind 3 at 5.0
        _rec(10, 6.0, p=(1, 2, 48)), _rec(3, 5.0, p=(1, 1, 64), split=4), _rec("auto", 9.0),
        # today's choice is the fastest (within min_gain of kind 1): decided, no entry
        _rec(10, 4.0, p=(1, 2, 48), N=6144), _rec(1, 3.95, N=6144), _rec("auto", 9.0, N=6144),
        # today's choice (unsplit kind 3) was timed with split 1, which is no split
        _rec(3, 8.0, p=(1, 1, 64), split=1, N=4608), _rec(1, 5.0, N=4608), _rec("auto", 8.1, N=4608),
        # today's choice was never timed: undecided
        _rec(1, 1.0, K=6144), _rec("auto", 9.0, K=6144),
        # W4A16 (bits 16): left to the W4A16 sweeps
        _rec(1, 1.0, bits=16), _rec("auto", 9.0, bits=16),
    ]
    asked = []

    def heuristic(bits, M, K, N):
        asked.append((bits, M, K, N))
        return (3, [1, 1, 64], 0) if N == 4608 else (10, [1, 2, 48], 0)
    entries, decided = kb.tuning_under_heuristic(sweep, heuristic, min_gain=0.03)
    assert decided == [[4, 41, 1536, 1536], [4, 41, 1536, 4608], [4, 41, 1536, 6144]]
    assert [(e["N"], e["kind"], e["us"], e["auto_us"]) for e in entries] == [(1536, 3, 5.0, 6.0), (4608, 1, 5.0, 8.0)]
    assert all(b in (4, 8) for b, *_ in asked)


def test_retune_table_takes_each_shape_from_its_newest_sweep(tmp_path):
    import importlib.util
    spec = importlib.util.spec_from_file_location("retune_table", kb.REPO / "tools" / "device" / "retune_table.py")
    rt = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rt)
    old = tmp_path / "old.json"
    new = tmp_path / "new.json"
    old.write_text(json.dumps({"device": DEV, "date": "2026-12-19", "sms": 132,
                               "sweep": [_rec(1, 9.0), _rec("auto", 9.0), _rec(1, 7.0, N=6144)]}))
    new.write_text(json.dumps({"device": DEV, "date": "2026-12-21", "sms": 132, "sweep": [_rec(1, 5.0)]}))
    recs, sms = rt.newest_records([new, old], DEV)  # the dates decide, not the order given
    assert sms == 132
    assert sorted((r["N"], r["kind"], r["us"]) for r in recs) == [(1536, 1, 5.0), (6144, 1, 7.0)]
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"device": "NVIDIA A100-SXM4-80GB", "sms": 108, "sweep": []}))
    with pytest.raises(ValueError, match="other.json"):
        rt.newest_records([new, other], DEV)


def test_tuning_gains_lists_each_entry_with_its_measured_speedup(tmp_path):
    """tuning_gains: one row per entry, in file order, its speedup the automatic choice's time over
    the entry's (None where a time is missing); a bad file is refused by read_tuning's check."""
    import random
    from fq.kernels import KernelTuningError, tuning_gains
    rng = random.Random()
    us, auto = rng.uniform(2, 50), rng.uniform(2, 50)
    doc = {"device": "NVIDIA H100 80GB HBM3", "configs": [
        {"bits": 4, "M": 167, "K": 2048, "N": 12288, "kind": 10, "p": [1, 3, 128], "split": 0, "us": us,
         "auto_us": auto, "shape": "2048x12288"},
        {"bits": 16, "M": 1, "K": 1536, "N": 3072, "kind": 9, "p": [1, 1, 1]}]}
    f = tmp_path / "t.json"
    f.write_text(json.dumps(doc))
    a, b = tuning_gains(f)
    assert (a["device"], a["bits"], a["M"], a["K"], a["N"], a["kind"], a["shape"]) == \
        ("NVIDIA H100 80GB HBM3", 4, 167, 2048, 12288, 10, "2048x12288")
    assert a["speedup"] == pytest.approx(auto / us)
    assert b["shape"] == "1536x3072" and b["us"] is None and b["speedup"] is None
    doc["configs"][0]["kind"] = 12
    f.write_text(json.dumps(doc))
    with pytest.raises(KernelTuningError, match=r"t\.json: configs\[0\]"):
        tuning_gains(f)
