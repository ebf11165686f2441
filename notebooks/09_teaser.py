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
# # 09 · Teaser (Fig. teaser)
#
# (a) GR00T N1.7 on Orin: observation-to-action latency against real-robot success on SO-101 T4
# (20 trials per configuration); (b) LIBERO success on N1.7 against the emulated HoloQ-VLA and
# DuQuant ports (Table sota). The figure is regenerated from the paper's printed numbers; the
# points whose latency the paper does not print (eager BF16 and the ModelOpt arms on Orin) are
# listed instead of drawn. The o/d INT8 cost (1 ms) is recomputed from the printed latencies.

# %% tags=["parameters"]
TIER = "smoke"
PNG_PREVIEW = False

# %%
import pandas as pd

from fq import figures, latex, report
from fq.reported import load_reported, recompute

claims = load_reported()

# %% [markdown]
# ## Claims of the caption

# %%
report.record_claim("fig_teaser.od_int8_cost_ms", recompute("text_latency.od_cost.orin.n1_7"), how="recomputed",
                    note="Orin N1.7 o/d INT8 latency minus W4A4 latency (120 - 119 ms)",
                    evidence="inputs: " + ", ".join(claims["text_latency.od_cost.orin.n1_7"].inputs))
report.record_setting("fig_teaser.trials_per_configuration",
                      report.manifest_value("protocols/real_robot.json#parameters.trials_per_task_per_arm"),
                      evidence="data_manifests/protocols/real_robot.json: trials_per_task_per_arm")
report.record_recorded(["fig_teaser.t4_fq_w4a4", "fig_teaser.t4_fq_w4a4_od_int8"],
                       reason_if_missing="physical SO-101 trials on a Jetson AGX Orin (no robot here)")
report.claim_rows(source="fig:teaser")

# %% [markdown]
# ## (a) latency vs T4 success, (b) LIBERO success

# %%
LAT = {"TRT BF16": "text_latency.orin.n1_7.trt_float_ms", "FQ W8A8": "text_latency.orin.n1_7.fq_w8a8_ms",
       "FQ W4A4": "text_latency.orin.n1_7.fq_w4a4_ms", "FQ W4A4 + o/d INT8": "text_latency.orin.n1_7.fq_w4a4_od_int8_ms"}
T4 = {"BF16 PyTorch": "tab_robot.bf16_pytorch.t4", "TRT BF16": "tab_robot.trt_bf16.t4", "FQ W8A8": "tab_robot.fq_w8a8.t4",
      "FQ W4A4": "tab_robot.fq_w4a4.t4", "FQ W4A4 + o/d INT8": "tab_robot.fq_w4a4_od_int8.t4",
      "ModelOpt W8A8 SQ": "tab_robot.modelopt_w8a8_sq.t4", "ModelOpt W4A16 AWQ": "tab_robot.modelopt_w4a16_awq.t4"}
pts = pd.DataFrame([{"method": m, "latency (ms)": claims[LAT[m]].value if m in LAT else None,
                     "T4 SR (%)": claims[T4[m]].value} for m in T4])
missing = pts[pts["latency (ms)"].isna()]["method"].tolist()
print("not drawn in (a), Orin latency not printed in the paper's text:", ", ".join(missing))
pts

# %%
a = figures.scatter_labeled(pts.dropna(), x="latency (ms)", y="T4 SR (%)", label="method", width=300, height=220,
                            x_domain=[110, 150], y_domain=[55, 85],
                            title="(a) N1.7 on Orin: latency vs SO-101 T4 success (upper left is better)")
SOTA = {"BF16 PyTorch": "bf16_pytorch", "HoloQ-VLA": "holoq_vla_port", "DuQuant": "duquant_port", "FQ W4A4": "fq_w4a4",
        "FQ W4A4 + o/d INT8": "fq_w4a4_od_int8"}
# Recomputed for the ticks only: these claims are notebook 06's to record.
rec = {f"tab_sota.n1_7.{k}.avg": recompute(f"tab_sota.n1_7.{k}.avg", claims) for k in SOTA.values()}
sr = pd.DataFrame([{"method": m + ("†" if k.endswith("_port") else ""), "color": m, "source": s,
                    "LIBERO SR (%)": claims[f"tab_sota.n1_7.{k}.avg"].value if s == "paper" else rec.get(f"tab_sota.n1_7.{k}.avg")}
                   for m, k in SOTA.items() for s in ("paper", "here")])
b = figures.paper_vs_here(sr, x="method", y="LIBERO SR (%)", color="color", y_domain=[90, 97], fmt=".1f", width=300,
                          height=220, color_order=list(SOTA),
                          title="(b) LIBERO SR on N1.7 (†: emulated ports; ticks: averages recomputed here)")
teaser = figures.alt.hconcat(a, b, spacing=40).resolve_scale(color="independent")
figures.save(teaser, "fig_teaser", png=PNG_PREVIEW)
teaser

# %% [markdown]
# ## Outputs

# %%
latex.write_fragment(latex.figure_fragment(
    "fig_teaser", "Fig.~teaser regenerated from the paper's printed numbers (notebook 09). Not drawn in (a): "
    + latex.escape(", ".join(missing)) + " (their Orin latency is not printed in the text).", "gen:fig-teaser",
    wide=True), "fig_teaser")
latex.write_fragment(latex.claim_grid([(claims[c].column, [c]) for c in claims.ids(source="fig:teaser")], ["value"],
                                      row_header="Fig. teaser caption", caption="Numbers of the teaser's caption.",
                                      label="gen:teaser"), "teaser_claims")
report.save_artifact("teaser", {"points": pts.to_dict("records"), "not_drawn": missing})
