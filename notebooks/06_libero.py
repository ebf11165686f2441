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
# # 06 · LIBERO (Table success, Table sota, preset-matched paired tests)
#
# Closed-loop LIBERO (P3: 4 suites x 10 tasks x 20 initial states, seed 7, 520-step cap) needs
# the fine-tuned checkpoints, LIBERO's scene assets (fetched from a model hub at run time) and a
# GPU. Success rates therefore come from campaign logs under `results/campaigns/` when the full
# tier has produced them (`python -m fq.campaign run --campaign P3 ...`), and are otherwise listed
# as not run here.
#
# Everything the paper *derives* from printed numbers is recomputed here: Table sota's suite
# averages and deltas from BF16, the FQ leads over the emulated ports (13 to 21 episodes), the
# exploratory SmolVLA / Evo-1 rates, and the consistency of the printed success counts with
# Table success's percentages. The paired p values need per-task counts, which the paper does not
# print.

# %% tags=["parameters"]
TIER = "smoke"
CAMPAIGN_GLOB = "results/campaigns/*.jsonl"
EPISODES_PER_ARM = 800
PNG_PREVIEW = False

# %%
import glob
from pathlib import Path

import pandas as pd

from fq import figures, latex, report
from fq.reported import load_reported

claims = load_reported()
root = report.repo_root()
mine = report.notebook_claims("06_libero")
print(f"{len(mine)} claims: {sum(1 for c in mine if c.recomputable)} recomputable from printed inputs")

# %% [markdown]
# ## Recomputed from the paper's printed numbers

# %%
rec = report.record_recomputed([c.id for c in mine if c.recomputable])
report.claim_rows([r["claim_id"] for r in rec])[["id", "printed", "value", "status"]]

# %% [markdown]
# Printed success counts against Table success's percentages (x / 800):

# %%
CHECKS = [("text_accuracy.preset_matched.n1_6.od_int8", "tab_success.fq_w4a4_od_int8.n1_6"),
          ("text_accuracy.preset_matched.n1_7.od_int8", "tab_success.fq_w4a4_od_int8.n1_7"),
          ("text_accuracy.preset_matched.n1_5.od_int8", "tab_success.fq_w4a4_od_int8.n1_5"),
          ("text_accuracy.preset_matched.pi05.od_int8", "tab_success.fq_w4a4_od_int8.pi05"),
          ("text_accuracy.preset_matched.n1_5.w4a4", "tab_success.fq_w4a4.n1_5"),   # N1.5 / pi0.5: the control is
          ("text_accuracy.preset_matched.pi05.w4a4", "tab_success.fq_w4a4.pi05"),   # the main W4A4 row
          ("tab_sota.footnote.pi05_bf16_successes", "tab_sota.footnote.holoq_float_rate")]
consistency = pd.DataFrame([{"count claim": a, "count": claims[a].value, "rate": 100 * claims[a].value / EPISODES_PER_ARM,
                             "printed rate claim": b, "printed": claims[b].printed,
                             "consistent": claims[b].agrees(100 * claims[a].value / EPISODES_PER_ARM)} for a, b in CHECKS])
consistency

# %% [markdown]
# ## Protocol settings stated in the tables

