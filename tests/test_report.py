"""The reporting layer: claim records and statuses (fq.report), LaTeX fragments (fq.latex),
figures (fq.figures) and the notebook runner (fq.notebook_runner)."""
import json
import math
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from fq import figures, latex, notebook_runner, report
from fq.reported import load_reported

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def run_dir(tmp_path, monkeypatch):
    d = tmp_path / "run"
    monkeypatch.setenv("FQ_RUN_DIR", str(d))
    monkeypatch.setenv("FQ_NOTEBOOK", "test")
    monkeypatch.setenv("FQ_LATEX_DIR", str(tmp_path / "tex"))
    monkeypatch.setenv("FQ_FIGURES_DIR", str(tmp_path / "fig"))
    return d


# ---------------------------------------------------------------------------- fq.report

def test_record_claim_statuses(run_dir):
    c = load_reported()["tab_simpler.mean.bf16"]  # printed 62.2
    assert report.record_claim(c.id, 62.2143, how="recomputed")["status"] == "reproduced"
    assert report.record_claim(c.id, 62.26, how="recomputed")["status"] == "differs"  # no widened tolerance
    # measured percentages get the stated +-3 points
    assert report.record_claim(c.id, 64.0, how="measured")["status"] == "within tolerance"
    assert report.record_claim(c.id, 66.0, how="measured")["status"] == "differs"
    rec = json.loads((run_dir / "claims" / f"{c.id}.json").read_text())
    assert rec["value"] == 66.0 and rec["notebook"] == "test" and rec["how"] == "measured"


def test_bounds_and_explicit_tolerance(run_dir):
    assert report.record_claim("tab_ablation.modelopt_per_tensor_vs_bf16.n1_6.mcnemar_p", 2e-4,
                               how="recomputed")["status"] == "reproduced"  # p < 0.001
    assert report.record_claim("tab_ablation.modelopt_per_tensor_vs_bf16.n1_6.mcnemar_p", 0.01,
                               how="recomputed")["status"] == "differs"
    assert report.record_claim("text_latency.orin.n1_7.fq_w4a4_ms", 125.0, how="measured",
                               tolerance=10)["status"] == "within tolerance"


def test_unknown_claim_and_bad_how(run_dir):
    with pytest.raises(KeyError, match="did you mean"):
        report.record_claim("tab_simpler.mean.bf61", 1.0)
    with pytest.raises(ValueError, match="how must be one of"):
        report.record_claim("tab_simpler.mean.bf16", 62.2, how="guessed")
    with pytest.raises(ValueError, match="needs a reason"):
        report.record_not_run("tab_simpler.mean.bf16", "")


def test_recomputed_claims_of_a_source_are_reproduced(run_dir):
    rows = report.record_recomputed(source="tab:simpler")
    assert len(rows) == 4 and all(r["status"] == "reproduced" for r in rows)


def test_collect_explains_missing_records(run_dir):
    report.record_not_run("tab_success.fq_w4a4.n1_7", "needs LIBERO")
    rows = {r["id"]: r for r in report.collect()}
    assert rows["tab_success.fq_w4a4.n1_7"]["status"] == "not run here: needs LIBERO"
    assert rows["tab_simpler.mean.bf16"]["status"] == "not run here: notebook 07_simplerenv was not run in this invocation"
    assert len(rows) == len(load_reported())


def test_analogues_never_count_as_reproduced(run_dir):
    report.record_analogue("x.minilm", 0.95, model="all-MiniLM-L6-v2", claim_id="text_accuracy.p2.min_cos.n1_6.fq_w4a4")
    rows = {r["id"]: r for r in report.collect()}
    r = rows["text_accuracy.p2.min_cos.n1_6.fq_w4a4"]
    assert r["status"].startswith("not run here") and r["analogues"][0]["value"] == 0.95


