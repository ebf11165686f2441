# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python (fq kit)
#     language: python
#     name: fq-kit-python
# ---

# %% [markdown]
# # 05 · Latency and memory (Fig. latency, Storage)
#
# The paper times TensorRT engines with its plugins on an RTX 4070 Ti SUPER and a Jetson AGX Orin.
# Neither is here, so its latency and storage numbers are listed as not run here unless a recorded
# result states them; one difference of two printed latencies is recomputed.
#
# What this notebook measures:
# - **storage** of the quantized projections (packed codes + scales + bias) for W8A8, W4A4 and
#   W4A4 + o/d INT8 on the embedded MiniLM (``fq.recipe.weight_storage``), beside the paper's
#   N1.6 ratios (a different model);
# - **latency**, when the GPU tier has run ``python -m fq.bench policy`` (results under
#   ``results/bench/``): the kit's kernels inside full-size lerobot policies, with
#   ``torch.compile`` BF16 as the float engine. Another device and another float engine than the
#   paper's, so these are shown beside the paper's values, not as their reproduction.

# %% tags=["parameters"]
TIER = "smoke"
THREADS = 1                    # torch CPU threads (1 is fastest on a shared 2-core machine)
STORAGE_PRESETS = ["fq_w8a8", "fq_w4a4", "fq_w4a4_od8"]
BENCH_GLOB = "results/bench/policy-*.json"
KERNEL_BENCH_GLOB = "results/bench/kernels-*.json"
OVERHEAD_GLOB = "results/bench/overhead-*-cpu-*.json"   # python -m fq.bench overhead (CPU, full depth, all guards)
GRAPH_LAUNCH_GLOB = "results/bench/graph-launch-*.json"  # python -m fq.bench graph_launch (GPU)
OVERHEAD_LABEL = {"compiled_bf16": "compiled BF16", "fq_w8a8": "FQ W8A8", "fq_w4a4": "FQ W4A4"}  # torch.compile, not TRT
KERNEL_M = 16                   # token count shown for the GEMM-level speedups (batch-1 action expert scale)
ARM_LABEL = {"eager_bf16": "BF16 PyTorch", "compiled_bf16": "TRT BF16", "fq_w8a8": "FQ W8A8", "fq_w4a4": "FQ W4A4",
             "fq_w4a4_od8": "FQ W4A4 + o/d INT8"}
TABLE_PRECISION = {4: "FQ W4A4", 8: "FQ W8A8", 16: "W4A16 (modulation)"}  # a table entry's bits
PNG_PREVIEW = False

# %%
import copy
import dataclasses
import glob
import json
import math
import re
from pathlib import Path

import pandas as pd
import torch

from fq import figures, kernels, latex, report
from fq.bench.policy import run_variants
from fq.adapters.minilm import batches, load_minilm, load_sentences, minilm_sites, run_forward
from fq.model import calibrate, quantize_model
from fq.presets import load_preset
from fq.recipe import weight_storage
from fq.reported import load_reported

torch.set_num_threads(THREADS)
claims = load_reported()
root = report.repo_root()

# %% [markdown]
# ## The paper's latency and storage claims

# %%
lat_sources = ("fig:latency", "sec:latency/beyond", "sec:latency/cost", "sec:latency/storage")
recomputed = report.record_recomputed(source="sec:latency/cost")
done = {r["claim_id"] for r in recomputed}
rest = [c.id for c in claims if c.source in lat_sources and c.id not in done]
report.record_recorded(rest, reason_if_missing="needs the paper's TensorRT engines and plugins on an RTX 4070 Ti SUPER "
                                               "and a Jetson AGX Orin (not on this machine)")
report.claim_rows(source=lat_sources)[["id", "printed", "value", "how", "status"]]

# %% [markdown]
# ## Storage of the quantized projections, measured on MiniLM
# Storage depends only on shapes and bit widths, so the weights are rounded by RTN here (the same
# bytes as GPTQ).

# %%
tok, fmodel = load_minilm(torch.float32)
cal, _ = load_sentences()
specs = minilm_sites(fmodel)
stats = calibrate(fmodel, specs, run_forward(fmodel), batches(tok, cal[:16]))
storage = {}
for name in STORAGE_PRESETS:
    p = load_preset(name)
    fast = dataclasses.replace(p, overrides=tuple(p.overrides) + ({"match": {}, "set": {"method": "rtn", "clip_ratio": 1.0}},))
    qmodel = copy.deepcopy(fmodel)
    qs = quantize_model(qmodel, minilm_sites(qmodel), stats, fast.config_for, backend="reference")
    storage[name] = weight_storage(qmodel, qs)
