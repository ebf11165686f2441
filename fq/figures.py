"""Static figures: altair charts saved as SVG and PDF through vl-convert (no matplotlib).

Notebooks compute with ``fq`` and hand plain data (numbers, matrices, DataFrames) to the
chart builders here; :func:`save` writes ``figures/<name>.svg`` and ``figures/<name>.pdf``
(and a PNG preview on request). Methods keep one colour across every figure
(:data:`METHOD_COLORS`); values reported by the paper and values obtained here are told
apart by :data:`SOURCE_ORDER` ("paper" filled, "here" outlined).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import altair as alt
import numpy as np
import pandas as pd

__all__ = ["METHOD_COLORS", "METHOD_ORDER", "SOURCE_ORDER", "save", "spec_digest", "figures_dir", "method_scale",
           "heatmap", "hex_table", "row_panel", "stack_panels", "grouped_bars", "paper_vs_here", "scatter_labeled",
           "lines", "to_svg", "to_png"]

METHOD_COLORS: dict[str, str] = {
    "BF16 PyTorch": "#6b6b6b",
    "BF16": "#6b6b6b",
    "TRT BF16": "#b8a13a",
    "FQ W8A8": "#1f77b4",
    "FQ W4A4": "#ff7f0e",
    "FQ W4A4 + o/d INT8": "#2ca02c",
    "ModelOpt W8A8 SQ": "#9467bd",
    "ModelOpt W4A16 AWQ": "#8c564b",
    "HoloQ-VLA": "#e377c2",
    "DuQuant": "#17becf",
    "QuantVLA variant": "#bcbd22",
    "SmoothQuant": "#7f7f7f",
    "float": "#6b6b6b",
    "W8A8": "#1f77b4",
    "W4A4": "#ff7f0e",
    "W4A4 + o/d INT8": "#2ca02c",
}
METHOD_ORDER = list(METHOD_COLORS)
SOURCE_ORDER = ["paper", "here"]

_FONT = "DejaVu Sans, Helvetica, Arial, sans-serif"
_CONFIG = {"font": _FONT, "axis": {"labelFontSize": 10, "titleFontSize": 11},
           "legend": {"labelFontSize": 10, "titleFontSize": 11, "labelLimit": 260},
           "title": {"fontSize": 12, "anchor": "start"}, "view": {"stroke": None}}


def figures_dir() -> Path:
    """``$FQ_FIGURES_DIR`` or ``<repo>/figures``."""
    import os
    from fq.report import repo_root
    d = os.environ.get("FQ_FIGURES_DIR")
    return Path(d) if d else repo_root() / "figures"


def _spec(chart: alt.TopLevelMixin) -> dict:
    spec = chart.to_dict()
    cfg = spec.setdefault("config", {})
    for k, v in _CONFIG.items():
        if isinstance(v, dict):
            cfg.setdefault(k, {})
            for kk, vv in v.items():
                cfg[k].setdefault(kk, vv)
        else:
            cfg.setdefault(k, v)
    return spec


def to_svg(chart) -> str:
    import vl_convert as vlc
    return vlc.vegalite_to_svg(_spec(chart))


def to_png(chart, scale: float = 1.5) -> bytes:
    import vl_convert as vlc
    return vlc.vegalite_to_png(_spec(chart), scale=scale)


_DIGEST_TAG = "fq.figures spec"


def spec_digest(spec: dict) -> str:
    """SHA-256 of a Vega-Lite spec (data included) and the vl-convert version that renders it, in
    the canonical JSON of :func:`fq.manifests.manifest_hash`: equal digests render the same figure."""
    import vl_convert as vlc
    from fq.manifests import manifest_hash
    return manifest_hash({"vl-convert": vlc.__version__, "spec": spec})


def save(chart, name: str, directory: Path | None = None, *, png: bool = False, scale: float = 1.5) -> dict[str, Path]:
    """Write ``<name>.svg`` and ``<name>.pdf`` (and ``<name>.png`` when asked) into ``figures/``.

    vl-convert's PDF is not byte-stable (the order of its font resources changes from one process
    to the next), so the SVG ends with a comment naming the rendered spec (:func:`spec_digest`) and
    the PDF is rewritten only where that digest changes or the PDF is missing: regenerating the
    figures from unchanged data leaves a checkout clean.
    """
    import vl_convert as vlc
    d = Path(directory) if directory is not None else figures_dir()
    d.mkdir(parents=True, exist_ok=True)
    spec = _spec(chart)
    out = {"svg": d / f"{name}.svg", "pdf": d / f"{name}.pdf"}
    stamp = f"<!-- {_DIGEST_TAG} {spec_digest(spec)} -->"
    same = (out["pdf"].is_file() and out["svg"].is_file()
            and out["svg"].read_text().rstrip().endswith(stamp))
    if not same:
        out["svg"].write_text(vlc.vegalite_to_svg(spec).rstrip() + "\n" + stamp + "\n")
        out["pdf"].write_bytes(vlc.vegalite_to_pdf(spec))
    if png:
        out["png"] = d / f"{name}.png"
        out["png"].write_bytes(vlc.vegalite_to_png(spec, scale=scale))
    return out


_PALETTE = ["#4c78a8", "#f58518", "#54a24b", "#e45756", "#72b7b2", "#b279a2", "#ff9da6", "#9d755d", "#bab0ac",
            "#eeca3b"]


def method_scale(methods: Iterable[str]) -> alt.Scale:
    """A colour scale giving every method its fixed colour (other categories take a palette in order)."""
    dom = [m for m in dict.fromkeys(methods)]
    rng, k = [], 0
    for m in dom:
        if m in METHOD_COLORS:
            rng.append(METHOD_COLORS[m])
        else:
            rng.append(_PALETTE[k % len(_PALETTE)])
            k += 1
    return alt.Scale(domain=dom, range=rng)


# ---------------------------------------------------------------------------- matrices

def heatmap(matrix, title: str = "", *, fmt: str = ".2f", text: bool = True, cell: int = 22,
            scheme: str = "redblue", symmetric: bool = True, domain: tuple[float, float] | None = None,
            row_labels: Sequence[str] | None = None, col_labels: Sequence[str] | None = None,
            row_title: str = "", col_title: str = "", integer: bool = False) -> alt.LayerChart:
    """A matrix as coloured cells with its values written in them (toy matrices of Fig. fold)."""
    m = np.asarray(matrix, dtype=float)
    if m.ndim == 1:
        m = m[:, None]
    n, k = m.shape
    rl = list(row_labels) if row_labels is not None else [str(i) for i in range(n)]
    cl = list(col_labels) if col_labels is not None else [str(j) for j in range(k)]
    df = pd.DataFrame([{"r": rl[i], "c": cl[j], "v": float(m[i, j]),
                        "t": (f"{int(round(m[i, j]))}" if integer else format(m[i, j], fmt))}
                       for i in range(n) for j in range(k)])
    if domain is None:
        a = float(np.abs(m).max()) if m.size else 1.0
        a = a if a > 0 else 1.0
        domain = (-a, a) if symmetric else (float(m.min()), float(m.max()))
    scale = alt.Scale(scheme=scheme, domain=list(domain), reverse=scheme == "redblue")
    base = alt.Chart(df).encode(
        x=alt.X("c:O", sort=cl, title=col_title or None, axis=alt.Axis(labelAngle=0, ticks=False, labelFontSize=8)),
        y=alt.Y("r:O", sort=rl, title=row_title or None, axis=alt.Axis(ticks=False, labelFontSize=8)))
    rect = base.mark_rect(stroke="white", strokeWidth=0.5).encode(color=alt.Color("v:Q", scale=scale, legend=None),
                                                                  tooltip=["r", "c", "v"])
    layers = [rect]
    if text:
        thr = 0.6 * max(abs(domain[0]), abs(domain[1]))
        layers.append(base.mark_text(fontSize=7).encode(
            text="t:N", color=alt.condition(f"abs(datum.v) > {thr}", alt.value("white"), alt.value("black"))))
    return alt.layer(*layers).properties(title=title, width=cell * k, height=cell * n)


def hex_table(rows: Sequence[Sequence[str]], title: str = "", *, col_labels: Sequence[str] | None = None,
              cell_w: int = 30, cell_h: int = 18) -> alt.Chart:
    """A small grid of text (e.g. packed INT4 bytes in hex)."""
    n = len(rows)
    k = max(len(r) for r in rows) if rows else 0
    cl = list(col_labels) if col_labels is not None else [str(j) for j in range(k)]
    df = pd.DataFrame([{"r": str(i), "c": cl[j], "t": rows[i][j]} for i in range(n) for j in range(len(rows[i]))])
    base = alt.Chart(df).encode(x=alt.X("c:O", sort=cl, title=None, axis=alt.Axis(labelAngle=0, ticks=False, labelFontSize=8)),
                                y=alt.Y("r:O", title=None, axis=alt.Axis(ticks=False, labelFontSize=8)))
    rect = base.mark_rect(fill="#f3f3f3", stroke="white")
    txt = base.mark_text(font="DejaVu Sans Mono, Courier New, monospace", fontSize=8).encode(text="t:N")
    return alt.layer(rect, txt).properties(title=title, width=cell_w * k, height=cell_h * n)


def _op(symbol: str, height: int = 60) -> alt.Chart:
    df = pd.DataFrame([{"x": 0, "y": 0, "t": symbol}])
    return alt.Chart(df).mark_text(fontSize=16).encode(
        x=alt.X("x:Q", axis=None), y=alt.Y("y:Q", axis=None), text="t:N").properties(width=18, height=height)


def row_panel(items: Sequence, title: str = "") -> alt.HConcatChart:
    """A row of charts; a plain string item becomes an operator symbol between them ("×", "=", "→")."""
    charts = [(_op(it) if isinstance(it, str) else it) for it in items]
    out = alt.hconcat(*charts, spacing=6).resolve_scale(color="independent")
    return out.properties(title=alt.TitleParams(title, fontSize=12, anchor="start")) if title else out


def stack_panels(panels: Sequence, title: str = "") -> alt.VConcatChart:
    out = alt.vconcat(*panels, spacing=18)
    if title:
        out = out.properties(title=alt.TitleParams(title, fontSize=13, anchor="start"))
    return out.resolve_scale(color="independent")


# ---------------------------------------------------------------------------- bars, points, lines

def _facet_header(limit: int) -> alt.Header:
    """Facet labels in bold, cut to their panel's size so neighbours do not overlap."""
    return alt.Header(labelFontSize=10, labelFontWeight="bold", labelLimit=limit)