def test_recorded_results_are_used(run_dir, tmp_path):
    res = tmp_path / "results" / "bench"
    res.mkdir(parents=True)
    (res / "a.json").write_text(json.dumps({"device": "H100", "date": "2026-12-13", "commit": "abc",
                                            "claims": {"text_latency.orin.n1_7.fq_w4a4_ms": 119.2}}))
    (res / "b.json").write_text(json.dumps({"claims": [{"id": "text_latency.orin.n1_7.fq_w8a8_ms", "value": 150}]}))
    (res / "c.json").write_text("not json")
    rows = report.record_recorded(["text_latency.orin.n1_7.fq_w4a4_ms", "text_latency.orin.n1_7.fq_w8a8_ms",
                                   "text_latency.orin.n1_7.trt_float_ms"], reason_if_missing="no engine",
                                  results=tmp_path / "results")
    assert rows["text_latency.orin.n1_7.fq_w4a4_ms"]["status"] == "reproduced"
    assert "H100" in rows["text_latency.orin.n1_7.fq_w4a4_ms"]["evidence"]
    assert rows["text_latency.orin.n1_7.fq_w8a8_ms"]["status"] == "differs"  # 150 vs 127, beyond 10%
    assert rows["text_latency.orin.n1_7.trt_float_ms"]["status"] == "not run here: no engine"


def test_manifest_settings():
    assert report.manifest_value("protocols/P3.json#parameters.seed") == 7
    assert report.manifest_value("protocols/P3.json#parameters.suites|len") == 4
    with pytest.raises(ValueError, match="unknown operation"):
        report.manifest_value("protocols/P3.json#parameters.suites|sum")


def test_write_report(run_dir):
    report.record_recomputed(source="tab:robot")
    report.record_not_run("tab_success.fq_w4a4.n1_7", "needs LIBERO | and a GPU")
    report.record_analogue("a.b", 0.5, model="m", claim_id="tab_success.fq_w4a4.n1_7", note="x")
    paths = report.write_report()
    md = paths["md"].read_text()
    n = len(load_reported())
    assert f"{n} claims of the paper" in md and "(5 recomputed)" in md
    assert md.count("\n| `") == n  # one row per claim
    assert "needs LIBERO \\| and a GPU" in md  # table cells are escaped
    assert "<table>" in paths["html"].read_text()
    doc = json.loads(paths["json"].read_text())
    assert doc["counts"]["total"] == n and len(doc["claims"]) == n
    latex.check_balanced(paths["tex"].read_text())
    assert paths["tex"].parent == Path(report.run_dir()).parent / "tex"


def test_report_cli(run_dir):
    out = subprocess.run([sys.executable, "-m", "fq.report", "--run-dir", str(run_dir)], capture_output=True,
                         text=True, cwd=REPO, check=True).stdout
    assert "not run here" in out and (run_dir / "report.md").exists()


# ---------------------------------------------------------------------------- fq.latex

def test_escape_and_format():
    assert latex.escape("a_b & 50% #1 {x}") == r"a\_b \& 50\% \#1 \{x\}"
    assert latex.escape("π0.5 ≤ 3×") == r"$\pi$0.5 $\le$ 3$\times$"
    assert latex.escape(latex.Raw(r"\textbf{x}")) == r"\textbf{x}"
    assert latex.format_here(62.2143, "62.2") == "62.21"
    assert latex.format_here(0.99971, ".9997") == ".99971"
    assert latex.format_here(10.0, "+10") == "+10.0"
    assert latex.format_here(None, "1") == "--"


def test_check_balanced():
    latex.check_balanced(r"\begin{table}{a}\end{table} % } not counted")
    with pytest.raises(ValueError, match="unclosed"):
        latex.check_balanced(r"\begin{table}{")
    with pytest.raises(ValueError, match="does not close"):
        latex.check_balanced(r"\begin{table}\end{tabular}")


def test_claim_grid_side_by_side(run_dir):
    report.record_recomputed(source="tab:simpler")
    grid, cols = latex.source_grid("tab:simpler")
    assert cols == ["BF16", "FQ W8A8", "FQ W4A4", "FQ W4A4 + o/d INT8"] and grid[-1][0] == "Mean"
    tex = latex.claim_grid(grid, cols, row_header="Task", caption="π test", label="gen:x")
    latex.check_balanced(tex)
    assert r"\emph{paper}" in tex and "62.21" in tex and r"\textbf{92.5}" in tex and r"$\pi$ test" in tex
    assert tex.count(r" \\") >= len(grid) + 2
    p = latex.write_fragment(tex, "tab_x")
    assert p.read_text().startswith("% generated by test")


def test_side_by_side_validates_shapes():
    with pytest.raises(ValueError, match="cells for 2 columns"):
        latex.side_by_side([("r", [latex.Cell("1")])], ["a", "b"])
    with pytest.raises(ValueError, match="fragment name"):
        latex.write_fragment("x", "bad name")