st = pd.DataFrame(storage).T
st

# %%
paper_mb = {"TRT BF16": claims["text_latency.storage.n1_6.weights.trt_float"].value,
            "FQ W8A8": claims["text_latency.storage.n1_6.weights.fq_w8a8"].value,
            "FQ W4A4": claims["text_latency.storage.n1_6.weights.fq_w4a4"].value,
            "FQ W4A4 + o/d INT8": claims["text_latency.storage.n1_6.weights.fq_w4a4_od_int8"].value}
bf16_minilm = storage["fq_w8a8"]["whole_model_bf16_MB"]
here_mb = {"TRT BF16": bf16_minilm, "FQ W8A8": storage["fq_w8a8"]["whole_model_MB"],
           "FQ W4A4": storage["fq_w4a4"]["whole_model_MB"], "FQ W4A4 + o/d INT8": storage["fq_w4a4_od8"]["whole_model_MB"]}
stor = pd.DataFrame([{"method": m, "paper N1.6 MB": paper_mb[m], "paper ratio to float": paper_mb[m] / paper_mb["TRT BF16"],
                      "MiniLM MB (here)": here_mb[m], "MiniLM ratio to BF16 (here)": here_mb[m] / bf16_minilm}
                     for m in paper_mb])
stor

# %%
for name, label in (("fq_w8a8", "fq_w8a8"), ("fq_w4a4", "fq_w4a4"), ("fq_w4a4_od8", "fq_w4a4_od_int8")):
    report.record_analogue(f"storage.minilm.{name}.whole_model_ratio_to_bf16", here_mb[ARM_LABEL[name]] / bf16_minilm,
                           model="all-MiniLM-L6-v2", claim_id=f"text_latency.storage.n1_6.weights.{label}",
                           note=f"whole-model weight bytes / BF16 (MiniLM {here_mb[ARM_LABEL[name]]:.1f} of "
                                f"{bf16_minilm:.1f} MB, half of it the float word embeddings); the paper's value is N1.6 MB "
                                f"(ratio {paper_mb[ARM_LABEL[name]] / paper_mb['TRT BF16']:.3f})")
    report.record_analogue(f"storage.minilm.{name}.projection_ratio_to_bf16", storage[name]["ratio_to_bf16"],
                           model="all-MiniLM-L6-v2", claim_id=f"text_latency.storage.n1_6.weights.{label}",
                           note="quantized projections only (codes + scales + bias) / the same projections in BF16")
stor["MiniLM projections ratio (here)"] = [1.0] + [storage[n]["ratio_to_bf16"] for n in STORAGE_PRESETS]
chart_df = pd.DataFrame([{"model": "paper: GR00T N1.6", "method": m, "ratio to float": r["paper ratio to float"]}
                         for m, r in stor.set_index("method").iterrows()]
                        + [{"model": "here: MiniLM, whole model", "method": m, "ratio to float": r["MiniLM ratio to BF16 (here)"]}
                           for m, r in stor.set_index("method").iterrows()]
                        + [{"model": "here: MiniLM, projections", "method": m, "ratio to float": r["MiniLM projections ratio (here)"]}
                           for m, r in stor.set_index("method").iterrows()])
chart_df["method"] = chart_df["method"].replace({"TRT BF16": "float"})
storage_chart = figures.grouped_bars(chart_df, x="model", y="ratio to float", color="method", fmt=".2f", width=260,
                                     title="Weight storage relative to floating point (paper: N1.6 TensorRT; here: MiniLM)")
figures.save(storage_chart, "fig_storage", png=PNG_PREVIEW)
storage_chart

# %% [markdown]
# ## Latency: the paper's N1.7 Orin values and the kit's own measurements
# Only the N1.7 Orin latencies are printed in the paper's text; the other bars of its figure are
# in the image. Measurements of this kit come from `python -m fq.bench policy` (GPU tier).