def grouped_bars(df: pd.DataFrame, *, x: str, y: str, color: str, column: str | None = None, row: str | None = None,
                 labels: bool = True, fmt: str = ".1f", title: str = "", y_title: str | None = None,
                 x_title: str | None = None, log: bool = False, y_domain: Sequence[float] | None = None,
                 width: int = 220, height: int = 180, color_order: Sequence[str] | None = None,
                 x_order: Sequence[str] | None = None, opacity: str | None = None,
                 independent_y: bool = False) -> alt.Chart:
    """Bars of ``y`` per ``x``, one bar per ``color`` side by side (xOffset), optional facets."""
    corder = list(color_order) if color_order is not None else list(dict.fromkeys(df[color]))
    cscale = method_scale(corder)
    yscale = alt.Scale(type="log") if log else (alt.Scale(domain=list(y_domain)) if y_domain else alt.Scale(zero=True))
    xs = alt.X(f"{x}:N", sort=list(x_order) if x_order else list(dict.fromkeys(df[x])), title=x_title,
               axis=alt.Axis(labelAngle=0 if df[x].astype(str).str.len().max() < 12 else -30, labelLimit=220))
    enc = {"x": xs, "y": alt.Y(f"{y}:Q", title=y_title or y, scale=yscale, stack=None),
           "color": alt.Color(f"{color}:N", scale=cscale, sort=corder, title=None, legend=alt.Legend(orient="bottom", columns=3)),
           "tooltip": [alt.Tooltip(c) for c in df.columns]}
    if color != x and int(df.groupby(x)[color].nunique().max()) > 1:
        enc["xOffset"] = alt.XOffset(f"{color}:N", sort=corder, scale=alt.Scale(domain=corder))
    if opacity:
        enc["opacity"] = alt.Opacity(f"{opacity}:N", scale=alt.Scale(domain=SOURCE_ORDER, range=[1.0, 0.45]), title=None)
    base = alt.Chart(df).encode(**enc)
    layers = [base.mark_bar(clip=True)]
    if labels:
        layers.append(base.mark_text(dy=-4, fontSize=7, baseline="bottom").encode(
            text=alt.Text(f"{y}:Q", format=fmt), color=alt.value("#333")))
    ch = alt.layer(*layers, data=df).properties(width=width, height=height)
    if column or row:
        fac = {}
        if column:
            fac["column"] = alt.Column(f"{column}:N", title=None, sort=list(dict.fromkeys(df[column])),
                                       header=_facet_header(width))
        if row:
            fac["row"] = alt.Row(f"{row}:N", title=None, sort=list(dict.fromkeys(df[row])),
                                 header=_facet_header(height))
        ch = ch.facet(**fac)
        if independent_y:
            ch = ch.resolve_scale(y="independent")
    return ch.properties(title=title) if title else ch