# ---------------------------------------------------------------------------- fq.figures

def test_figures_save_svg_and_pdf(run_dir):
    df = pd.DataFrame({"task": ["a", "a", "b", "b"], "method": ["FQ W4A4", "BF16", "FQ W4A4", "BF16"],
                       "source": ["paper", "here", "paper", "paper"], "SR": [50.0, 49.0, 70.0, 60.0]})
    ch = figures.stack_panels([
        figures.grouped_bars(df, x="task", y="SR", color="method", log=True),
        figures.paper_vs_here(df, x="task", y="SR", color="method"),
        figures.row_panel([figures.heatmap([[1, -2], [3, 4]], "M"), "=", figures.hex_table([["0F", "A1"]])]),
    ])
    paths = figures.save(ch, "t", png=True)
    assert paths["svg"].read_text().lstrip().startswith("<svg")
    assert paths["pdf"].read_bytes()[:4] == b"%PDF" and paths["png"].read_bytes()[:4] == b"\x89PNG"
    assert paths["svg"].parent == Path(report.run_dir()).parent / "fig"


def test_figures_keep_a_pdf_whose_spec_is_unchanged(tmp_path):
    df = pd.DataFrame({"task": ["a", "b"], "method": ["FQ W4A4", "BF16"], "SR": [50.0, 70.0]})
    first = figures.save(figures.grouped_bars(df, x="task", y="SR", color="method"), "k", tmp_path)
    svg = first["svg"].read_text()
    assert svg.lstrip().startswith("<svg") and "</svg>" in svg
    marker = b"%PDF- kept, not rewritten"
    first["pdf"].write_bytes(marker)  # stands for the bytes of an earlier process's render
    again = figures.save(figures.grouped_bars(df, x="task", y="SR", color="method"), "k", tmp_path)
    assert again["pdf"].read_bytes() == marker and again["svg"].read_text() == svg
    df.loc[0, "SR"] = 20.0  # new data: both files are rewritten
    changed = figures.save(figures.grouped_bars(df, x="task", y="SR", color="method"), "k", tmp_path)
    assert changed["pdf"].read_bytes()[:4] == b"%PDF" and changed["pdf"].read_bytes() != marker
    assert changed["svg"].read_text() != svg
    changed["pdf"].unlink()  # a missing PDF is written even where the spec is unchanged
    figures.save(figures.grouped_bars(df, x="task", y="SR", color="method"), "k", tmp_path)
    assert changed["pdf"].read_bytes()[:4] == b"%PDF"


def test_spec_digest_sees_data_and_ignores_key_order():
    spec = {"mark": "bar", "data": {"values": [{"x": 1, "y": 2.0}]}}
    same = {"data": {"values": [{"y": 2.0, "x": 1}]}, "mark": "bar"}
    assert figures.spec_digest(spec) == figures.spec_digest(same)
    other = {"mark": "bar", "data": {"values": [{"x": 1, "y": 2.5}]}}
    assert figures.spec_digest(other) != figures.spec_digest(spec)


def test_stacked_bars_print_each_total_and_keep_the_part_order():
    df = pd.DataFrame({"run": ["r"] * 4, "arm": ["eager", "eager", "W4A4", "W4A4"],
                       "component": ["prefix", "steps", "prefix", "steps"], "ms": [1.3, 2.5, 0.5, 0.75]})
    ch = figures.stacked_bars(df, x="arm", y="ms", color="component", column="run", color_order=["steps", "prefix"],
                              total_fmt=".2f")
    svg = figures.to_svg(ch)
    assert "3.80" in svg and "1.25" in svg  # the two totals (no part is labelled)
    spec = ch.to_dict()
    parts = {row["component"]: row["_part"] for row in spec["datasets"][next(iter(spec["datasets"]))]}
    assert parts == {"steps": 0, "prefix": 1}


def test_stacked_bars_facets_show_each_run_alone():
    """Two runs: each panel stacks its own rows only (every total is one run's, none the sum)."""
    df = pd.DataFrame({"run": ["A"] * 4 + ["B"] * 4, "arm": ["eager", "eager", "W4A4", "W4A4"] * 2,
                       "component": ["prefix", "steps"] * 4, "ms": [1.3, 2.5, 0.5, 0.75, 6.0, 4.0, 2.0, 3.0]})
    svg = figures.to_svg(figures.stacked_bars(df, x="arm", y="ms", color="component", column="run", total_fmt=".2f"))
    for total in ("3.80", "1.25", "10.00", "5.00"):
        assert total in svg, total
    assert "13.80" not in svg and "6.25" not in svg