# %%
paper_lat = [{"platform": "paper: Orin, GR00T N1.7", "method": ARM_LABEL[a], "source": "paper", "ms": claims[cid].value}
             for a, cid in (("compiled_bf16", "text_latency.orin.n1_7.trt_float_ms"),
                            ("fq_w8a8", "text_latency.orin.n1_7.fq_w8a8_ms"),
                            ("fq_w4a4", "text_latency.orin.n1_7.fq_w4a4_ms"),
                            ("fq_w4a4_od8", "text_latency.orin.n1_7.fq_w4a4_od_int8_ms"))]
bench_files = sorted(Path(f) for f in glob.glob(str(root / BENCH_GLOB)))
docs = [(f, json.loads(f.read_text())) for f in bench_files]
# the chart shows the newest complete run per (policy, device, size), the one with most arms on
# its day, among runs of the protocol itself (all Dynamo guards, the engine forwards, the fq
# kernels as built; the A/B variants `--guards tensors|modules`, `--stock-forwards`,
# FQ_KERNELS_PDL=0, FQ_PROLOGUE=compiler and --stack-float stay in the table only); the table lists every file
def protocol_run(doc):
    return doc.get("guards", "all") == "all" and not run_variants(doc)


latest = {}
for f, doc in sorted(docs, key=lambda fd: (fd[1].get("date", ""), not fd[1].get("partial", False),
                                           sum("median_ms" in r for r in fd[1].get("arms", {}).values()))):
    if protocol_run(doc) or (doc.get("policy"), doc.get("device"), doc.get("size")) not in latest:
        latest[(doc.get("policy"), doc.get("device"), doc.get("size"))] = (f, doc)
here_lat, bench_rows, comp_rows = [], [], []
for f, doc in docs:
    # the chart shows runs of the current record format (policy id and size); the table lists all
    shown = latest[(doc.get("policy"), doc.get("device"), doc.get("size"))][0] == f and doc.get("size") is not None
    for arm, r in doc.get("arms", {}).items():
        if "median_ms" in r:
            gpu = re.search(r"[A-Z]+\d+[A-Z]*", str(doc.get("device")).replace("NVIDIA ", ""))
            run = f"{doc.get('policy')}, {gpu.group(0) if gpu else doc.get('device')}, {doc.get('date')}"
            if shown:
                here_lat.append({"platform": f"here: {run}", "method": ARM_LABEL.get(arm, arm), "source": "here",
                                 "ms": r["median_ms"]})
                for name, c in (r.get("components") or {}).items():
                    comp_rows.append({"run": run, "arm": ARM_LABEL.get(arm, arm),
                                      "component": ".".join(name.split(".")[-2:]), "ms": c["ms_per_obs"]})
                if "components_rest_ms" in r:
                    comp_rows.append({"run": run, "arm": ARM_LABEL.get(arm, arm),
                                      "component": "between components", "ms": max(r["components_rest_ms"], 0.0)})
            bench_rows.append({"file": f.name, "policy": doc.get("policy"), "device": doc.get("device"), "arm": arm,
                               "median ms": r["median_ms"],
                               # the profiled call's GPU busy time: what the arm's kernels take, without the
                               # host time that moves with the machine and the order (docs/latency.md)
                               "GPU busy ms": ((r.get("kernels") or {}).get("timeline") or {}).get("busy_ms"),
                               "x eager": r.get("speedup_vs_eager"),
                               "x compiled float": r.get("speedup_vs_compiled"),
                               "gate": (r.get("gate") or {}).get("pass")})
