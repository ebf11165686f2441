"""pi0.5 (lerobot 0.6.1, ``lerobot.policies.pi05.modeling_pi05.PI05Policy``): its sites.

The module paths below are the ones docs/model_structure.md maps; nothing else in the kit
names them. Groups and roles (the preset keys):

- ``language`` = the PaliGemma Gemma-2B backbone: per layer ``qkv`` (after
  ``input_layernorm``), ``o``, ``gateup`` (after ``post_attention_layernorm``), ``down``. The
  norms are ``PiGemmaRMSNorm`` without conditioning, ``(1 + w) * h``: D_i is absorbed with the
  ``one_plus_weight`` convention (``w' = D (1 + w) - 1``).
  The **last** backbone layer reaches the actions only through its K/V cache: its site is
  ``kv`` (role ``qkv``) with consumers ``k_proj`` and ``v_proj`` alone; its ``q_proj``,
  ``o_proj``, MLP, ``post_attention_layernorm``, the final norm and the LM heads stay float and
  are not calibrated.
- ``expert`` = the Gemma-300M action expert: per layer ``qkv``, ``o``, ``gateup``, ``down``.
  Its norms are adaRMS (``normed * (1 + scale(t)) + shift(t)``, modulated per sample and step):
  there is no static gain, nothing is absorbed, D_i stays in the runtime prologue. ``adaln``:
  one weight-only site whose consumers are every adaRMS ``dense`` linear (both norms of every
  expert layer and the expert's final norm), all reading the same ``cond`` (B, d) per step.

Stays floating point: SigLIP, ``multi_modal_projector``, embeddings, every norm, attention
arithmetic, residual gates, ``action_in_proj``, ``action_out_proj``, ``time_mlp_in/out``.
"""
from __future__ import annotations

from torch import nn

from ..model import SiteSpec
from ..policies.runtime import VLAAdapter
from .registry import register

BACKBONE = "model.paligemma_with_expert.paligemma.model.language_model"
EXPERT = "model.paligemma_with_expert.gemma_expert.model"

LAST_LAYER_NOTE = (
    "last backbone layer: only its K/V cache reaches the actions (the expert attends to it); q_proj, o_proj, "
    "the MLP and the final norm cannot affect actions, so q_proj is not a consumer and stays float. D_i is "
    "absorbed into input_layernorm: that also rescales q_proj's input, whose output is discarded (exact for "
    "the actions)")


def _in(model: nn.Module, name: str) -> int:
    return model.get_submodule(name).in_features


def _site(model, name, role, consumers, group, **kw) -> SiteSpec:
    return SiteSpec(name, role, consumers, group=group, channels=_in(model, consumers[0]), **kw)


def _static_gain(model: nn.Module, norm: str) -> dict:
    """Absorb into a plain (1 + w) PiGemmaRMSNorm; an adaptive (dense-modulated) norm has no static gain."""
    mod = model.get_submodule(norm)
    if getattr(mod, "dense", None) is not None or getattr(mod, "weight", None) is None:
        return {"note": "adaRMS norm (modulated per sample and step): D_i stays in the prologue"}
    return {"norm": norm, "norm_convention": "one_plus_weight", "note": "Gemma RMSNorm (1 + w): D_i absorbed"}


def pi05_sites(model: nn.Module) -> list[SiteSpec]:
    """Every quantized site of a pi0.5 ``PI05Policy``, backbone first, then the expert."""
    specs = []
    n = len(model.get_submodule(f"{BACKBONE}.layers"))
    for i in range(n):
        p = f"{BACKBONE}.layers.{i}"
        a, m = f"{p}.self_attn", f"{p}.mlp"
        if i == n - 1:
            kw = _static_gain(model, f"{p}.input_layernorm")
            kw["note"] = LAST_LAYER_NOTE + ("" if "norm" in kw else f"; {kw['note']}")
            specs.append(_site(model, f"{p}.kv", "qkv", [f"{a}.k_proj", f"{a}.v_proj"], "language", **kw))
            continue
        specs += [
            _site(model, f"{p}.qkv", "qkv", [f"{a}.q_proj", f"{a}.k_proj", f"{a}.v_proj"], "language",
                  **_static_gain(model, f"{p}.input_layernorm")),
            _site(model, f"{p}.o", "o", [f"{a}.o_proj"], "language"),
            _site(model, f"{p}.gateup", "gateup", [f"{m}.gate_proj", f"{m}.up_proj"], "language",
                  **_static_gain(model, f"{p}.post_attention_layernorm")),
            _site(model, f"{p}.down", "down", [f"{m}.down_proj"], "language"),
        ]
    dense = []
    for i in range(len(model.get_submodule(f"{EXPERT}.layers"))):
        p = f"{EXPERT}.layers.{i}"
        a, m = f"{p}.self_attn", f"{p}.mlp"
        specs += [
            _site(model, f"{p}.qkv", "qkv", [f"{a}.q_proj", f"{a}.k_proj", f"{a}.v_proj"], "expert",
                  **_static_gain(model, f"{p}.input_layernorm")),
            _site(model, f"{p}.o", "o", [f"{a}.o_proj"], "expert"),
            _site(model, f"{p}.gateup", "gateup", [f"{m}.gate_proj", f"{m}.up_proj"], "expert",
                  **_static_gain(model, f"{p}.post_attention_layernorm")),
            _site(model, f"{p}.down", "down", [f"{m}.down_proj"], "expert"),
        ]
        for norm in ("input_layernorm", "post_attention_layernorm"):
            if isinstance(getattr(model.get_submodule(f"{p}.{norm}"), "dense", None), nn.Linear):
                dense.append(f"{p}.{norm}.dense")
    if isinstance(getattr(model.get_submodule(f"{EXPERT}.norm"), "dense", None), nn.Linear):
        dense.append(f"{EXPERT}.norm.dense")
    if dense:
        specs.append(_site(model, f"{EXPERT}.adaln", "adaln", dense, "expert",
                           note="adaRMS cond (B, d), one tensor per step for every dense: [scale|shift|gate] "
                                "modulation linears, weight-only INT4 with float activations"))
    return specs


@register
class PI05Adapter(VLAAdapter):
    """``--policy pi05[:tiny | full | <folder> | <manifest id> | <hub id>[@revision]]``."""

    family = "pi05"

    def sites(self, loaded) -> list[SiteSpec]:
        return pi05_sites(loaded.model)

    # The latency protocol (fq.bench policy): what a compiled engine compiles, per reused component
    # (lerobot's own compile_model compiles sample_actions whole: 10 unrolled denoising steps of
    # the expert plus the prefix in one graph, minutes to compile). The prefix embedding (SigLIP +
    # token embeddings) and the backbone's prefill run once per call; denoise_step is one graph
    # replayed for every Euler step. The latency protocol uses two cameras at 224 px and 200
    # language tokens.
    compile_targets = (("model", "embed_prefix"), (BACKBONE, "forward"), ("model", "denoise_step"))
    # --compile-scope whole: lerobot's own choice, one graph for the whole call (no eager code
    # between the components; longer to compile)
    compile_targets_whole = (("model", "sample_actions"),)
    latency_build = {"cameras": ("base_0_rgb", "left_wrist_0_rgb")}

    def latency_observation(self, model, seed: int = 0) -> dict:
        from ..policies.build import make_observation
        return make_observation(model, batch=1, seed=seed, text_len=200 if model.config.tokenizer_max_length >= 200 else None)
