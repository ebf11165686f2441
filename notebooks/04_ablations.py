# ---
# jupyter:
#   fq:
#     after: [03_fidelity]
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
# # 04 · Design ablations (Table ablation)
#
# The paper's ablations are offline fidelity on N1.6/N1.7 and paired LIBERO campaigns; they need
# the fine-tuned checkpoints and LIBERO, so they come from recorded results or are not run here
# (two entries, the o/d INT8 success changes, follow from printed counts and are recomputed).
#
# The same design comparisons run here on the trained all-MiniLM-L6-v2 encoder with the kit's
# ablation presets: consistent vs mismatched fold, GPTQ vs RTN, block Hadamard (butterfly) vs
# composite rotation, fold-before vs fold-after, o/d INT8 vs W4A4, and per-token vs per-tensor
# activation scales at W8A8. Embedding fidelity on held-out sentences stands in for action
# fidelity (a different model; shown beside the paper's values).

# %% tags=["parameters"]
TIER = "smoke"
THREADS = 1                    # torch CPU threads (1 is fastest on a shared 2-core machine)
CALIBRATION_SENTENCES = 128
HELDOUT_SENTENCES = 32
SEED = 0
REUSE_NOTEBOOK_03 = True        # reuse the W8A8 / W4A4 / o/d INT8 builds of notebook 03 when they match
PNG_PREVIEW = False

# First vs second arm of each comparison (preset names in data_manifests/presets).
COMPARISONS = [
    ("consistent_vs_mismatched_fold", "Consistent vs. mismatched fold", "fq_w4a4", "ablation_mismatched_fold"),
    ("gptq_vs_rtn", "GPTQ vs. RTN", "fq_w4a4", "ablation_rtn"),
    ("butterfly_vs_composite", "Butterfly vs. composite rot.", "fq_w4a4", "ablation_composite"),
    ("fold_before_vs_after", "Fold-before vs. after", "fq_w4a4", "ablation_fold_after"),
    ("od_int8_vs_w4a4", "o/d INT8 vs. W4A4", "fq_w4a4_od8", "fq_w4a4"),
    ("per_token_vs_per_tensor", "Per-token vs. per-tensor (W8A8)", "fq_w8a8", "ablation_per_tensor"),
]

# %%
import copy
import dataclasses
import hashlib
import json
import time
from pathlib import Path

import pandas as pd
import torch

from fq import figures, latex, report
from fq.adapters.minilm import batches, embed, load_minilm, load_sentences, minilm_sites, run_forward
from fq.fidelity import fidelity_metrics
from fq.model import calibrate, quantize_model
from fq.presets import load_preset
from fq.reported import load_reported

torch.set_num_threads(THREADS)
torch.manual_seed(SEED)
claims = load_reported()

# %% [markdown]
# ## Presets, as they apply to MiniLM's sites
# MiniLM's sites are one component (group `language`). A preset whose overrides match no MiniLM
# site would silently equal its base; such a preset is widened here to every site (and said so).

# %%
tok, fmodel = load_minilm(torch.float32)
cal, held = load_sentences()
cal, held = cal[:CALIBRATION_SENTENCES], held[:HELDOUT_SENTENCES]
specs = minilm_sites(fmodel)
names = sorted({p for c in COMPARISONS for p in c[2:]})
presets, notes = {}, {}
groups = {s.group for s in specs}
for n in names:
    p = load_preset(n)
    doc = json.loads(Path(p.source).read_text())
    if "base" in doc and all(p.config_for(s) == load_preset(doc["base"]).config_for(s) for s in specs):
        own = [{"match": {k: v for k, v in ov["match"].items() if k != "group"}, "set": ov["set"]}
               for ov in doc.get("overrides", []) if "group" in ov["match"] and ov["match"]["group"] not in groups]
        p = dataclasses.replace(p, overrides=p.overrides + tuple(own))
        notes[n] = (f"{n}: its overrides match no MiniLM site (MiniLM groups: {sorted(groups)}); "
                    f"applied to every site instead")
    presets[n] = p
for v in notes.values():
    print(v)
pd.DataFrame([{"preset": n, "example site config": {k: v for k, v in p.config_for(specs[0]).to_dict().items()
                                                      if k in ("bits", "rotation", "fold", "method", "granularity",
                                                               "mismatch_rotation", "clip_ratio")}}
              for n, p in presets.items()])

# %% [markdown]
# ## Build every arm (reusing notebook 03's where they match)

# %%
key = hashlib.sha256(json.dumps({"cal": len(cal), "held": len(held), "seed": SEED,
                                 "presets": {n: load_preset(n).sha256 for n in ("fq_w8a8", "fq_w4a4", "fq_w4a4_od8")}},
                                sort_keys=True).encode()).hexdigest()
