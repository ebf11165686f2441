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
# # 07 · SimplerEnv Bridge (Table simpler)
#
# GR00T N1.6's Bridge checkpoint on seven WidowX tasks of the GR00T fork of SimplerEnv (200
# episodes per task, 300-step cap, 4 executed actions). SimplerEnv and its assets are not on PyPI
# and N1.6 needs another lerobot release, so the per-task rates come from campaign logs under
# `results/campaigns/` when present and are otherwise not run here.
#
# Recomputed from the printed per-task rates: the means, the paired t tests over tasks against
# BF16 (p = 0.89 and 0.70), the mean absolute per-task differences (13.6 and 10.1 points) and the
# largest per-task loss.

# %% tags=["parameters"]
TIER = "smoke"
CAMPAIGN_GLOB = "results/campaigns/*.jsonl"
EPISODES_PER_TASK = 200
PNG_PREVIEW = False

# %%
import glob
from pathlib import Path

import pandas as pd

from fq import figures, latex, report
from fq.reported import load_reported
from fq.stats import mean_abs_task_difference, paired_t_over_tasks, wilson_interval

claims = load_reported()
root = report.repo_root()
mine = report.notebook_claims("07_simplerenv")
grid, arms = latex.source_grid("tab:simpler")
tasks = [r for r, _ in grid if r != "Mean"]
print(f"{len(mine)} claims; tasks: {tasks}; arms: {arms}")

# %% [markdown]
# ## Recomputed from the printed per-task rates

# %%
rec = report.record_recomputed([c.id for c in mine if c.recomputable])
report.claim_rows([r["claim_id"] for r in rec])[["id", "printed", "value", "status"]]

# %%
table = pd.DataFrame({arm: [claims[ids[j]].value for r, ids in grid if r != "Mean"] for j, arm in enumerate(arms)},
                     index=tasks)
tests = []
for arm in arms[1:]:
    t = paired_t_over_tasks(table[arm], table["BF16"])
    tests.append({"arm vs BF16": arm, "mean difference (pp)": t.mean_difference, "t": t.statistic, "df": t.df,
                  "p": t.pvalue, "mean |per-task difference| (pp)": mean_abs_task_difference(table[arm], table["BF16"]),
                  "largest loss (pp)": float((table[arm] - table["BF16"]).min()),
                  "task of largest loss": (table[arm] - table["BF16"]).idxmin()})
tests = pd.DataFrame(tests)
tests

# %% [markdown]
# Per-task uncertainty: Wilson 95% intervals at 200 episodes (a kit addition, not in the paper).

# %%
wil = pd.DataFrame([{"task": k, "arm": a, "SR": table.loc[k, a],
                     "95% interval": tuple(round(100 * x, 1) for x in
                                           wilson_interval(round(table.loc[k, a] * EPISODES_PER_TASK / 100), EPISODES_PER_TASK))}
                    for k in tasks for a in arms])
wil.pivot(index="task", columns="arm", values="95% interval")

# %% [markdown]
# ## Protocol settings and campaign logs

# %%
report.record_settings({
    "tab_simpler.caption.episodes_per_task": "protocols/simplerenv_bridge.json#parameters.episodes_per_task",
    "tab_simpler.caption.tasks": "protocols/simplerenv_bridge.json#parameters.num_tasks",
    "text_accuracy.simpler.tasks": "protocols/simplerenv_bridge.json#parameters.num_tasks",
    "text_accuracy.simpler.max_steps": "protocols/simplerenv_bridge.json#parameters.max_steps",
    "text_accuracy.simpler.executed_actions": "protocols/simplerenv_bridge.json#parameters.executed_actions",
})
settings = {"tab_simpler.caption.episodes_per_task", "tab_simpler.caption.tasks", "text_accuracy.simpler.tasks",
            "text_accuracy.simpler.max_steps", "text_accuracy.simpler.executed_actions"}
