"""Quantized checkpoints: safetensors (packed codes, scales, transform parameters, absorbed
norm gains) plus JSON metadata (kit version, preset and its hash, source checkpoint id,
revision and weight fingerprint, calibration manifest hash, per-site layout).

``load_quantized`` rebuilds the quantized modules on a freshly built float model and refuses
a model or preset that differs from the one the checkpoint was made from, saying what differs.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from . import __version__
from .errors import FQError
from .pipeline import QuantizedSite, replace_module
from .qlinear import QuantLinear, SitePrologue, WeightOnlyLinear
from .quant import unpack_int4
from .transforms import Transform, rotation_from_state

FORMAT = "fq-quantized/1"
TENSORS, META = "quantized.safetensors", "quantized.json"


class CheckpointMismatchError(FQError):
    """A quantized checkpoint does not belong to this source model or preset."""


def model_fingerprint(model: nn.Module) -> str:
    """sha256 over every parameter and buffer (name, dtype, shape, bytes) of the float model."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        if t is None:
            continue
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def file_sha256(path: str | Path | None) -> str | None:
    if path is None:
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_quantized(out_dir: str | Path, model: nn.Module, sites: list[QuantizedSite], *, preset, source_id: str,
                   source_revision: str | None, source_fingerprint: str, calibration_manifest: str | Path | None = None,
                   extra: dict | None = None) -> Path:
    """Write quantized.safetensors + quantized.json into ``out_dir``; returns the folder."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    layout = []
    for qs in sites:
        entry = {"site": qs.name, "role": qs.spread.get("role"), "group": qs.spread.get("group"),
                 "config": qs.config.to_dict(), "clip_ratio": qs.clip_ratio, "gain_absorbed": qs.gain_absorbed,
                 "norm": qs.spread.get("norm"), "consumers": []}
        if qs.prologue is not None:
            p = qs.prologue
            rot = p.transform.rotation.state()
            entry["prologue"] = {"bits": p.bits, "granularity": p.granularity, "static_delta": p.static_delta,
                                 "rotation": {k: v for k, v in rot.items() if not isinstance(v, torch.Tensor)},
                                 "d_in": p.d_in is not None, "d_out": p.d_out is not None}
            for k, v in rot.items():
                if isinstance(v, torch.Tensor):
                    tensors[f"{qs.name}/rotation/{k}"] = v.contiguous()
            for k in ("d_in", "d_out"):
                if getattr(p, k) is not None:
                    tensors[f"{qs.name}/prologue/{k}"] = getattr(p, k).contiguous()
        if qs.gain_absorbed and entry["norm"]:
            norm = model.get_submodule(entry["norm"])
            for pname, prm in norm.named_parameters(recurse=False):
                tensors[f"{entry['norm']}/norm/{pname}"] = prm.detach().contiguous()
        for name, m in qs.modules.items():
            kind = "quant" if isinstance(m, QuantLinear) else "weight_only"
            entry["consumers"].append({"name": name, "kind": kind, "bits": m.bits, "in": m.in_features,
                                       "out": m.out_features, "bias": m.bias is not None,
                                       "compute_dtype": str(m.weight.dtype).removeprefix("torch.")})
            # own copies: after fq.qlinear.fuse_site_gemms these are views of one stacked buffer
            # (a SiteGemm's or a SiteWeightOnly's); the stacked layout itself is never saved
            tensors[f"{name}/weight_codes"] = m.weight_codes.detach().to("cpu", copy=True)
            tensors[f"{name}/weight_scale"] = m.weight_scale.detach().to("cpu", copy=True)
            if m.bias is not None:
                tensors[f"{name}/bias"] = m.bias.detach().to("cpu", copy=True)
        layout.append(entry)
    meta = {"format": FORMAT, "kit_version": __version__, "preset": preset.name, "preset_sha256": preset.sha256,
            "source_id": source_id, "source_revision": source_revision, "source_fingerprint": source_fingerprint,
            "calibration_manifest_sha256": file_sha256(calibration_manifest),
            "calibration_manifest": None if calibration_manifest is None else Path(calibration_manifest).name,
            "sites": layout, **(extra or {})}
    tmp = out / (TENSORS + ".tmp")
    save_file(tensors, str(tmp), metadata={"format": FORMAT, "preset_sha256": preset.sha256})
    tmp.replace(out / TENSORS)
    (out / META).write_text(json.dumps(meta, indent=1))
    return out


def read_metadata(ckpt_dir: str | Path) -> dict:
    p = Path(ckpt_dir) / META
    if not p.exists():
        raise FQError(f"{ckpt_dir}: no {META} (not a quantized checkpoint folder)")
    meta = json.loads(p.read_text())
    if meta.get("format") != FORMAT:
        raise FQError(f"{p}: field 'format' is {meta.get('format')!r}, expected {FORMAT!r}")
    return meta


def load_quantized(ckpt_dir: str | Path, model: nn.Module, *, preset=None, source_id: str | None = None,
                   backend: str = "auto") -> dict:
    """Rebuild the quantized modules of ``ckpt_dir`` on the float ``model`` (in place).

    Refuses, with a message naming what differs, a model whose weights do not match the
    checkpoint's source fingerprint, another source id, or another preset.
    """
    meta = read_metadata(ckpt_dir)
    problems = []
    if source_id is not None and source_id != meta["source_id"]:
        problems.append(f"source id: checkpoint was made from '{meta['source_id']}', this model is '{source_id}'")
    fp = model_fingerprint(model)
    if fp != meta["source_fingerprint"]:
        problems.append(f"source weights: fingerprint {fp[:12]} differs from the checkpoint's source "
                        f"{meta['source_fingerprint'][:12]} (another checkpoint or revision)")
    if preset is not None and preset.sha256 != meta["preset_sha256"]:
        problems.append(f"preset: checkpoint used '{meta['preset']}' ({meta['preset_sha256'][:12]}), "
                        f"requested '{preset.name}' ({preset.sha256[:12]})")
    if problems:
        raise CheckpointMismatchError(f"{ckpt_dir}: refusing to load: " + "; ".join(problems))
    t = load_file(str(Path(ckpt_dir) / TENSORS))
    for entry in meta["sites"]:
        site = entry["site"]
        prologue = None
        if "prologue" in entry:
            pm = entry["prologue"]
            rot_state = dict(pm["rotation"])
            for k in list(t):
                if k.startswith(f"{site}/rotation/"):
                    rot_state[k.rsplit("/", 1)[1]] = t[k]
            transform = Transform(rotation=rotation_from_state(rot_state),
                                  d_in=t.get(f"{site}/prologue/d_in"), d_out=t.get(f"{site}/prologue/d_out"))
            prologue = SitePrologue(site, transform, pm["bits"], entry["clip_ratio"], pm["granularity"],
                                    pm["static_delta"], backend)
        if entry["gain_absorbed"] and entry["norm"]:
            norm = model.get_submodule(entry["norm"])
            with torch.no_grad():
                for pname, prm in norm.named_parameters(recurse=False):
                    prm.copy_(t[f"{entry['norm']}/norm/{pname}"])
        for c in entry["consumers"]:
            packed = t[f"{c['name']}/weight_codes"]
            codes = unpack_int4(packed) if c["bits"] == 4 else packed
            bias = t.get(f"{c['name']}/bias")
            dtype = getattr(torch, c.get("compute_dtype", "float32"))
            if c["kind"] == "quant":
                mod = QuantLinear(c["name"], codes, t[f"{c['name']}/weight_scale"], bias, c["bits"], prologue, dtype)
            else:
                mod = WeightOnlyLinear(c["name"], codes, t[f"{c['name']}/weight_scale"], bias, c["bits"], backend, dtype,
                                       site=site)
            replace_module(model, c["name"], mod)
    return meta