if bench_rows:
    print(f"{len(bench_files)} recorded benchmark file(s); torch.compile BF16 stands in for the float TensorRT engine")
    bench = pd.DataFrame(bench_rows)
    # The recorded ratio: over the protocol runs of the newest run's day and commit (a lease with
    # part "reversed" times the arms in both orders, and the order moves the ratio by several per
    # cent), the geometric mean of each run's W4A4 / compiled BF16 speedup; each run is listed
    run_key = lambda d: (d.get("policy"), d.get("device"), d.get("size"), d.get("date"), d.get("commit"))  # noqa: E731
    order_rows = []
    for _, doc in latest.values():
        pol, dev = doc.get("policy"), doc.get("device")
        runs = [(f, d) for f, d in docs if protocol_run(d) and run_key(d) == run_key(doc)]
        sps = [(f, d, d.get("arms", {}).get("fq_w4a4", {}).get("speedup_vs_compiled")) for f, d in runs]
        sps = [(f, d, sp) for f, d, sp in sps if sp is not None and sp == sp and sp > 0]
        for f, d, sp in sps:
            order = d.get("arm_order") or list(d.get("arms", {}))
            order_rows.append({"policy": pol, "device": dev, "date": d.get("date"), "commit": d.get("commit"),
                               "file": f.name, "timed first": order[0] if order else None,
                               "a process per arm": bool(d.get("arm_processes")),
                               "W4A4 x compiled BF16": sp})
        if sps:
            sp = math.exp(sum(math.log(v) for _, _, v in sps) / len(sps))
            report.record_analogue(f"latency.{pol}.{str(dev).replace(' ', '_')}.w4a4_over_compiled_bf16", sp,
                                   model=f"{pol} (random weights) on {dev}",
                                   claim_id="fig_latency.w4a4_speedup_over_trt.desktop.max",
                                   note="FQ W4A4 over torch.compile BF16 (the paper: over float TensorRT); "
                                        f"geometric mean of {len(sps)} run(s) of one day and commit")
    display(bench)
    if order_rows:
        print("the newest day's runs per policy and device, whose geometric mean is recorded:")
        display(pd.DataFrame(order_rows))
else:
    print("not run here: no GPU benchmark results under results/bench (the gpu tier runs `python -m fq.bench policy`)")
lat = pd.DataFrame(paper_lat + here_lat)
latency_chart = figures.grouped_bars(lat, x="method", y="ms", color="method", column="platform", fmt=".0f",
                                     width=200, height=170, y_title="observation-to-action latency (ms)",
                                     independent_y=True, x_order=list(ARM_LABEL.values()),
                                     title="Latency at batch 1 (paper: TensorRT on Orin; here: the kit's kernels, "
                                           "with torch.compile + CUDA graphs as the float engine)")
figures.save(latency_chart, "fig_latency", png=PNG_PREVIEW)
latency_chart

# %% [markdown]
# Where each arm's time goes (the benchmark's profiling pass: CUDA-event time around each
# compile target per observation-to-action call, and the eager code between them).

# %%
def stacked_latency(rows, part, name, labels, y_title, title, color_order=None):
    """One stacked bar of ``part``s per arm, a panel per run: saved as figure ``name``, shown with
    its table."""
    df = pd.DataFrame(rows)
    chart = figures.stacked_bars(df, x="arm", y="ms", color=part, column="run",
                                 x_order=[a for a in labels.values() if a in set(df["arm"])],
                                 color_order=color_order, y_title=y_title, width=240, height=190, title=title)
    figures.save(chart, name, png=PNG_PREVIEW)
    display(df.pivot_table(index=part, columns=["run", "arm"], values="ms").round(2))
    display(chart)


if comp_rows:
    stacked_latency(comp_rows, "component", "fig_latency_components", ARM_LABEL,
                    "ms per observation-to-action call", "Latency by component (here, GPU tier)")
else:
    print("not run here: no component breakdown in the recorded benchmark results")

# %% [markdown]
# What the GPU does in one call, by kernel kind (the profiled call), and the rest of the timed
# median, when the GPU was not busy (the host's launches and graph replays, Python between them):
# the newest run with a kernel profile per policy and device, whatever its variant (its file is
# named). A speedup made of the second part is the host's, not the kernels'.

# %%
KERNEL_KIND = {"fq_kernels": "fq kernels", "float_gemm": "float GEMMs", "attention": "attention",
               "other": "other kernels"}
KIND_ARM_LABEL = {**ARM_LABEL, "compiled_bf16": "compiled BF16"}  # torch.compile here, not TensorRT
newest_profiled = {}  # (policy, device) -> ((date, arms profiled), file, record)
for f, doc in docs:
    n = sum("kernels" in r and "median_ms" in r for r in doc.get("arms", {}).values())
    key = (doc.get("policy"), doc.get("device"))
    if n and (doc.get("date", ""), n) >= newest_profiled.get(key, (("", 0),))[0]:
        newest_profiled[key] = ((doc.get("date", ""), n), f, doc)