ARM = {None: "bf16", "fq_w8a8": "fq_w8a8", "fq_w4a4": "fq_w4a4", "fq_w4a4_od8": "fq_w4a4_od_int8"}
TASK_ID = {r: ids[0].split(".")[1] for r, ids in grid}
files = sorted(Path(f) for f in glob.glob(str(root / CAMPAIGN_GLOB)))
camp_rows, measured = [], set()
if files:
    from fq.campaign.log import read_records
    from fq.campaign.stats import per_task_success
    for f in files:
        recs = [r for r in read_records(f) if r["campaign"].lower().startswith("simpler")]
        for arm in dict.fromkeys(r["arm"] for r in recs):
            first = next(r for r in recs if r["arm"] == arm)
            for (suite, task), (s, n) in per_task_success(recs, arm).items():
                name = first.get("task_name") or task
                cid = None
                if first["preset"] in ARM and name in TASK_ID:
                    cid = f"tab_simpler.{TASK_ID[name]}.{ARM[first['preset']]}"
                camp_rows.append({"log": f.name, "arm": arm, "task": name, "successes": s, "episodes": n, "claim": cid})
                if cid and n >= EPISODES_PER_TASK and cid in claims:
                    report.record_claim(cid, 100 * s / n, how="measured", evidence=f"{(f.relative_to(root) if f.is_relative_to(root) else f)}: {s}/{n}")
                    measured.add(cid)
print(f"{len(camp_rows)} (arm, task) cells from campaign logs" if camp_rows else
      "not run here: no SimplerEnv campaign logs under results/campaigns")
left = [c.id for c in mine if not c.recomputable and c.id not in settings | measured]
report.record_recorded(left, reason_if_missing="needs SimplerEnv (GR00T fork, not on PyPI) with its assets, the GR00T "
                                               "N1.6 Bridge checkpoint (another lerobot release) and a GPU")
report.claim_rows([c.id for c in mine])["status"].str.split(":").str[0].value_counts()

# %% [markdown]
# ## Figures

# %%
long = table.reset_index(names="task").melt(id_vars="task", var_name="method", value_name="SR (%)")
simpler_chart = figures.grouped_bars(long, x="task", y="SR (%)", color="method", fmt=".0f", width=560, height=200,
                                     y_title="success (%)", x_order=tasks,
                                     title="SimplerEnv Bridge, GR00T N1.6 (paper's per-task rates, 200 episodes each)")
diff = pd.DataFrame([{"task": k, "method": a, "Δ vs BF16 (pp)": table.loc[k, a] - table.loc[k, "BF16"]}
                     for k in tasks for a in arms[1:]])
diff_chart = figures.grouped_bars(diff, x="task", y="Δ vs BF16 (pp)", color="method", fmt="+.0f", width=560,
                                  height=160, x_order=tasks,
                                  title=f"Per-task differences: mean |Δ| {tests.iloc[1]['mean |per-task difference| (pp)']:.1f} "
                                        f"(W4A4) and {tests.iloc[2]['mean |per-task difference| (pp)']:.1f} (o/d INT8) points")
fig = figures.stack_panels([simpler_chart, diff_chart])
figures.save(fig, "fig_simpler", png=PNG_PREVIEW)
fig

# %% [markdown]
# ## Outputs

# %%
latex.write_fragment(latex.claim_grid(grid, arms, row_header="Task", midrules=[len(tasks)],
                                      caption="Table simpler: SimplerEnv Bridge success (\\%) with GR00T N1.6, "
                                              "200 episodes per task. Means recomputed from the printed rates.",
                                      label="gen:simpler"), "tab_simpler")
sgrid = [(f"{claims[c].row}: {claims[c].column}", [c]) for c in
         [c.id for c in claims.filter(source="sec:accuracy/simplerenv")]]
latex.write_fragment(latex.claim_grid(sgrid, ["value"], row_header="SimplerEnv claim in the text",
                                      caption="SimplerEnv statistics stated in the text, recomputed from Table simpler.",
                                      label="gen:simpler-text"), "simpler_text")
latex.write_fragment(latex.figure_fragment("fig_simpler", "Table simpler as a figure, with per-task differences from "
                                           "BF16 (notebook 07).", "gen:fig-simpler", wide=True), "fig_simpler")
report.save_artifact("simpler", {"tests": tests.to_dict("records"), "campaign": camp_rows})