# %%
report.record_settings({
    "tab_success.caption.episodes_per_cell": "protocols/P3.json#parameters.episodes_per_arm",
    "text_limitations.episodes_per_arm": "protocols/P3.json#parameters.episodes_per_arm",
    "tab_sota.footnote.n17_initial_states_per_task": "protocols/libero_sota_n17.json#parameters.n17_initial_states_per_task",
    "tab_sota.footnote.n17_max_steps": "protocols/libero_sota_n17.json#parameters.n17_max_steps",
    "tab_sota.footnote.paired_tasks": "protocols/libero_sota_n17.json#parameters.paired_test_tasks",
    "tab_sota.footnote.pi05_trials_per_task": "protocols/libero_sota_n17.json#parameters.pi05_trials_per_task",
    "tab_sota.footnote.pi05_executed_actions": "protocols/libero_sota_n17.json#parameters.pi05_executed_actions",
    "tab_sota.footnote.holoq_trials_per_task": "protocols/libero_sota_n17.json#parameters.holoq_trials_per_task",
    "tab_sota.footnote.holoq_episodes": "protocols/libero_sota_n17.json#parameters.holoq_episodes",
    "tab_sota.footnote.holoq_calibration_trajectories":
        "protocols/libero_sota_n17.json#parameters.holoq_calibration_trajectories",
})
tasks = report.manifest_value("protocols/P3.json#parameters.tasks_per_suite") * \
    report.manifest_value("protocols/P3.json#parameters.suites|len")
_ = report.record_setting("text_limitations.simulator_tasks", tasks,
                          evidence="data_manifests/protocols/P3.json: tasks_per_suite x len(suites)")

# %% [markdown]
# ## Closed-loop campaigns recorded under results/
# A complete P3 arm (800 episodes) gives a Table success cell; partial logs are shown, not used.

# %%
CK = {"groot_n1.7_libero": "n1_7", "groot_n1.6_libero": "n1_6", "groot_n1.5_libero": "n1_5", "pi05_libero": "pi05"}
ARM = {None: "bf16_pytorch", "fq_w8a8": "fq_w8a8", "fq_w4a4": "fq_w4a4", "fq_w4a4_od8": "fq_w4a4_od_int8"}
files = sorted(Path(f) for f in glob.glob(str(root / CAMPAIGN_GLOB)))
camp_rows = []
if files:
    from fq.campaign.log import read_records
    from fq.campaign.stats import arm_table
    for f in files:
        recs = [r for r in read_records(f) if r["campaign"].upper().startswith("P3")]
        if not recs:
            continue
        for row in arm_table(recs):
            first = next(r for r in recs if r["arm"] == row["arm"])
            cid = None
            float_arm = first["preset"] is None and first["backend"] in ("float", "eager")
            if first["checkpoint"] in CK and first["preset"] in ARM and (first["preset"] is not None or float_arm):
                cid = f"tab_success.{ARM[first['preset']]}.{CK[first['checkpoint']]}"
            complete = row["episodes"] >= EPISODES_PER_ARM
            camp_rows.append({"log": f.name, "arm": row["arm"], "checkpoint": first["checkpoint"], "preset": first["preset"],
                              "episodes": row["episodes"], "success %": row["success_rate"], "claim": cid,
                              "complete": complete})
            if cid and complete and cid in claims:
                report.record_claim(cid, row["success_rate"], how="measured",
                                    evidence=f"{(f.relative_to(root) if f.is_relative_to(root) else f)}: arm {row['arm']}, {row['successes']}/{row['episodes']}")
camp = pd.DataFrame(camp_rows)
print(f"{len(files)} campaign log(s); {len(camp_rows)} P3 arm(s)" if files else
      "not run here: no P3 campaign logs under results/campaigns (the full tier runs them where LIBERO and the "
      "checkpoints are available)")
camp if len(camp) else None

# %%
recorded_here = {r["claim"] for r in camp_rows if r["complete"] and r["claim"]}
left = [c.id for c in mine if not c.recomputable and c.id not in recorded_here
        and c.id not in {"tab_success.caption.episodes_per_cell", "text_limitations.episodes_per_arm",
                         "text_limitations.simulator_tasks"} and not c.id.startswith("tab_sota.footnote.n17_")
        and c.id not in {f"tab_sota.footnote.{k}" for k in ("paired_tasks", "pi05_trials_per_task", "pi05_executed_actions",
                                                             "holoq_trials_per_task", "holoq_episodes",
                                                             "holoq_calibration_trajectories")}]