kind_rows = []
for _, f, doc in newest_profiled.values():
    gpu = re.search(r"[A-Z]+\d+[A-Z]*", str(doc.get("device")).replace("NVIDIA ", ""))
    variant = f.stem.split(str(doc.get("date")), 1)[-1].lstrip("-")  # e.g. "whole" of ...-2026-12-25-whole
    run = f"{doc.get('policy')}, {gpu.group(0) if gpu else doc.get('device')}, {doc.get('date')} {variant}".strip()
    for arm, r in doc["arms"].items():
        k = r.get("kernels")
        if not k or "median_ms" not in r:
            continue
        for cat, label in KERNEL_KIND.items():
            kind_rows.append({"run": run, "arm": KIND_ARM_LABEL.get(arm, arm), "part": label, "ms": k["ms"][cat]})
        # the rest of the median: kernels that overlap (programmatic dependent launch) count in
        # full above, so this is the GPU's idle time less their overlap, and the bar is the median
        kind_rows.append({"run": run, "arm": KIND_ARM_LABEL.get(arm, arm), "part": "GPU not busy (host)",
                          "ms": max(r["median_ms"] - k["total_ms"], 0.0)})
if kind_rows:
    stacked_latency(kind_rows, "part", "fig_latency_kernel_kinds", KIND_ARM_LABEL, "ms of the timed median",
                    "The timed median by kernel kind and the GPU's idle rest (here, GPU tier)",
                    color_order=[*KERNEL_KIND.values(), "GPU not busy (host)"])
else:
    print("not run here: no kernel profile in the recorded benchmark results")

# %% [markdown]
# ## GEMM level: the kit's kernels against cuBLAS BF16 at the policies' shapes
# From `python -m fq.bench kernels` (GPU tier): W4A4 / W8A8 linears including their prologue,
# CUDA-graph replays with rotated weight copies. These are the kit's kernels on the device that
# ran them (on sm_90 INT4 has no native tensor-core path), not the paper's TensorRT plugins.

# %%
# (kernels-...-ab-<name>.json are the A/B tables of other commits' libraries, tools/device/ab_kernels.sh)
kfiles = sorted(Path(f) for f in glob.glob(str(root / KERNEL_BENCH_GLOB)) if "-ab-" not in Path(f).name)
newest_kernels = {}  # the newest run per device
for f in kfiles:
    doc = json.loads(f.read_text())
    if doc.get("rows") and doc.get("date", "") >= newest_kernels.get(doc.get("device"), {}).get("date", ""):
        newest_kernels[doc.get("device")] = doc
krows = []
for doc in newest_kernels.values():
    for r in doc.get("rows", []):
        if r.get("M") == KERNEL_M:
            for key, label in (("w4a4_speedup", "FQ W4A4"), ("w8a8_speedup", "FQ W8A8")):
                if r.get(key):
                    krows.append({"device": doc.get("device"), "shape": r["shape"], "method": label,
                                  "speedup over BF16": r[key], "us": r.get(key.replace("speedup", "us"))})
if krows:
    kdf = pd.DataFrame(krows)
    kchart = figures.grouped_bars(kdf, x="shape", y="speedup over BF16", color="method", column="device", fmt=".2f",
                                  width=520, height=170, title=f"Kit kernels vs cuBLAS BF16 at M = {KERNEL_M} tokens "
                                                               "(with prologue; GPU tier)")
    figures.save(kchart, "fig_kernels", png=PNG_PREVIEW)
    latex.write_fragment(latex.figure_fragment("fig_kernels", f"The kit's W4A4/W8A8 kernels against cuBLAS BF16 at "
                                               f"the policies' GEMM shapes, M = {KERNEL_M} (notebook 05, GPU tier).",
                                               "gen:fig-kernels", wide=True), "fig_kernels")
    display(kdf.pivot_table(index="shape", columns=["device", "method"], values="speedup over BF16"))
else:
    latex.write_fragment(r"\noindent\emph{GEMM-level kernel benchmark: not run here (no GPU; the gpu tier runs "
                         r"\texttt{python -m fq.bench kernels}).}", "fig_kernels")
    print("not run here: no kernel benchmark results under results/bench (the gpu tier runs `python -m fq.bench kernels`)")

# %% [markdown]
# ## What the measured dispatch tables buy
# Each shipped table (`fq/kernel_tuning/<device>.json`) names, for the policies' GEMM shapes at
# their token counts, the kernel configuration a sweep on that GPU found faster than the automatic
# choice; the bar is the automatic choice's time over the entry's, both measured in that sweep
# (same integer sums and epilogue, so the same output bits for the integer GEMMs).

