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
# # 08 · Real robot (Tables robot, robot_aloha, robot_pi; pooled success and its Fisher test)
#
# The robot results are physical trials (GR00T N1.7 on single-arm ALOHA and SO-101, pi0.5 on
# SO-101; 20 trials per task and arm on a Jetson AGX Orin). They cannot be re-run here. Trial logs
# in the kit's format (`fq.campaign.robot_logs`, under `results/robot/`) are ingested when present;
# logs flagged synthetic are shown but never counted.
#
# Recomputed from the printed tables: the SO-101 averages, the pooled N1.7 success over T1-T4
# (92.5% for o/d INT8 vs 80.0% for W4A4 over 80 trials), the pooled counts 74/80 and 64/80 and the
# exploratory two-sided Fisher exact test (p = 0.037). The kit adds Wilson intervals.

# %% tags=["parameters"]
TIER = "smoke"
TRIALS_GLOB = "results/robot/*.jsonl"
TRIALS_PER_TASK = 20
PNG_PREVIEW = False

# %%
import glob
from pathlib import Path

import pandas as pd

from fq import figures, latex, report
from fq.reported import load_reported
from fq.stats import fisher_exact, wilson_interval

claims = load_reported()
root = report.repo_root()
mine = report.notebook_claims("08_real_robot")
print(f"{len(mine)} claims, {sum(1 for c in mine if c.recomputable)} recomputable from printed inputs")

# %% [markdown]
# ## Recomputed from the printed tables

# %%
rec = report.record_recomputed([c.id for c in mine if c.recomputable])
report.claim_rows([r["claim_id"] for r in rec])[["id", "printed", "value", "status"]]

# %%
g_so, t_so = latex.source_grid("tab:robot")
g_al, t_al = latex.source_grid("tab:robot_aloha")
g_pi, t_pi = latex.source_grid("tab:robot_pi")
rates = {}
for grid, cols in ((g_so, t_so), (g_al, t_al)):
    for row, ids in grid:
        for col, cid in zip(cols, ids):
            if cid and col != "Avg.":
                rates.setdefault(row, {})[col.split(":")[0]] = claims[cid].value
pooled = []
for arm, r in rates.items():
    if all(t in r for t in ("T1", "T2", "T3", "T4")):
        s = int(round(sum(r[t] * TRIALS_PER_TASK / 100 for t in ("T1", "T2", "T3", "T4"))))
        n = 4 * TRIALS_PER_TASK
        lo, hi = wilson_interval(s, n)
        pooled.append({"arm": arm, "successes": s, "trials": n, "pooled SR (%)": 100 * s / n,
                       "Wilson 95% low": 100 * lo, "Wilson 95% high": 100 * hi})
pooled = pd.DataFrame(pooled)
f = fisher_exact(int(pooled.set_index("arm").loc["FQ W4A4 + o/d INT8", "successes"]), 80,
                 int(pooled.set_index("arm").loc["FQ W4A4", "successes"]), 80)
print(f"Fisher exact, two-sided, 74/80 vs 64/80: p = {f.pvalue:.4f} (ignores matched placements and task/session "
      f"dependence, as the paper says)")
pooled

# %% [markdown]
# ## Protocol settings and trial logs

# %%
report.record_settings({
    "tab_robot.caption.trials_per_task": "protocols/real_robot.json#parameters.trials_per_task_per_arm",
    "tab_robot_aloha.caption.trials": "protocols/real_robot.json#parameters.trials_per_task_per_arm",
    "tab_robot_pi.caption.trials": "protocols/real_robot.json#parameters.trials_per_task_per_arm",
    "text_robot.trials_per_task": "protocols/real_robot.json#parameters.trials_per_task_per_arm",
    "text_limitations.robot.trials_per_task": "protocols/real_robot.json#parameters.trials_per_task_per_arm",
    "text_robot.pooled.trials": "protocols/real_robot.json#parameters.pooled_trials_n17",
})
report.record_claim("text_limitations.pi05_robot_tasks", len(t_pi), how="recomputed",
                    note="task columns of Table robot_pi", evidence="tab:robot_pi")
settings = {"text_limitations.pi05_robot_tasks", "tab_robot.caption.trials_per_task", "tab_robot_aloha.caption.trials", "tab_robot_pi.caption.trials",
            "text_robot.trials_per_task", "text_limitations.robot.trials_per_task", "text_robot.pooled.trials"}