report.record_recorded(left, reason_if_missing="needs closed-loop LIBERO: its scene assets (hub download), the "
                                               "fine-tuned checkpoints and a GPU; paired p values also need per-task "
                                               "counts, which the paper does not print")
rows = report.claim_rows([c.id for c in mine])
rows["status"].str.split(":").str[0].value_counts()

# %% [markdown]
# ## Figure: Table sota's N1.7 block (paper) and this run's recomputed averages

# %%
sota = []
for row_key, label in (("bf16_pytorch", "BF16 PyTorch"), ("holoq_vla_port", "HoloQ-VLA"), ("duquant_port", "DuQuant"),
                       ("fq_w4a4", "FQ W4A4"), ("fq_w4a4_od_int8", "FQ W4A4 + o/d INT8")):
    for suite in ("spatial", "object", "goal", "long", "avg"):
        cid = f"tab_sota.n1_7.{row_key}.{suite}"
        sota.append({"suite": suite.capitalize() if suite != "avg" else "Avg.", "method": label, "source": "paper",
                     "SR (%)": claims[cid].value})
        if suite == "avg":
            v = next((r["value"] for r in rec if r["claim_id"] == cid), None)
            sota.append({"suite": "Avg.", "method": label, "source": "here", "SR (%)": v})
sota = pd.DataFrame(sota)
sota_chart = figures.paper_vs_here(sota, x="suite", y="SR (%)", color="method", y_domain=[75, 100], fmt=".1f",
                                   width=520, height=200, y_title="LIBERO success (%)",
                                   title="GR00T N1.7 LIBERO vs prior W4A4 recipes (bars: paper; black ticks: averages "
                                         "recomputed here from the suites)")
figures.save(sota_chart, "fig_sota_n17", png=PNG_PREVIEW)
sota_chart

# %% [markdown]
# ## Outputs

# %%
grid, cols = latex.source_grid("tab:success")
latex.write_fragment(latex.claim_grid(grid, cols, row_header="Method",
                                      caption="Table success (LIBERO P3 success, \\%, 800 episodes per cell).",
                                      midrules=[2], label="gen:success"), "tab_success")
g17, c17 = latex.source_grid("tab:sota", row_prefix="GR00T N1.7")
gpi, cpi = latex.source_grid("tab:sota", row_prefix="pi0.5")
assert c17 == cpi
latex.write_fragment(latex.claim_grid([(r.split(": ", 1)[1], ids) for r, ids in g17] + [(r.split(": ", 1)[1], ids) for r, ids in gpi],
                                      ["Spat.", "Obj.", "Goal", "Long", "Avg.", "Δ"], row_header="Method",
                                      midrules=[len(g17)], wide=True,
                                      caption="Table sota: LIBERO success against prior low-bit recipes "
                                              "(rows above the rule: GR00T N1.7; below: π0.5). Averages and deltas "
                                              "are recomputed from the printed suites.", label="gen:sota"), "tab_sota")
pm = [(ck, [f"text_accuracy.preset_matched.{k}.w4a4", f"text_accuracy.preset_matched.{k}.od_int8",
            f"text_accuracy.preset_matched.{k}.p"]) for ck, k in (("N1.6", "n1_6"), ("N1.7", "n1_7"), ("N1.5", "n1_5"),
                                                                   ("π0.5", "pi05"))]
latex.write_fragment(latex.claim_grid(pm, ["W4A4 control", "+ o/d INT8", "paired p"], row_header="Checkpoint",
                                      caption="Preset-matched o/d INT8 comparisons on LIBERO (successes of 800, "
                                              "paired t over 40 tasks).", label="gen:preset-matched"), "preset_matched")
latex.write_fragment(latex.figure_fragment("fig_sota_n17", "Table sota's GR00T N1.7 block as a figure (notebook 06).",
                                           "gen:fig-sota", wide=True), "fig_sota_n17")
report.save_artifact("libero", {"recomputed": rec, "consistency": consistency.to_dict("records"), "campaigns": camp_rows})