def stacked_bars(df: pd.DataFrame, *, x: str, y: str, color: str, column: str | None = None, title: str = "",
                 y_title: str | None = None, x_order: Sequence[str] | None = None,
                 color_order: Sequence[str] | None = None, width: int = 220, height: int = 180,
                 total_fmt: str = ".1f") -> alt.Chart:
    """One bar per ``x`` made of its ``color`` parts (e.g. an arm's latency by component), the
    total printed above each bar; optional facets by ``column`` with their own y scales."""
    corder = list(color_order) if color_order is not None else list(dict.fromkeys(df[color]))
    xorder = list(x_order) if x_order is not None else list(dict.fromkeys(df[x]))
    xs = alt.X(f"{x}:N", sort=xorder, title=None,
               axis=alt.Axis(labelAngle=0 if df[x].astype(str).str.len().max() < 12 else -30, labelLimit=220))
    # the layers take their data from the layer chart (below), so a facet splits it: a layer
    # with data of its own would show every run's rows in every panel
    bars = alt.Chart().mark_bar().encode(
        x=xs, y=alt.Y(f"sum({y}):Q", title=y_title or y, stack="zero"),
        color=alt.Color(f"{color}:N", sort=corder, scale=alt.Scale(domain=corder, scheme="tableau10"), title=None,
                        legend=alt.Legend(orient="bottom", columns=2)),
        order=alt.Order("_part:Q"), tooltip=[alt.Tooltip(c) for c in df.columns if c != "_part"])
    totals = alt.Chart().mark_text(dy=-4, fontSize=8, baseline="bottom", color="#333").encode(
        x=xs, y=alt.Y(f"sum({y}):Q"), text=alt.Text(f"sum({y}):Q", format=total_fmt))
    data = df.assign(_part=df[color].map({c: i for i, c in enumerate(corder)}))
    ch = alt.layer(bars, totals, data=data).properties(width=width, height=height)
    if column:
        ch = ch.facet(column=alt.Column(f"{column}:N", title=None, sort=list(dict.fromkeys(df[column])),
                                        header=_facet_header(width)))
        ch = ch.resolve_scale(y="independent")
    return ch.properties(title=title) if title else ch


