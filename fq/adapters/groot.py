"""GR00T N1.7 (lerobot 0.6.1, ``lerobot.policies.groot.groot_n1_7.GR00TN17``): its sites.

The module paths below are the ones docs/model_structure.md maps; nothing else in the kit
names them. Groups and roles (the preset keys):

- ``language`` (the Qwen3-VL text layers lerobot keeps, ``select_layer``): ``qkv`` (q/k/v
  after ``input_layernorm``, Qwen3 "w" gain absorbed), ``o``, ``gateup`` (after
  ``post_attention_layernorm``, gain absorbed), ``down``.
- ``expert`` = the action head:
  - vl_self_attention blocks: ``qkv`` (after ``norm1``, LayerNorm gain and bias absorbed),
    ``o`` (``to_out.0``), ``ff_up`` (``ff.net.0.proj`` after ``norm3``, gain and bias absorbed),
    ``ff_down`` (``ff.net.2``);
  - DiT blocks: ``qkv`` (self-attention blocks) / ``cross_q`` (cross-attention blocks' ``to_q``),
    both after ``norm1`` = AdaLayerNorm: no static gain, so D_i stays in the runtime prologue
    (the modulation linears are quantized weight-only themselves, nothing is absorbed into
    them); ``cross_kv``: ONE site whose consumers are ``to_k``/``to_v`` of every
    cross-attention block: they all read ``vl_embeds``, the same tensor at every block and
    every denoising step (calibrated once per policy call, quantized once per call by the
    shared prologue); ``o``; ``ff_up`` (after ``norm3``, a LayerNorm without affine
    parameters: nothing to absorb into); ``ff_down``;
  - ``adaln``: ``norm1.linear`` of every DiT block and ``proj_out_1``, all reading
    ``silu(temb)``: weight-only INT4 with float activations (preset role ``adaln``).

Stays floating point: the vision tower, every norm, attention arithmetic, residuals, the
timestep encoder, ``proj_out_2``, the CategorySpecificLinear state/action encoders and the
action decoder. ``backbone.model.lm_head`` and the final text norm are computed by lerobot but
never reach the actions: they are not sites (neither calibrated nor quantized).
"""
from __future__ import annotations

from torch import nn

from ..model import SiteSpec
from ..policies.runtime import VLAAdapter
from .registry import register

LANGUAGE = "backbone.model.model.language_model"
VL_SELF_ATTENTION = "action_head.vl_self_attention"
DIT = "action_head.model"


def _in(model: nn.Module, name: str) -> int:
    return model.get_submodule(name).in_features


def _affine(model: nn.Module, name: str) -> bool:
    return getattr(model.get_submodule(name), "weight", None) is not None


def _site(model, name, role, consumers, group, **kw) -> SiteSpec:
    return SiteSpec(name, role, consumers, group=group, channels=_in(model, consumers[0]), **kw)


def _language_sites(model: nn.Module) -> list[SiteSpec]:
    specs = []
    for i in range(len(model.get_submodule(f"{LANGUAGE}.layers"))):
        p = f"{LANGUAGE}.layers.{i}"
        a, m = f"{p}.self_attn", f"{p}.mlp"
        specs += [
            _site(model, f"{p}.qkv", "qkv", [f"{a}.q_proj", f"{a}.k_proj", f"{a}.v_proj"], "language",
                  norm=f"{p}.input_layernorm", norm_convention="weight",
                  note="Qwen3-VL RMSNorm (w * h): D_i absorbed into the gain"),
            _site(model, f"{p}.o", "o", [f"{a}.o_proj"], "language"),
            _site(model, f"{p}.gateup", "gateup", [f"{m}.gate_proj", f"{m}.up_proj"], "language",
                  norm=f"{p}.post_attention_layernorm", norm_convention="weight",
                  note="Qwen3-VL RMSNorm (w * h): D_i absorbed into the gain"),
            _site(model, f"{p}.down", "down", [f"{m}.down_proj"], "language"),
        ]
    return specs


def _layernorm_kw(model: nn.Module, norm: str, note: str) -> dict:
    if not _affine(model, norm):
        return {"note": f"{note}; LayerNorm without affine parameters: D_i applied in the prologue"}
    has_bias = getattr(model.get_submodule(norm), "bias", None) is not None
    return {"norm": norm, "norm_convention": "weight", "norm_bias": "bias" if has_bias else None,
            "note": f"{note}; LayerNorm gain{' and bias' if has_bias else ''} absorb D_i"}


def _vl_self_attention_sites(model: nn.Module) -> list[SiteSpec]:
    vlsa = model.get_submodule(VL_SELF_ATTENTION)
    blocks = getattr(vlsa, "transformer_blocks", None)
    if blocks is None:          # vl_self_attention_cfg with num_layers = 0 gives nn.Identity
        return []
    specs = []
    for i in range(len(blocks)):
        p = f"{VL_SELF_ATTENTION}.transformer_blocks.{i}"
        a = f"{p}.attn1"
        specs += [
            _site(model, f"{p}.qkv", "qkv", [f"{a}.to_q", f"{a}.to_k", f"{a}.to_v"], "expert",
                  **_layernorm_kw(model, f"{p}.norm1", "vl_self_attention norm1")),
            _site(model, f"{p}.o", "o", [f"{a}.to_out.0"], "expert"),
            _site(model, f"{p}.ff_up", "ff_up", [f"{p}.ff.net.0.proj"], "expert",
                  **_layernorm_kw(model, f"{p}.norm3", "vl_self_attention norm3")),
            _site(model, f"{p}.ff_down", "ff_down", [f"{p}.ff.net.2"], "expert"),
        ]
    return specs