# %%
gain_rows = [dict(g, precision=TABLE_PRECISION[g["bits"]], gemm=f"{g['shape']} @ {g['M']}")
             for f in kernels.tuning_files() for g in kernels.tuning_gains(f) if g["speedup"]]
if gain_rows:
    import altair as alt
    gdf = pd.DataFrame(gain_rows)
    gchart = alt.vconcat(*(figures.grouped_bars(gdf[gdf.device == dev], x="gemm", y="speedup", color="precision",
                                                fmt=".2f", width=620, height=150, title=dev,
                                                y_title="automatic / table time",
                                                x_title="GEMM (K x N or shape) @ tokens")
                           for dev in dict.fromkeys(gdf.device))).properties(
        title="Speedup of the dispatch-table entries over the automatic kernel choice (kernel sweeps, GPU tier)")
    figures.save(gchart, "fig_dispatch_tables", png=PNG_PREVIEW)
    display(gdf.pivot_table(index=["device", "precision", "M", "shape"], values=["us", "auto_us", "speedup"]).round(2))
else:
    print("not run here: no measured dispatch table under fq/kernel_tuning")

# %% [markdown]
# ## The CPU's share of a compiled call
# From `python -m fq.bench overhead` (CPU only): per compile target, the host's work in one
# compiled observation-to-action call (Dynamo's per-call guards and the glue between targets;
# kernels replaced by CPU stand-ins, compiled graphs returning cached outputs), tiny widths at the
# full models' layer counts. Where the GPU waits for the host (pi0.5's sampling loop synchronizes
# before every denoising step) this time is latency. Absolute values are the recording machine's.

# %%
newest_overhead = {}  # the newest full-depth, all-guards run per policy, with the engine forwards
for f in sorted(Path(f) for f in glob.glob(str(root / OVERHEAD_GLOB))):
    doc = json.loads(f.read_text())
    if doc.get("depth", "full") == "full" and doc.get("guards") == "all" and doc.get("forwards", "engine") == "engine" and \
            doc.get("scope", "components") == "components" and not doc.get("skip_guard_eval") and \
            doc.get("date", "") >= newest_overhead.get(doc["policy"], {}).get("date", ""):
        newest_overhead[doc["policy"]] = doc
orows = []
for pol, doc in newest_overhead.items():
    for arm, r in doc["arms"].items():
        # a forward (forward, forward_with_layout) is named by its module, other methods by themselves
        parts = {name.split(".")[-2] if name.split(".")[-1].startswith("forward") else name.split(".")[-1]: c["min"]
                 for name, c in r["components"].items()}
        parts["rest"] = r["rest_ms"]["min"]
        for target, ms in parts.items():
            orows.append({"policy": pol, "target": target, "method": OVERHEAD_LABEL.get(arm, arm), "ms per call": ms})
if orows:
    import altair as alt
    odf = pd.DataFrame(orows)
    ochart = alt.hconcat(*(figures.grouped_bars(odf[odf.policy == pol], x="target", y="ms per call", color="method",
                                                fmt=".2f", width=260, height=170, title=pol)
                           for pol in dict.fromkeys(odf.policy))).properties(
        title="Host CPU work per compiled observation-to-action call (fq.bench overhead)")
    figures.save(ochart, "fig_cpu_overhead", png=PNG_PREVIEW)
    display(odf.pivot_table(index=["policy", "target"], columns="method", values="ms per call", sort=False))
else:
    print("not run here: no results/bench/overhead-*.json (`python -m fq.bench overhead --policy pi05`)")

# %% [markdown]
# ## What one CUDA-graph launch costs
# From `python -m fq.bench graph_launch` (GPU tier): graphs of N dependent launches of one kernel
# kind, the CPU time of one `replay()` and how long the GPU waited for it. A compiled call is one
# such replay of about 4 200 kernels; these bars say how much of its host time the launch itself
# can explain (docs/latency.md, session 33).

# %%
newest_launch = {}  # the newest run per device
for f in sorted(Path(f) for f in glob.glob(str(root / GRAPH_LAUNCH_GLOB))):
    doc = json.loads(f.read_text())
    if doc.get("date", "") >= newest_launch.get(doc["device"], {}).get("date", ""):
        newest_launch[doc["device"]] = doc