prev = report.load_artifact("fidelity_minilm") if REUSE_NOTEBOOK_03 else None
results = {}
if prev and prev.get("key") == key:
    for n in ("fq_w8a8", "fq_w4a4", "fq_w4a4_od8"):
        if n in names and n in prev["results"]:
            results[n] = prev["results"][n]
    print("reused from notebook 03:", sorted(results))

t0 = time.time()
stats = calibrate(fmodel, specs, run_forward(fmodel), batches(tok, cal), seed=SEED)
ref = embed(fmodel, tok, held)
print(f"calibrated in {time.time() - t0:.1f} s")
for n in names:
    if n in results:
        continue
    qmodel = copy.deepcopy(fmodel)
    t0 = time.time()
    quantize_model(qmodel, minilm_sites(qmodel), stats, presets[n].config_for, backend="reference")
    m = fidelity_metrics(ref, embed(qmodel, tok, held))
    m.update({"preset": n, "title": presets[n].title, "seconds": time.time() - t0})
    results[n] = m
    print(f"{n:26s} min cos {m['min_cosine']:.5f}  mean cos {m['mean_cosine']:.6f}  ({m['seconds']:.0f} s)")

# %% [markdown]
# ## The comparisons on MiniLM

# %%
rows = []
for key_, label, first, second in COMPARISONS:
    a, b = results[first], results[second]
    rows.append({"comparison": label, "first": first, "second": second,
                 "mean cos (first)": a["mean_cosine"], "mean cos (second)": b["mean_cosine"],
                 "min cos (first)": a["min_cosine"], "min cos (second)": b["min_cosine"],
                 "|Δ mean cos|": abs(a["mean_cosine"] - b["mean_cosine"]),
                 "deficit change (first vs second)": 100 * (a["mean_deficit"] / b["mean_deficit"] - 1)})
abl = pd.DataFrame(rows)
abl

# %%
chart_df = pd.DataFrame([{"comparison": r["comparison"], "arm": arm, "1 - mean cos": 1 - r[f"mean cos ({arm})"]}
                         for r in rows for arm in ("first", "second")])
abl_chart = figures.grouped_bars(chart_df, x="comparison", y="1 - mean cos", color="arm", log=True, fmt=".1e",
                                 width=520, height=200, y_title="mean cosine deficit (log)",
                                 title="Ablations on MiniLM (trained weights), held-out embedding fidelity")
figures.save(abl_chart, "fig_ablation_minilm", png=PNG_PREVIEW)
abl_chart

# %% [markdown]
# ## The paper's Table ablation

# %%
recomputed = report.record_recomputed(["tab_ablation.od_int8_vs_w4a4.n1_6.delta_successes",
                                       "tab_ablation.od_int8_vs_w4a4.n1_7.delta_successes"])
rest = [c.id for c in claims.filter(source="tab:ablation") if c.id not in {r["claim_id"] for r in recomputed}]
rest += ["text_method.mismatched_fold_cosine"]
offline = [i for i in rest if ".offline." in i or i == "text_method.mismatched_fold_cosine"]
report.record_recorded(offline, reason_if_missing="needs the GR00T N1.6 / N1.7 checkpoints and their P2 observations "
                                                  "(a MiniLM analogue is shown)")
report.record_recorded([i for i in rest if i not in offline],
                       reason_if_missing="needs paired closed-loop LIBERO campaigns on GR00T N1.6 / N1.7 (checkpoints, "
                                         "LIBERO assets, GPU); the per-task counts behind the p values are not printed")
by = {r["comparison"]: r for r in rows}
ANALOGUE = {  # claim id -> (MiniLM value, what)
    "tab_ablation.consistent_vs_mismatched_fold.offline.first": (by["Consistent vs. mismatched fold"]["mean cos (first)"], "mean cos, consistent"),
    "tab_ablation.consistent_vs_mismatched_fold.offline.second": (by["Consistent vs. mismatched fold"]["mean cos (second)"], "mean cos, mismatched"),
    "text_method.mismatched_fold_cosine": (by["Consistent vs. mismatched fold"]["mean cos (second)"], "mean cos, mismatched"),
    "tab_ablation.gptq_vs_rtn.offline.n1_6": (by["GPTQ vs. RTN"]["deficit change (first vs second)"], "deficit change, %"),
    "tab_ablation.gptq_vs_rtn.offline.n1_7": (by["GPTQ vs. RTN"]["deficit change (first vs second)"], "deficit change, %"),
    "tab_ablation.butterfly_vs_composite.offline.abs_delta_cos": (by["Butterfly vs. composite rot."]["|Δ mean cos|"], "|Δ mean cos|"),
    "tab_ablation.fold_before_vs_after.offline.abs_delta_cos": (by["Fold-before vs. after"]["|Δ mean cos|"], "|Δ mean cos|"),
    "tab_ablation.od_int8_vs_w4a4.offline.n1_6": (by["o/d INT8 vs. W4A4"]["deficit change (first vs second)"], "deficit change, %"),
    "tab_ablation.per_token_vs_per_tensor.offline.first": (by["Per-token vs. per-tensor (W8A8)"]["mean cos (first)"], "mean cos, per-token W8A8"),
    "tab_ablation.per_token_vs_per_tensor.offline.second": (by["Per-token vs. per-tensor (W8A8)"]["mean cos (second)"], "mean cos, per-tensor W8A8"),
}
for cid, (v, what) in ANALOGUE.items():
    report.record_analogue(f"ablation.minilm.{cid.split('.', 1)[1]}", v, model="all-MiniLM-L6-v2", claim_id=cid,
                           note=what + (f"; {notes['ablation_composite']}" if "composite" in cid and "ablation_composite" in notes else ""))