def paper_vs_here(df: pd.DataFrame, *, x: str, y: str = "value", source: str = "source", color: str | None = None,
                  column: str | None = None, title: str = "", y_title: str | None = None, fmt: str = ".1f",
                  width: int = 240, height: int = 180, log: bool = False, y_domain=None,
                  color_order: Sequence[str] | None = None, x_order: Sequence[str] | None = None,
                  independent_y: bool = False) -> alt.Chart:
    """Reported values as bars (labelled) and the values obtained here as black ticks on them.

    ``df`` has one row per (x, [color], source) with ``source`` in {"paper", "here"}; rows with a
    missing ``y`` are dropped (not run here), so a bar without a tick means nothing was obtained
    on this machine, and a tick at the top of its bar means the value here matches.
    """
    d = df.dropna(subset=[y]).copy()
    color = color or x
    corder = list(color_order) if color_order is not None else list(dict.fromkeys(df[color]))
    yscale = alt.Scale(type="log") if log else (alt.Scale(domain=list(y_domain)) if y_domain else alt.Scale(zero=True))
    xorder = list(x_order) if x_order else list(dict.fromkeys(df[x]))
    enc = dict(
        x=alt.X(f"{x}:N", sort=xorder, title=None,
                axis=alt.Axis(labelAngle=0 if df[x].astype(str).str.len().max() < 12 else -30, labelLimit=220)),
        y=alt.Y(f"{y}:Q", title=y_title or y, scale=yscale, stack=None),
        tooltip=[alt.Tooltip(c) for c in d.columns])
    if color != x and int(d.groupby(x)[color].nunique().max()) > 1:
        enc["xOffset"] = alt.XOffset(f"{color}:N", sort=corder, scale=alt.Scale(domain=corder))
    cs = method_scale(corder)
    paper = alt.Chart(d[d[source] == "paper"]).encode(**enc)
    bars = paper.mark_bar(clip=True).encode(color=alt.Color(f"{color}:N", scale=cs, sort=corder, title=None,
                                                            legend=alt.Legend(orient="bottom", columns=3)))
    txt = paper.mark_text(dy=-3, fontSize=7, baseline="bottom").encode(text=alt.Text(f"{y}:Q", format=fmt))
    here = alt.Chart(d[d[source] == "here"]).encode(**enc).mark_tick(color="black", thickness=2.5, clip=True)
    ch = alt.layer(bars, txt, here).properties(width=width, height=height)
    if column:
        ch = ch.facet(column=alt.Column(f"{column}:N", title=None, sort=list(dict.fromkeys(d[column])),
                                        header=alt.Header(labelFontSize=11, labelFontWeight="bold")), data=d)
        if independent_y:
            ch = ch.resolve_scale(y="independent", x="independent")
    return ch.properties(title=title) if title else ch


