"""Execute the kit's jupytext notebooks (``notebooks/NN_name.py``, percent format) with nbclient.

Each notebook's first code cell holds its parameters (tagged ``parameters``); the runner injects
a cell right after it with the tier and any overrides, executes the notebook in a fresh kernel
of *this* interpreter (a kernelspec written under the run dir, so nothing installed by hand is
needed), shows one progress line per notebook, and saves the executed ``.ipynb`` under
``<run dir>/notebooks/``. A failing notebook is saved as far as it ran, reported, and the
remaining notebooks still run; the exit status is non-zero if any failed.

Notebooks run side by side (``--jobs``, default up to 4 by the CPU count; each kernel is
single-threaded). They are independent except where a notebook's header says
``fq: after: [NN_name]`` (04 reuses 03's builds): it then starts once those have finished.
Each claim has one writer (:func:`fq.report.notebook_for`), so the records do not depend on
the order in which notebooks finish.

    python -m fq.notebook_runner --tier smoke            # every notebook
    python -m fq.notebook_runner --only 03 --only 04     # some of them
    python -m fq.notebook_runner --list
"""
from __future__ import annotations

import json
import os
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

__all__ = ["TIERS", "notebook_dir", "discover", "select", "runs_after", "load_notebook", "execute", "run_all",
           "default_jobs", "main"]

TIERS = ("smoke", "gpu", "full")
KERNEL_NAME = "fq-kit-python"


def notebook_dir() -> Path:
    from fq.report import repo_root
    return repo_root() / "notebooks"


def discover(directory: Path | None = None) -> list[Path]:
    """The ordered notebooks: ``NN_name.py`` files in ``notebooks/``."""
    d = Path(directory) if directory is not None else notebook_dir()
    return sorted(p for p in d.glob("[0-9][0-9]_*.py"))


def select(paths: Sequence[Path], only: Sequence[str] | None) -> list[Path]:
    """Notebooks matching ``only`` (number ``03``, full stem ``03_fidelity`` or a name part ``fidelity``)."""
    if not only:
        return list(paths)
    out = []
    for key in only:
        hits = [p for p in paths if _matches(p, key)]
        if not hits:
            names = ", ".join(p.stem for p in paths)
            raise SystemExit(f"--only {key}: no such notebook (have: {names})")
        out += [h for h in hits if h not in out]
    return sorted(out)


def _matches(p: Path, key: str) -> bool:
    num = p.stem.split("_", 1)[0]
    if key.isdigit():
        return num == key.zfill(2)
    return p.stem == key or key in p.stem


def runs_after(path: Path, known: Sequence[str] | None = None) -> tuple[str, ...]:
    """The notebooks that must finish before ``path`` starts: its header's ``fq: after:`` list.

    ``known`` (default: the notebooks beside it) are the names a dependency may take."""
    import jupytext
    after = jupytext.read(str(path)).metadata.get("fq", {}).get("after", [])
    if isinstance(after, str) or not all(isinstance(a, str) for a in after):
        raise ValueError(f"{path}: header field fq.after must be a list of notebook names, got {after!r}")
    names = set(known) if known is not None else {p.stem for p in discover(path.parent)}
    unknown = [a for a in after if a not in names]
    if unknown:
        raise ValueError(f"{path}: header field fq.after names {unknown}, not a notebook here "
                         f"(have: {', '.join(sorted(names))})")
    later = [a for a in after if a >= path.stem]
    if later:   # so that the numbered order alone is a valid order, and no cycle can form
        raise ValueError(f"{path}: header field fq.after names {later}; a notebook may only wait for "
                         f"notebooks numbered before it")
    return tuple(after)


def default_jobs() -> int:
    """Notebooks to run at once: one per CPU, at most 4 (each kernel runs one torch thread)."""
    return max(1, min(4, os.cpu_count() or 1))


def _literal(v) -> str:
    return repr(v)


def load_notebook(path: Path, params: dict | None = None):
    """Read a jupytext notebook and inject ``params`` after its parameters cell."""
    import jupytext
    import nbformat
    nb = jupytext.read(str(path))
    params = dict(params or {})
    idx = None
    for i, c in enumerate(nb.cells):
        if c.cell_type == "code" and "parameters" in c.get("metadata", {}).get("tags", []):
            idx = i
            break
    if idx is None:
        idx = next((i for i, c in enumerate(nb.cells) if c.cell_type == "code"), -1)
    if params:
        src = "# Parameters injected by fq.notebook_runner\n" + "\n".join(f"{k} = {_literal(v)}" for k, v in params.items())
        cell = nbformat.v4.new_code_cell(src, metadata={"tags": ["injected-parameters"]})
        nb.cells.insert(idx + 1, cell)
    nb.metadata["kernelspec"] = {"name": KERNEL_NAME, "display_name": "Python (fq kit)", "language": "python"}
    return nb