report.claim_rows(source="tab:ablation")

# %% [markdown]
# ## Outputs

# %%
def _ids(base, *cols):
    return [None if c is None else f"tab_ablation.{base}.{c}" for c in cols]


GRID = [
    ("Consistent vs. mismatched fold", _ids("consistent_vs_mismatched_fold", "offline.first", "offline.second", None, None, None, None)),
    ("GPTQ vs. RTN", _ids("gptq_vs_rtn", "offline.n1_6", "offline.n1_7", "n1_6.delta_successes", "n1_6.p", "n1_7.delta_successes", "n1_7.p")),
    ("Butterfly vs. composite rot.", _ids("butterfly_vs_composite", "offline.abs_delta_cos", None, "n1_6.delta_successes", "n1_6.p", "n1_7.delta_successes", "n1_7.p")),
    ("Fold-before vs. after", _ids("fold_before_vs_after", "offline.abs_delta_cos", None, "n1_6.delta_successes", "n1_6.p", "n1_7.delta_successes", "n1_7.p")),
    ("o/d INT8 vs. W4A4", _ids("od_int8_vs_w4a4", "offline.n1_6", None, "n1_6.delta_successes", "n1_6.p", "n1_7.delta_successes", "n1_7.p")),
    ("Per-token vs. per-tensor (W8A8)", _ids("per_token_vs_per_tensor", "offline.first", "offline.second", None, None, None, None)),
    ("ModelOpt per-tensor vs. BF16", _ids("modelopt_per_tensor_vs_bf16", None, None, "n1_6.delta_sr", "n1_6.mcnemar_p", "n1_7.delta_sr", "n1_7.mcnemar_p")),
]
MINILM = {
    "Consistent vs. mismatched fold": f"cos {by['Consistent vs. mismatched fold']['mean cos (first)']:.4f} vs {by['Consistent vs. mismatched fold']['mean cos (second)']:.4f}",
    "GPTQ vs. RTN": f"deficit {by['GPTQ vs. RTN']['deficit change (first vs second)']:+.0f}%",
    "Butterfly vs. composite rot.": f"|Δcos| {by['Butterfly vs. composite rot.']['|Δ mean cos|']:.1e}",
    "Fold-before vs. after": f"|Δcos| {by['Fold-before vs. after']['|Δ mean cos|']:.1e}",
    "o/d INT8 vs. W4A4": f"deficit {by['o/d INT8 vs. W4A4']['deficit change (first vs second)']:+.0f}%",
    "Per-token vs. per-tensor (W8A8)": f"cos {by['Per-token vs. per-tensor (W8A8)']['mean cos (first)']:.4f} vs {by['Per-token vs. per-tensor (W8A8)']['mean cos (second)']:.4f}",
    "ModelOpt per-tensor vs. BF16": "--",
}
latex.write_fragment(latex.claim_grid(
    GRID, ["offline (a)", "offline (b)", "N1.6 Δ", "N1.6 p", "N1.7 Δ", "N1.7 p"], row_header="First vs. second",
    extra={"MiniLM (here)": [MINILM[r] for r, _ in GRID]}, midrules=[6], wide=True,
    caption="Table ablation: the paper's values, this run's (recorded or recomputed), and the same comparisons "
            "on MiniLM (a different model: mean embedding cosine on held-out sentences).",
    note=latex.LEGEND + r" Offline (a)/(b): first/second arm's cosine, or the N1.6/N1.7 deficit change, or "
         r"$|\Delta\cos|$ (N1.6). Success changes are out of 800; p are paired task-level (McNemar for ModelOpt).",
    label="gen:ablation"), "tab_ablation")
latex.write_fragment(latex.figure_fragment("fig_ablation_minilm", "Ablations on MiniLM: mean cosine deficit of the "
                                           "first and second arm of each comparison (notebook 04).",
                                           "gen:fig-ablation"), "fig_ablation_minilm")
report.save_artifact("ablation_minilm", {"comparisons": rows, "notes": notes,
                                         "results": {n: {k: v for k, v in m.items() if not k.startswith("per_observation")}
                                                     for n, m in results.items()}})