lrows = [{"device": dev, "kind": r["kind"], "nodes": f"{r['nodes']} launches", "CPU us per replay": r["host_us"],
          "GPU wait ms": r["lag_ms"]}
         for dev, doc in newest_launch.items() for r in doc["rows"]]
if lrows:
    import altair as alt
    ldf = pd.DataFrame(lrows)
    lchart = alt.vconcat(*(figures.grouped_bars(ldf[ldf.device == dev], x="kind", y="CPU us per replay", color="nodes",
                                                fmt=".0f", width=620, height=170, title=dev,
                                                x_title="kernel kind in the graph")
                           for dev in dict.fromkeys(ldf.device))).properties(
        title="CPU time of one CUDA-graph replay, by the kernels it holds (fq.bench graph_launch)")
    figures.save(lchart, "fig_graph_launch", png=PNG_PREVIEW)
    display(ldf.pivot_table(index=["device", "kind"], columns="nodes", values=["CPU us per replay", "GPU wait ms"],
                            sort=False).round(3))
else:
    print("not run here: no results/bench/graph-launch-*.json (`python -m fq.bench graph_launch` on a GPU)")

# %% [markdown]
# ## Outputs

# %%
grid = [("weights, " + m, [cid]) for m, cid in (
    ("float TRT", "text_latency.storage.n1_6.weights.trt_float"), ("FQ W8A8", "text_latency.storage.n1_6.weights.fq_w8a8"),
    ("FQ W4A4", "text_latency.storage.n1_6.weights.fq_w4a4"),
    ("FQ W4A4 + o/d INT8", "text_latency.storage.n1_6.weights.fq_w4a4_od_int8"))]
grid += [("engine, float TRT", ["text_latency.storage.n1_6.engine.trt_float"]),
         ("engine, FQ W4A4", ["text_latency.storage.n1_6.engine.fq_w4a4"]),
         ("resident, never materialized, float", ["text_latency.resident.n1_6.never_materialized.trt_float"]),
         ("resident, never materialized, W4A4", ["text_latency.resident.n1_6.never_materialized.fq_w4a4"]),
         ("resident, shipped, float", ["text_latency.resident.n1_6.shipped.trt_float"]),
         ("resident, shipped, W4A4", ["text_latency.resident.n1_6.shipped.fq_w4a4"])]
minilm_col = [f"{here_mb[m] / bf16_minilm:.3f}" for m in paper_mb] + ["--"] * 6
proj_col = [f"{v:.3f}" for v in stor["MiniLM projections ratio (here)"]] + ["--"] * 6
paper_ratio = [f"{v:.3f}" for v in stor["paper ratio to float"]] + ["--"] * 6
latex.write_fragment(latex.claim_grid(grid, ["GR00T N1.6 (MB / MiB)"], row_header="Storage",
                                      extra={"paper ratio": paper_ratio, "MiniLM whole model (here)": minilm_col,
                                             "MiniLM projections (here)": proj_col},
                                      caption="Storage and resident memory: the paper's N1.6 values (not run here) "
                                              "and the weight-storage ratio measured on MiniLM.", label="gen:storage"),
                     "storage")
lat_ids = [c.id for c in claims if c.source in ("fig:latency", "sec:latency/beyond", "sec:latency/cost")]
latex.write_fragment(latex.claim_grid([(f"{claims[i].row}: {claims[i].column}", [i]) for i in lat_ids], ["value"],
                                      row_header="Latency claim",
                                      caption="Latency claims of the paper with this run's values (TensorRT engines on "
                                              "RTX 4070 Ti SUPER and Orin are not on this machine).",
                                      label="gen:latency"), "latency_claims")
latex.write_fragment(latex.figure_fragment("fig_latency", "Latency at batch 1: the paper's N1.7 Orin values and, when "
                                           "the GPU tier ran, the kit's measurements (notebook 05).", "gen:fig-latency",
                                           wide=True), "fig_latency")
latex.write_fragment(latex.figure_fragment("fig_storage", "Weight storage relative to floating point (notebook 05).",
                                           "gen:fig-storage"), "fig_storage")
report.save_artifact("latency_memory", {"storage_minilm": storage, "bench": bench_rows})