def _kernel_manager(run_dir: Path):
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager
    kd = run_dir / "kernels"
    spec_dir = kd / KERNEL_NAME
    spec_dir.mkdir(parents=True, exist_ok=True)
    tmp = spec_dir / f"kernel.json.{os.getpid()}.tmp"   # notebooks running side by side share the spec
    tmp.write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python (fq kit)", "language": "python"}, indent=1))
    tmp.replace(spec_dir / "kernel.json")
    ksm = KernelSpecManager(kernel_dirs=[str(kd)], ensure_native_kernel=False)
    return KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm)


@dataclass
class NotebookResult:
    name: str
    ok: bool
    seconds: float
    output: str
    error: str = ""
    tier: str = "smoke"
    cells: int = 0
    finished: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%S"))


def _first_error(nb) -> str:
    for c in nb.cells:
        for o in c.get("outputs", []):
            if o.get("output_type") == "error":
                return f"{o.get('ename')}: {o.get('evalue')}"
    return ""


def execute(path: Path, *, tier: str = "smoke", run_dir: Path | None = None, timeout: int = 900,
            params: dict | None = None, progress: bool = True) -> NotebookResult:
    """Execute one notebook; save ``<run dir>/notebooks/<name>.ipynb``; never raises on cell errors."""
    import nbformat
    from nbclient import NotebookClient
    from fq.report import repo_root, run_dir as default_run_dir
    rd = Path(run_dir) if run_dir is not None else default_run_dir()
    out_dir = rd / "notebooks"
    out_dir.mkdir(parents=True, exist_ok=True)
    name = path.stem
    nb = load_notebook(path, {"TIER": tier, **(params or {})})
    n_code = sum(1 for c in nb.cells if c.cell_type == "code")
    root = repo_root()
    env = dict(os.environ)
    env.update({"FQ_TIER": tier, "FQ_RUN_DIR": str(rd), "FQ_NOTEBOOK": name, "HF_HUB_OFFLINE": "1",
                "TRANSFORMERS_OFFLINE": "1", "PYTHONHASHSEED": "0", "TQDM_DISABLE": "1",
                "PYTHONPATH": os.pathsep.join([str(root)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))})
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(k, "1")
    done = [0]
    tty = progress and sys.stdout.isatty()

    def on_cell_executed(cell, cell_index, execute_reply):
        if cell.cell_type == "code":
            done[0] += 1
            if tty:
                print(f"\r    {name}: cell {done[0]}/{n_code}", end="", flush=True)

    client = NotebookClient(nb, timeout=timeout, km=_kernel_manager(rd), kernel_name=KERNEL_NAME,
                            resources={"metadata": {"path": str(root)}}, allow_errors=False,
                            on_cell_executed=on_cell_executed, record_timing=True)
    t0 = time.time()
    ok, err = True, ""
    log = open(out_dir / f"{name}.kernel.log", "wb")
    try:
        client.execute(env=env, cwd=str(root), stdout=log, stderr=log)
    except Exception as e:  # CellExecutionError, timeouts, dead kernels
        ok = False
        err = _first_error(nb) or f"{type(e).__name__}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
        if not _first_error(nb):
            err += "\n" + traceback.format_exc(limit=2)
    finally:
        log.close()
    dt = time.time() - t0
    if tty:
        print("\r", end="")
    out = out_dir / f"{name}.ipynb"
    nbformat.write(nb, str(out))
    return NotebookResult(name, ok, dt, str(out), err.strip(), tier, done[0])


def _update_status(rd: Path, results: list[NotebookResult], tier: str) -> Path:
    p = rd / "notebooks" / "status.json"
    old = {}
    if p.exists():
        try:
            old = {r["name"]: r for r in json.loads(p.read_text()).get("notebooks", [])}
        except (json.JSONDecodeError, KeyError, TypeError):
            old = {}
    for r in results:
        old[r.name] = asdict(r)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps({"tier": tier, "notebooks": [old[k] for k in sorted(old)]}, indent=1) + "\n")
    return p


def _execute_safely(path: Path, **kw) -> NotebookResult:
    """:func:`execute`, with anything it raises outside the cells turned into a failed result."""
    t0 = time.time()
    try:
        return execute(path, **kw)
    except Exception as e:
        return NotebookResult(path.stem, False, time.time() - t0, "", f"{type(e).__name__}: {e}",
                              kw.get("tier", "smoke"))