def test_method_colours_are_fixed():
    s = figures.method_scale(["FQ W4A4", "something", "BF16 PyTorch"])
    assert s.range[0] == figures.METHOD_COLORS["FQ W4A4"] and s.range[2] == figures.METHOD_COLORS["BF16 PyTorch"]


def test_no_matplotlib_anywhere():
    for p in list((REPO / "fq").rglob("*.py")) + list((REPO / "notebooks").glob("*.py")):
        text = p.read_text()
        assert "import matplotlib" not in text and "from matplotlib" not in text, p


# ---------------------------------------------------------------------------- fq.notebook_runner

NB_OK = '''# %% [markdown]
# # test
# %% tags=["parameters"]
TIER = "smoke"
X = 1
# %%
from fq import report
assert X == 2, X
report.record_claim("tab_simpler.mean.bf16", 62.2, how="recomputed")
print("tier", TIER)
'''
NB_FAIL = '''# %% tags=["parameters"]
TIER = "smoke"
# %%
raise RuntimeError("boom in a cell")
'''


def test_select_notebooks():
    paths = notebook_runner.discover()
    assert [p.stem[:2] for p in paths] == sorted(p.stem[:2] for p in paths) and len(paths) >= 10
    assert [p.stem for p in notebook_runner.select(paths, ["3"])] == ["03_fidelity"]
    assert [p.stem for p in notebook_runner.select(paths, ["ablations", "00"])] == ["00_environment", "04_ablations"]
    with pytest.raises(SystemExit, match="no such notebook"):
        notebook_runner.select(paths, ["99"])


def test_parameters_are_injected(tmp_path):
    p = tmp_path / "01_t.py"
    p.write_text(NB_OK)
    nb = notebook_runner.load_notebook(p, {"TIER": "gpu", "X": 2})
    tags = [c.metadata.get("tags", []) for c in nb.cells]
    i = tags.index(["parameters"])
    assert tags[i + 1] == ["injected-parameters"] and "X = 2" in nb.cells[i + 1].source


@pytest.mark.slow
def test_execute_ok_and_failing_notebooks(tmp_path, run_dir):
    ok, bad = tmp_path / "01_ok.py", tmp_path / "02_bad.py"
    ok.write_text(NB_OK)
    bad.write_text(NB_FAIL)
    r = notebook_runner.execute(ok, tier="smoke", run_dir=run_dir, params={"X": 2}, timeout=120)
    assert r.ok, r.error
    assert (run_dir / "notebooks" / "01_ok.ipynb").exists()
    rec = json.loads((run_dir / "claims" / "tab_simpler.mean.bf16.json").read_text())
    assert rec["notebook"] == "01_ok" and rec["tier"] == "smoke"
    r = notebook_runner.execute(bad, tier="smoke", run_dir=run_dir, timeout=120)
    assert not r.ok and "boom in a cell" in r.error
    assert (run_dir / "notebooks" / "02_bad.ipynb").exists()


def test_notebook_claims_partition_the_claims_among_the_notebooks():
    """Every claim belongs to exactly one existing notebook, and the robot limitations go to 08."""
    names = [p.stem for p in notebook_runner.discover()]
    per = {n: report.notebook_claims(n) for n in names}
    ids = [c.id for cs in per.values() for c in cs]
    all_ids = [c.id for c in load_reported()]
    assert len(ids) == len(set(ids)) and set(ids) == set(all_ids)
    assert all(c.source in ("tab:simpler", "sec:accuracy/simplerenv") for c in per["07_simplerenv"])
    robot_threats = [c for c in per["08_real_robot"] if c.source == "sec:threats"]
    assert robot_threats and all(c.id.startswith("text_limitations.") for c in robot_threats)
    assert not any(c.id.startswith("text_limitations.robot.") for c in per["06_libero"])