def _dit_sites(model: nn.Module) -> list[SiteSpec]:
    blocks = model.get_submodule(f"{DIT}.transformer_blocks")
    specs, cross_kv, adaln = [], [], []
    ada_note = "after AdaLayerNorm (per-sample, per-step modulation, no static gain): D_i stays in the prologue"
    for i, blk in enumerate(blocks):
        p = f"{DIT}.transformer_blocks.{i}"
        a = f"{p}.attn1"
        if getattr(blk, "cross_attention_dim", None) is not None:
            specs.append(_site(model, f"{p}.cross_q", "cross_q", [f"{a}.to_q"], "expert", note=ada_note))
            cross_kv += [f"{a}.to_k", f"{a}.to_v"]
        else:
            specs.append(_site(model, f"{p}.qkv", "qkv", [f"{a}.to_q", f"{a}.to_k", f"{a}.to_v"], "expert",
                               note=ada_note))
        specs += [
            _site(model, f"{p}.o", "o", [f"{a}.to_out.0"], "expert"),
            _site(model, f"{p}.ff_up", "ff_up", [f"{p}.ff.net.0.proj"], "expert",
                  **_layernorm_kw(model, f"{p}.norm3", "DiT norm3")),
            _site(model, f"{p}.ff_down", "ff_down", [f"{p}.ff.net.2"], "expert"),
        ]
        if isinstance(getattr(blk.norm1, "linear", None), nn.Linear):
            adaln.append(f"{p}.norm1.linear")
    if cross_kv:
        specs.append(_site(model, f"{DIT}.cross_kv", "cross_kv", cross_kv, "expert", count_once=True,
                           note="vl_embeds (last vl_self_attention block output, no norm): one tensor for every "
                                "cross-attention block and every denoising step; calibrated once per policy call, "
                                "its prologue computed once per call and shared by all consumers"))
    adaln.append(f"{DIT}.proj_out_1")
    specs.append(_site(model, f"{DIT}.adaln", "adaln", adaln, "expert",
                       note="silu(temb), (B, d): AdaLN modulation (norm1.linear [scale|shift], proj_out_1 "
                            "[shift|scale]); weight-only INT4, float activations"))
    return specs


def groot_n17_sites(model: nn.Module) -> list[SiteSpec]:
    """Every quantized site of a GR00T N1.7 model (``GR00TN17``), in forward order per component."""
    return _language_sites(model) + _vl_self_attention_sites(model) + _dit_sites(model)


@register
class GrootN17Adapter(VLAAdapter):
    """``--policy groot_n17[:tiny | full | <folder> | <manifest id> | <hub id>[@revision]]``."""

    family = "groot_n17"

    def sites(self, loaded) -> list[SiteSpec]:
        return groot_n17_sites(loaded.model)

    # The latency protocol (fq.bench policy): what a compiled engine compiles, and the LIBERO
    # camera setup (agent view + wrist, at the processor's image size).
    # The action head's whole denoising loop is one graph (traced without breaks), so the
    # cross-attention keys/values of vl_embeds, identical in every step, are computed once per
    # observation (fq.compile_passes merges them); the eager arm gets the same through
    # latency_prepare's memo.
    # The backbone's target is its layout forward (latency_prepare installs it: fq.adapters.qwen3_vl_layout):
    # the observation's geometry once per layout, the tensor work one graph.
    compile_targets = (("backbone", "forward_with_layout"), ("action_head.vl_self_attention", "forward"),
                       ("action_head", "get_action_with_features"))
    # --compile-scope whole: the backbone and the whole action head (feature encoding and the
    # denoising loop) as two graphs
    compile_targets_whole = (("backbone", "forward_with_layout"), ("action_head", "get_action"))
    # what a target is with lerobot's own forwards (fq.bench ... --stock-forwards: the A/B of the layout forward)
    stock_targets = {("backbone", "forward_with_layout"): ("backbone", "forward")}

    def latency_observation(self, model, seed: int = 0) -> dict:
        from ..policies.build import make_observation
        return make_observation(model, batch=1, seed=seed, n_images=2)

    def latency_prepare(self, model, engine_forwards: bool = True) -> str:
        """Same for every arm of the latency protocol (run after quantization), outputs unchanged:
        the backbone's key/value cache, never read, is not filled (a filled cache also makes
        torch.compile re-specialise the attention once per layer); the backbone works out the
        observation's geometry once per layout and runs the rest as tensor work alone
        (:func:`fq.adapters.qwen3_vl_layout.install_layout_forward`); the DiT's cross-attention key
        and value projections of vl_embeds run once per observation, not once per step.
        ``engine_forwards=False`` keeps lerobot's backbone forward (the layout forward's A/B)."""
        from ..memo import memoize_same_input
        from .qwen3_vl_layout import install_layout_forward
        if engine_forwards:
            install_layout_forward(model.backbone)
        n = 0
        for name, mod in model.action_head.model.named_modules():
            if getattr(mod, "is_cross_attention", False):
                for proj in (mod.to_k, mod.to_v):
                    memoize_same_input(proj)
                    n += 1
        vlm = model.backbone.model
        cfgs = (getattr(vlm, "config", None), getattr(getattr(vlm, "config", None), "text_config", None),
                getattr(model.get_submodule(LANGUAGE), "config", None))
        for cfg in cfgs:
            if cfg is not None and hasattr(cfg, "use_cache"):
                cfg.use_cache = False
        forward = "layout forward" if engine_forwards else "lerobot's forward"
        return f"backbone use_cache=False, {forward}; {n} cross-attention K/V projections once per observation"