def scatter_labeled(df: pd.DataFrame, *, x: str, y: str, label: str, color: str | None = None, title: str = "",
                    x_title: str | None = None, y_title: str | None = None, width: int = 260, height: int = 200,
                    x_domain=None, y_domain=None, shape: str | None = None) -> alt.LayerChart:
    """Points with text labels (teaser (a): latency vs success)."""
    color = color or label
    corder = list(dict.fromkeys(df[color]))
    enc = dict(x=alt.X(f"{x}:Q", title=x_title or x, scale=alt.Scale(domain=list(x_domain), zero=False) if x_domain else alt.Scale(zero=False)),
               y=alt.Y(f"{y}:Q", title=y_title or y, scale=alt.Scale(domain=list(y_domain)) if y_domain else alt.Scale(zero=False)),
               tooltip=[alt.Tooltip(c) for c in df.columns])
    base = alt.Chart(df).encode(**enc)
    pt_enc = {"color": alt.Color(f"{color}:N", scale=method_scale(corder), sort=corder, legend=None)}
    if shape:
        pt_enc["shape"] = alt.Shape(f"{shape}:N", title=None, legend=alt.Legend(orient="bottom"))
    pts = base.mark_point(size=70, filled=True).encode(**pt_enc)
    txt = base.mark_text(align="left", dx=6, dy=-6, fontSize=8).encode(text=f"{label}:N")
    return alt.layer(pts, txt).properties(title=title, width=width, height=height)


def lines(df: pd.DataFrame, *, x: str, y: str, color: str, title: str = "", x_title: str | None = None,
          y_title: str | None = None, logx: bool = False, logy: bool = False, width: int = 260, height: int = 180,
          points: bool = True, color_order: Sequence[str] | None = None, dash: str | None = None) -> alt.Chart:
    corder = list(color_order) if color_order is not None else list(dict.fromkeys(df[color]))
    pal = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2"]
    rng = [METHOD_COLORS.get(c, pal[i % len(pal)]) for i, c in enumerate(corder)]
    enc = dict(x=alt.X(f"{x}:Q", title=x_title or x, scale=alt.Scale(type="log") if logx else alt.Scale(zero=False)),
               y=alt.Y(f"{y}:Q", title=y_title or y, scale=alt.Scale(type="log") if logy else alt.Scale(zero=False)),
               color=alt.Color(f"{color}:N", scale=alt.Scale(domain=corder, range=rng), sort=corder, title=None,
                               legend=alt.Legend(orient="bottom", columns=2)),
               tooltip=[alt.Tooltip(c) for c in df.columns])
    if dash:
        enc["strokeDash"] = alt.StrokeDash(f"{dash}:N", title=None)
    ch = alt.Chart(df).mark_line(point=points).encode(**enc)
    return ch.properties(title=title, width=width, height=height)