def test_a_kit_notebook_records_only_its_own_claims(run_dir, monkeypatch):
    """Notebooks run side by side, so a claim has one writer: the notebook notebook_for names."""
    cid = "tab_sota.n1_7.fq_w4a4.avg"
    assert report.notebook_for(load_reported()[cid]) == "06_libero"
    monkeypatch.setenv("FQ_NOTEBOOK", "09_teaser")
    with pytest.raises(ValueError, match="recorded by notebook 06_libero, not 09_teaser"):
        report.record_claim(cid, 95.0, how="measured")
    assert not (run_dir / "claims" / f"{cid}.json").exists()
    for nb in ("06_libero", "my_scratch"):    # the owner, and a notebook that is not the kit's
        monkeypatch.setenv("FQ_NOTEBOOK", nb)
        assert report.record_claim(cid, 95.0, how="measured")["notebook"] == nb


def _header(after: str | None) -> str:
    return f"# ---\n# jupyter:\n#   fq:\n#     after: {after}\n# ---\n\n" if after else ""


def test_runs_after_reads_the_header_and_names_the_bad_field(tmp_path):
    nbs = notebook_runner.discover()
    waits = {p.stem: notebook_runner.runs_after(p) for p in nbs}
    assert waits["04_ablations"] == ("03_fidelity",)        # it reuses notebook 03's builds
    assert all(all(a < n for a in w) for n, w in waits.items())
    for name in ("01_a", "03_e"):
        (tmp_path / f"{name}.py").write_text(NB_FAIL)
    assert notebook_runner.runs_after(tmp_path / "01_a.py") == ()
    for name, after, match in [("02_b", "[01_a]", None), ("02_c", "[09_none]", "not a notebook here"),
                               ("02_d", "[03_e]", "numbered before it"), ("02_f", "01_a", "must be a list"),
                               ("03_e", "[03_e]", "numbered before it")]:
        p = tmp_path / f"{name}.py"
        p.write_text(_header(after) + NB_FAIL)
        if match is None:
            assert notebook_runner.runs_after(p) == ("01_a",)
        else:
            with pytest.raises(ValueError, match=match) as e:
                notebook_runner.runs_after(p)
            assert str(p) in str(e.value) and "fq.after" in str(e.value)


# 01 waits for a file 03 writes (so it can finish only when the two run side by side, unless told not to
# wait); 02 waits for 01 by its header and checks 01's marker; 03 writes its file and then fails.
NB_PEER = '''# %% tags=["parameters"]
TIER = "smoke"
WAIT_FOR_PEER = True
# %%
import os, time
from pathlib import Path
rd = Path(os.environ["FQ_RUN_DIR"])
t0 = time.time()
while WAIT_FOR_PEER and not (rd / "03.started").exists():
    assert time.time() - t0 < 120, "03_free never ran beside 01_first"
    time.sleep(0.05)
(rd / "01.done").write_text("1")
'''
NB_AFTER = '''# %% tags=["parameters"]
TIER = "smoke"
# %%
import os
from pathlib import Path
assert (Path(os.environ["FQ_RUN_DIR"]) / "01.done").exists(), "started before 01_first finished"
'''
NB_FREE = '''# %% tags=["parameters"]
TIER = "smoke"
# %%
import os
from pathlib import Path
(Path(os.environ["FQ_RUN_DIR"]) / "03.started").write_text("1")
raise RuntimeError("03 fails on purpose")
'''


@pytest.mark.slow
@pytest.mark.parametrize("jobs", [2, 1])
def test_run_all_side_by_side_keeps_the_header_order(tmp_path, run_dir, jobs, capsys):
    d = tmp_path / "nbs"
    d.mkdir()
    (d / "01_first.py").write_text(_header(None) + NB_PEER)
    (d / "02_after.py").write_text(_header("[01_first]") + NB_AFTER)
    (d / "03_free.py").write_text(_header(None) + NB_FREE)
    params = {"WAIT_FOR_PEER": jobs > 1}
    results = notebook_runner.run_all("smoke", run_dir=run_dir, timeout=180, jobs=jobs, directory=d, params=params)
    assert [r.name for r in results] == ["01_first", "02_after", "03_free"]
    assert [r.ok for r in results] == [True, True, False], [r.error for r in results]
    assert "03 fails on purpose" in results[2].error
    status = json.loads((run_dir / "notebooks" / "status.json").read_text())
    assert [(n["name"], n["ok"]) for n in status["notebooks"]] == [(r.name, r.ok) for r in results]
    out = capsys.readouterr().out
    assert f"notebooks: 2/3 ok in" in out and f"({jobs} at a time)" in out
    if jobs == 1:    # in numbered order
        assert out.index("01_first: ok") < out.index("[2/3] 02_after ...") < out.index("[3/3] 03_free ...")