def run_all(tier: str = "smoke", only: Sequence[str] | None = None, run_dir: Path | None = None,
            timeout: int = 900, params: dict | None = None, fresh: bool | None = None,
            jobs: int | None = None, directory: Path | None = None) -> list[NotebookResult]:
    """Execute the selected notebooks, ``jobs`` at a time (default :func:`default_jobs`), each
    after the notebooks its header names (:func:`runs_after`); one line as each starts and ends.

    ``fresh`` (default: when every notebook runs) first clears earlier claim records and
    statuses from the run dir, so the report reflects this invocation only. ``directory``
    holds the notebooks (default :func:`notebook_dir`). Returns the results in notebook order.
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    import multiprocessing
    from fq.report import run_dir as default_run_dir
    if tier not in TIERS:
        raise SystemExit(f"unknown tier {tier!r}; choose one of {TIERS}")
    jobs = default_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise SystemExit(f"jobs must be at least 1, got {jobs}")
    rd = Path(run_dir) if run_dir is not None else default_run_dir()
    every = discover(directory)
    paths = select(every, only)
    if fresh is None:
        fresh = not only
    if fresh:
        for sub in ("claims", "analogues"):
            for f in (rd / sub).glob("*.json"):
                f.unlink()
        st = rd / "notebooks" / "status.json"
        if st.exists():
            st.unlink()
    selected = {p.stem for p in paths}
    # a dependency outside the selection ran earlier (or not at all): nothing to wait for
    waits = {p.stem: [a for a in runs_after(p, [q.stem for q in every]) if a in selected] for p in paths}
    kw = {"tier": tier, "run_dir": rd, "timeout": timeout, "params": params}
    total, number = len(paths), {p.stem: i for i, p in enumerate(paths, 1)}
    done: dict[str, NotebookResult] = {}
    pending = list(paths)
    t_all = time.time()

    def started(p: Path) -> None:
        print(f"[{number[p.stem]}/{total}] {p.stem} ...", flush=True)

    def finished(r: NotebookResult) -> None:
        done[r.name] = r
        mark = "ok" if r.ok else "FAILED"
        print(f"[{number[r.name]}/{total}] {r.name}: {mark} in {r.seconds:.1f} s ({r.cells} cells) -> {r.output}",
              flush=True)
        if not r.ok:
            print("      " + r.error.replace("\n", "\n      "), flush=True)
        _update_status(rd, [done[p.stem] for p in paths if p.stem in done], tier)

    if jobs == 1 or total <= 1:
        for p in pending:          # in order, so every dependency has finished before its dependant
            started(p)
            finished(_execute_safely(p, **kw))
    else:
        # spawn, not fork: the caller may hold torch's threads; the workers only drive kernels
        with ProcessPoolExecutor(max_workers=min(jobs, total), mp_context=multiprocessing.get_context("spawn")) as pool:
            running = {}
            awaited = {a for w in waits.values() for a in w}
            while pending or running:
                ready = [p for p in pending if all(a in done for a in waits[p.stem])]
                # notebooks that others wait for first: they start the longest chains
                for p in sorted(ready, key=lambda p: p.stem not in awaited):
                    if len(running) >= jobs:
                        break
                    pending.remove(p)
                    started(p)
                    try:
                        running[pool.submit(_execute_safely, p, progress=False, **kw)] = p
                    except RuntimeError as e:  # the pool broke when a worker died
                        finished(NotebookResult(p.stem, False, 0.0, "", f"{type(e).__name__}: {e}", tier))
                if not running:
                    continue
                ended, _ = wait(running, return_when=FIRST_COMPLETED)
                for f in ended:
                    p = running.pop(f)
                    try:
                        r = f.result()
                    except Exception as e:  # the worker process itself died
                        r = NotebookResult(p.stem, False, 0.0, "", f"{type(e).__name__}: {e}", tier)
                    finished(r)
    results = [done[p.stem] for p in paths]
    print(f"notebooks: {sum(r.ok for r in results)}/{total} ok in {time.time() - t_all:.1f} s"
          f" ({min(jobs, total)} at a time)", flush=True)
    return results


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m fq.notebook_runner", description=__doc__.split("\n\n")[0])
    ap.add_argument("--tier", default="smoke", choices=TIERS)
    ap.add_argument("--only", action="append", default=None, help="notebook number or name (repeatable)")
    ap.add_argument("--run-dir", type=Path, default=None)
    ap.add_argument("--timeout", type=int, default=900, help="seconds per cell")
    ap.add_argument("--jobs", type=int, default=None,
                    help=f"notebooks run at once (default {default_jobs()} here: one per CPU, at most 4)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="override a notebook parameter (VALUE is a Python literal)")
    ap.add_argument("--report", action="store_true", help="write the claim report afterwards")
    ap.add_argument("--list", action="store_true")
    a = ap.parse_args(argv)
    if a.list:
        for p in discover():
            print(p.stem)
        return 0
    import ast
    params = {}
    for kv in a.param:
        k, _, v = kv.partition("=")
        try:
            params[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            params[k] = v
    if a.run_dir is not None:
        os.environ["FQ_RUN_DIR"] = str(a.run_dir.resolve())
    os.environ["FQ_TIER"] = a.tier
    results = run_all(a.tier, a.only, a.run_dir, a.timeout, params, jobs=a.jobs)
    if a.report:
        from fq.report import main as report_main
        report_main(([] if a.run_dir is None else ["--run-dir", str(a.run_dir)]) + ["--tier", a.tier])
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