files = sorted(Path(f) for f in glob.glob(str(root / TRIALS_GLOB)))
measured, log_rows = set(), []
if files:
    from fq.campaign.robot_logs import all_tables, load_trials
    trials = load_trials(files)
    for name, t in all_tables(trials).items():
        grid, cols = {"robot": (g_so, t_so), "robot_aloha": (g_al, t_al), "robot_pi": (g_pi, t_pi)}[name]
        ids = {row: dict(zip([c.split(":")[0] for c in cols], i)) for row, i in grid}
        for row in t["rows"]:
            for task, cell in row["cells"].items():
                if not cell:
                    continue
                cid = ids.get(row["arm"], {}).get(task)
                log_rows.append({"table": name, "arm": row["arm"], "task": task, "successes": cell["successes"],
                                 "trials": cell["trials"], "claim": cid, "synthetic": t["synthetic"]})
                if cid and not t["synthetic"] and cell["trials"] >= TRIALS_PER_TASK:
                    report.record_claim(cid, cell["rate"], how="recorded",
                                        evidence=f"robot trial logs {', '.join(p.name for p in files)}")
                    measured.add(cid)
print(f"{len(log_rows)} logged cells" if log_rows else "not run here: no robot trial logs under results/robot")
left = [c.id for c in mine if not c.recomputable and c.id not in settings | measured]
cosines = [i for i in left if claims[i].unit == "cosine"]
report.record_recorded([i for i in left if i not in cosines],
                       reason_if_missing="physical trials on single-arm ALOHA / SO-101 with a Jetson AGX Orin (no robot here)")
report.record_recorded(cosines, reason_if_missing="needs the logged ALOHA / SO-101 observations and the fine-tuned "
                                                  "N1.7 / pi0.5 checkpoints (not public)")
report.claim_rows([c.id for c in mine])["status"].str.split(":").str[0].value_counts()

# %% [markdown]
# ## Figure

# %%
per_task = pd.DataFrame([{"task": t, "method": arm, "SR (%)": v} for arm, r in rates.items() for t, v in sorted(r.items())])
task_chart = figures.grouped_bars(per_task, x="task", y="SR (%)", color="method", fmt=".0f", width=420, height=190,
                                  y_title="success (%)", title="GR00T N1.7 on the robots (T1 ALOHA; T2-T4 SO-101), "
                                                                "20 trials per task and arm")
pool_chart = figures.grouped_bars(pooled.rename(columns={"arm": "method"}).assign(pooled="T1-T4 pooled"), x="pooled",
                                  y="pooled SR (%)", color="method", fmt=".1f", width=200, height=190,
                                  y_domain=[50, 100], title=f"Pooled over 80 trials (Fisher p = {f.pvalue:.3f})")
err = figures.alt.Chart(pooled.rename(columns={"arm": "method"}).assign(pooled="T1-T4 pooled")).mark_rule(color="#333").encode(
    x="pooled:N", xOffset=figures.alt.XOffset("method:N", sort=list(pooled["arm"]),
                                              scale=figures.alt.Scale(domain=list(pooled["arm"]))),
    y=figures.alt.Y("Wilson 95% low:Q", scale=figures.alt.Scale(domain=[50, 100])), y2="Wilson 95% high:Q")
robot_fig = figures.alt.hconcat(task_chart, figures.alt.layer(pool_chart, err)).resolve_scale(color="shared", xOffset="independent")
figures.save(robot_fig, "fig_robot", png=PNG_PREVIEW)
robot_fig

# %% [markdown]
# ## Outputs

# %%
latex.write_fragment(latex.claim_grid(g_so, t_so, row_header="Method", midrules=[4],
                                      caption="Table robot: GR00T N1.7 on SO-101, success (\\%) over 20 trials per task "
                                              "and arm. Averages recomputed.", label="gen:robot"), "tab_robot")
latex.write_fragment(latex.claim_grid(g_al + g_pi, ["success (%)"], row_header="Method",
                                      midrules=[len(g_al)],
                                      caption="Tables robot\\_aloha (rows above the rule: N1.7, ALOHA T1) and robot\\_pi "
                                              "(below: π0.5, SO-101 T4), 20 trials per arm.", label="gen:robot-aloha-pi"),
                     "tab_robot_aloha_pi")
pgrid = [(f"{claims[i].row}: {claims[i].column}", [i]) for i in
         [c.id for c in mine if c.source in ("sec:robot", "sec:threats")]]
latex.write_fragment(latex.claim_grid(pgrid, ["value"], row_header="Robot claim in the text",
                                      caption="Pooled robot success, counts, the Fisher test and logged action cosines.",
                                      label="gen:robot-text"), "robot_text")
latex.write_fragment(latex.figure_fragment("fig_robot", "Robot success per task and pooled, with Wilson 95\\% "
                                           "intervals (notebook 08).", "gen:fig-robot", wide=True), "fig_robot")
report.save_artifact("robot", {"pooled": pooled.to_dict("records"), "fisher_p": f.pvalue, "logs": log_rows})
