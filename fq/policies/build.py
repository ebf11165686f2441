"""Build the real lerobot 0.6.1 policies offline (tiny / full size) and load real checkpoints.

This is the only module of the kit that knows how lerobot constructs GR00T N1.7 and pi0.5;
everything model-specific (class paths, config fields, lerobot quirks) lives here.

Two families, each returned as the lerobot object that produces actions:

- ``groot_n17``: :class:`lerobot.policies.groot.groot_n1_7.GR00TN17` (the raw model; lerobot's
  ``GrootPolicy`` always calls ``from_pretrained`` and cannot hold random weights).
- ``pi05``: :class:`lerobot.policies.pi05.modeling_pi05.PI05Policy`.

``size="tiny"`` builds a few-million-parameter model on CPU in well under a second (widths are
multiples of 64 so the kit's block Hadamard applies); ``size="full"`` builds the published
architecture with random weights (GR00T N1.7: Cosmos-Reason2-2B config hard-coded in lerobot,
about 3.1 B parameters; pi0.5: PaliGemma gemma_2b + gemma_300m expert, about 4.1 B). A full
build is meant for the GPU machine; ``device="meta"`` builds it without memory (structure only).

Observation -> action with shared initial noise: :func:`make_observation`, :func:`make_noise`,
:func:`sample_actions`. Real checkpoints: :func:`load_checkpoint` (hub id + pinned revision, or
a local folder), verified tensor by tensor against the weight files (:class:`CheckpointLoadError`
otherwise); :func:`save_checkpoint` writes a folder that :func:`load_checkpoint` reads back.
See docs/model_structure.md for the projection sites of both models.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn

from ..errors import FQError

__all__ = [
    "CheckpointLoadError",
    "FAMILIES",
    "GROOT_TINY",
    "PI05_TINY",
    "build_groot_n17",
    "build_pi05",
    "family_of",
    "groot_n17_config",
    "load_checkpoint",
    "make_noise",
    "make_observation",
    "noise_shape",
    "pi05_config",
    "sample_actions",
    "save_checkpoint",
]

Family = Literal["groot_n17", "pi05"]
Size = Literal["tiny", "full"]
FAMILIES: tuple[str, ...] = ("groot_n17", "pi05")
_FAMILY_ALIASES = {"groot": "groot_n17", "groot_n1_7": "groot_n17", "groot_n17": "groot_n17",
                   "gr00t_n1.7": "groot_n17", "pi05": "pi05", "pi0.5": "pi05"}

#: Sidecar written by :func:`save_checkpoint`; tells :func:`load_checkpoint` how a *tiny* model
#: was built (lerobot's pi0.5 variants are hard-coded, GR00T's tiny backbone is a config folder).
BUILD_SIDECAR = "fq_build.json"
#: Sub-folder of a saved tiny GR00T checkpoint holding its Qwen3-VL backbone config.
GROOT_BACKBONE_DIR = "fq_backbone"

# GR00T N1.7: get_action_with_features' RTC branch copies a given prefix into the initial
# noise and multiplies velocities by 1 - exp(-rate * t) / (1 - exp(-rate)) on the prefix rows.
# With the prefix = the whole horizon, no frozen rows and this rate, every factor is exactly
# 1.0 in float32 (exp underflows to 0 for every t >= 1/(H+1)), so the integration is
# bit-identical to the native path with that noise (checked in tests/test_policies_build.py).
_GROOT_NOISE_RAMP_RATE = 1e30


class CheckpointLoadError(FQError):
    """A checkpoint could not be loaded exactly (missing/corrupt file, missing or unequal tensors)."""


# --------------------------------------------------------------------------------------------
# tiny specifications
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GrootTinySpec:
    """Tiny GR00T N1.7: every width a multiple of 64; backbone, vl_self_attention and DiT widths
    all different (256 / 256 / 192) so cross-attention k/v (256 -> 192) are distinguishable."""

    text_hidden: int = 256          # backbone_embedding_dim (= vl_self_attention width)
    text_layers: int = 6            # layers in the Qwen3-VL config; lerobot keeps select_layer
    select_layer: int = 4
    text_heads: int = 4
    text_kv_heads: int = 2
    text_head_dim: int = 64
    text_mlp: int = 512
    vocab: int = 1024
    vision_depth: int = 2
    vision_hidden: int = 128
    vision_heads: int = 2
    vision_mlp: int = 256
    image_size: int = 64            # 64 px / patch 16 = 4x4 patches = 4 tokens after 2x2 merge
    vl_sa_layers: int = 2
    vl_sa_heads: int = 4            # 4 x 64 = text_hidden
    dit_layers: int = 4             # blocks 0, 2 cross-attention; 1, 3 self-attention
    dit_heads: int = 3              # 3 x 64 = 192 = input_embedding_dim
    dit_head_dim: int = 64
    hidden_size: int = 128          # DiT output_dim
    action_horizon: int = 16
    max_action_dim: int = 32
    max_state_dim: int = 64
    num_embodiments: int = 4


@dataclass(frozen=True)
class Pi05TinySpec:
    """Tiny pi0.5. lerobot hard-codes 8 query heads (``compute_layer_complete`` reshapes with
    ``8 * head_dim``) and the expert reads the backbone's KV cache, so both share num_heads=8,
    num_kv_heads=1 and head_dim; attention width 8 x 32 = 256 in both."""

    width: int = 256
    mlp: int = 512
    expert_width: int = 128
    expert_mlp: int = 256
    depth: int = 3
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 32
    vocab: int = 1024
    vision_hidden: int = 128
    vision_layers: int = 2
    vision_heads: int = 2
    vision_mlp: int = 256
    patch_size: int = 16
    image_size: int = 64            # 16 image tokens per camera
    chunk_size: int = 10
    max_action_dim: int = 32
    max_state_dim: int = 32
    action_dim: int = 7
    state_dim: int = 8
    tokenizer_max_length: int = 16
    cameras: tuple[str, ...] = ("base", "wrist")


GROOT_TINY = GrootTinySpec()
PI05_TINY = Pi05TinySpec()


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------

def _canonical_family(family: str) -> str:
    key = str(family).lower()
    if key not in _FAMILY_ALIASES:
        raise ValueError(f"unknown policy family {family!r}; expected one of {FAMILIES}")
    return _FAMILY_ALIASES[key]


def _check_size(size: str) -> None:
    if size not in ("tiny", "full"):
        raise ValueError(f"size must be 'tiny' or 'full', got {size!r}")


def family_of(model: nn.Module) -> str:
    """``"groot_n17"`` or ``"pi05"`` for a model returned by this module."""
    from lerobot.policies.groot.groot_n1_7 import GR00TN17
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    if isinstance(model, GR00TN17):
        return "groot_n17"
    if isinstance(model, PI05Policy):
        return "pi05"
    raise TypeError(f"not a GR00T N1.7 or pi0.5 model: {type(model).__name__}")


@contextlib.contextmanager
def _seeded(seed: int, device: str | torch.device):
    """Seed torch's global RNGs for a build without disturbing the caller's RNG state."""
    dev = torch.device(device)
    cuda_devices = [dev.index or 0] if dev.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda_devices):
        torch.manual_seed(seed)
        yield


@contextlib.contextmanager
def _quiet_logger(name: str, level: int = logging.ERROR):
    logger = logging.getLogger(name)
    old = logger.level
    logger.setLevel(level)
    try:
        yield
    finally:
        logger.setLevel(old)


def _build_device_context(device: str | torch.device):
    dev = torch.device(device)
    return contextlib.nullcontext() if dev.type == "cpu" else torch.device(dev)


@torch.no_grad()
def _perturb_norm_gains(model: nn.Module, seed: int) -> None:
    """Give every norm gain/bias seeded non-trivial values (tiny models only).

    Random init leaves all gains equal (ones, or zeros under Gemma's (1 + w) convention); a
    fold that confuses w with 1 + w, or permutes channels, would then go unnoticed in tests.
    """
    gen = torch.Generator().manual_seed(seed + 7919)
    for module in model.modules():
        name = type(module).__name__
        weight = getattr(module, "weight", None)
        if not isinstance(weight, nn.Parameter) or weight.ndim != 1:
            continue
        noise = 0.1 * torch.randn(weight.shape, generator=gen)
        if name == "PiGemmaRMSNorm":                       # x * (1 + w)
            weight.copy_(noise.to(weight))
        elif name.endswith("RMSNorm"):                     # x * w  (Qwen3 / Llama)
            weight.copy_((1.0 + noise).to(weight))
        elif isinstance(module, nn.LayerNorm):
            weight.copy_((1.0 + noise).to(weight))
            if module.bias is not None:
                module.bias.copy_((0.1 * torch.randn(module.bias.shape, generator=gen)).to(module.bias))


# --------------------------------------------------------------------------------------------
# GR00T N1.7
# --------------------------------------------------------------------------------------------

def _groot_tiny_backbone_config(spec: GrootTinySpec):
    from transformers import Qwen3VLConfig

    half = spec.text_head_dim // 2                      # interleaved MRoPE: sections sum to head_dim/2
    mrope = [half - 2 * (half // 4), half // 4, half // 4]
    return Qwen3VLConfig(
        image_token_id=spec.vocab - 124, video_token_id=spec.vocab - 123,
        vision_start_token_id=spec.vocab - 122, vision_end_token_id=spec.vocab - 121,
        tie_word_embeddings=True,
        text_config=dict(
            hidden_size=spec.text_hidden, intermediate_size=spec.text_mlp,
            num_attention_heads=spec.text_heads, num_key_value_heads=spec.text_kv_heads,
            head_dim=spec.text_head_dim, num_hidden_layers=spec.text_layers, vocab_size=spec.vocab,
            rms_norm_eps=1e-6, max_position_embeddings=4096, hidden_act="silu", attention_bias=False,
            tie_word_embeddings=True,
            rope_parameters={"rope_type": "default", "rope_theta": 5000000.0,
                             "mrope_section": mrope, "mrope_interleaved": True},
        ),
        vision_config=dict(
            depth=spec.vision_depth, hidden_size=spec.vision_hidden, intermediate_size=spec.vision_mlp,
            num_heads=spec.vision_heads, out_hidden_size=spec.text_hidden, patch_size=16,
            spatial_merge_size=2, temporal_patch_size=2, in_channels=3, hidden_act="gelu_pytorch_tanh",
            num_position_embeddings=64, deepstack_visual_indexes=[0, 1],
        ),
    )


def _materialize_backbone_dir(backbone_config) -> str:
    """Write a backbone config to a content-addressed folder (stable across processes)."""
    text = backbone_config.to_json_string(use_diff=False)
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    root = Path(tempfile.gettempdir()) / "fq_tiny_backbones" / digest
    if not (root / "config.json").exists():
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=root.parent))
        backbone_config.save_pretrained(tmp)
        os.replace(tmp / "config.json", root / "config.json")
        tmp.rmdir()
    return str(root)


def groot_n17_config(size: Size = "tiny", spec: GrootTinySpec = GROOT_TINY, **overrides: Any):
    """The :class:`GR00TN17Config` of a tiny or full-size GR00T N1.7 (``overrides`` win).

    Full size is lerobot's N1.7 default (``model_name="nvidia/Cosmos-Reason2-2B"``, whose
    Qwen3-VL config lerobot hard-codes: no hub access). Tiny writes a small Qwen3VLConfig to a
    local content-addressed folder and passes it as ``model_name`` (backbone_model_type="qwen").
    """
    from lerobot.policies.groot.groot_n1_7 import GR00TN17Config

    _check_size(size)
    if size == "full":
        return GR00TN17Config(**overrides)
    s = spec
    if s.text_hidden % s.vl_sa_heads:
        raise ValueError("tiny GR00T spec: vl_sa_heads must divide text_hidden "
                         "(vl_self_attention heads x head_dim = backbone_embedding_dim)")
    if s.select_layer > s.text_layers:
        raise ValueError("tiny GR00T spec: select_layer must be <= text_layers")
    kwargs: dict[str, Any] = dict(
        model_name=_materialize_backbone_dir(_groot_tiny_backbone_config(s)),
        backbone_model_type="qwen",
        backbone_embedding_dim=s.text_hidden,
        select_layer=s.select_layer,
        hidden_size=s.hidden_size,
        input_embedding_dim=s.dit_heads * s.dit_head_dim,
        max_state_dim=s.max_state_dim,
        max_action_dim=s.max_action_dim,
        action_horizon=s.action_horizon,
        max_num_embodiments=s.num_embodiments,
        max_seq_len=max(64, s.action_horizon),
        image_target_size=[s.image_size, s.image_size],
        image_crop_size=[s.image_size, s.image_size],
        diffusion_model_cfg=dict(
            positional_embeddings=None, num_layers=s.dit_layers, num_attention_heads=s.dit_heads,
            attention_head_dim=s.dit_head_dim, norm_type="ada_norm", dropout=0.2, final_dropout=True,
            output_dim=s.hidden_size, interleave_self_attention=True,
        ),
        vl_self_attention_cfg=dict(
            positional_embeddings=None, num_layers=s.vl_sa_layers, num_attention_heads=s.vl_sa_heads,
            attention_head_dim=s.text_hidden // s.vl_sa_heads, dropout=0.2, final_dropout=True,
        ),
    )
    kwargs.update(overrides)
    return GR00TN17Config(**kwargs)


def build_groot_n17(
    size: Size = "tiny",
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
    *,
    randomize_norms: bool | None = None,
    spec: GrootTinySpec = GROOT_TINY,
    **config_overrides: Any,
):
    """A GR00T N1.7 model (``lerobot...groot_n1_7.GR00TN17``) with seeded random weights, in eval mode.

    ``randomize_norms`` (default: on for tiny, off for full) gives norm gains/biases seeded
    non-trivial values. ``device="meta"`` builds the structure without allocating weights.
    """
    from lerobot.policies.groot.groot_n1_7 import GR00TN17

    _check_size(size)
    config = groot_n17_config(size, spec=spec, **config_overrides)
    is_meta = torch.device(device).type == "meta"
    with _seeded(seed, "cpu" if is_meta else device), \
            _quiet_logger("lerobot.policies.groot.groot_n1_7"), _build_device_context(device):
        model = GR00TN17(config, load_backbone_weights=False)
    if not is_meta and (randomize_norms if randomize_norms is not None else size == "tiny"):
        _perturb_norm_gains(model, seed)
    model = model.to(dtype=dtype) if is_meta else model.to(device=device, dtype=dtype)
    model.eval()
    model._fq_build = {"family": "groot_n17", "size": size, "seed": seed}
    return model


# --------------------------------------------------------------------------------------------
# pi0.5
# --------------------------------------------------------------------------------------------

def _pi05_dtype_name(dtype: torch.dtype) -> str:
    names = {torch.float32: "float32", torch.bfloat16: "bfloat16"}
    if dtype not in names:
        raise ValueError(f"lerobot's pi0.5 supports float32 or bfloat16 only, got {dtype}")
    return names[dtype]


def pi05_config(
    size: Size = "tiny",
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
    spec: Pi05TinySpec = PI05_TINY,
    cameras: tuple[str, ...] | None = None,
    **overrides: Any,
):
    """The :class:`PI05Config` of a tiny or full-size pi0.5 (``overrides`` win).

    Both sizes keep lerobot's variant names (gemma_2b backbone, gemma_300m expert); tiny widths
    are substituted at construction (see :func:`_pi05_tiny_patches`). ``cameras`` names the image
    inputs ``observation.images.<name>`` (full default: pi0.5's three views).
    """
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

    _check_size(size)
    dev = torch.device(device)
    config_device = "cpu" if dev.type == "meta" else str(dev)
    if size == "tiny":
        res = (spec.image_size, spec.image_size)
        cams = cameras or spec.cameras
        kwargs: dict[str, Any] = dict(
            chunk_size=spec.chunk_size, n_action_steps=spec.chunk_size,
            max_action_dim=spec.max_action_dim, max_state_dim=spec.max_state_dim,
            tokenizer_max_length=spec.tokenizer_max_length, image_resolution=res,
        )
        state_dim, action_dim = spec.state_dim, spec.action_dim
    else:
        res = (224, 224)
        cams = cameras or ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
        kwargs = {}
        state_dim, action_dim = 8, 7
    kwargs.update(
        dtype=_pi05_dtype_name(dtype), device=config_device,
        input_features={
            **{f"{OBS_IMAGES}.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, *res)) for c in cams},
            OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
        },
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
    )
    kwargs.update(overrides)
    return PI05Config(**kwargs)


@contextlib.contextmanager
def _pi05_tiny_patches(spec: Pi05TinySpec):
    """Substitute tiny widths while lerobot constructs pi0.5.

    lerobot hard-codes the Gemma variants (``get_gemma_config``), the SigLIP tower (so400m, 27
    layers) and a 257,152-token vocabulary inside ``PaliGemmaWithExpertModel.__init__``; the
    three names it looks up in its module namespace are replaced for the duration of the build
    only, so the real classes are constructed, just smaller.
    """
    from lerobot.policies.pi05 import modeling_pi05 as mp

    variants = {
        "gemma_2b": mp.GemmaConfig(width=spec.width, depth=spec.depth, mlp_dim=spec.mlp,
                                   num_heads=spec.num_heads, num_kv_heads=spec.num_kv_heads,
                                   head_dim=spec.head_dim),
        "gemma_300m": mp.GemmaConfig(width=spec.expert_width, depth=spec.depth, mlp_dim=spec.expert_mlp,
                                     num_heads=spec.num_heads, num_kv_heads=spec.num_kv_heads,
                                     head_dim=spec.head_dim),
    }
    real_vlm = mp.PaliGemmaForConditionalGenerationWithPiGemma
    real_expert = mp.PiGemmaForCausalLM

    def tiny_vlm(config):
        config.text_config.vocab_size = spec.vocab
        config._vocab_size = spec.vocab  # noqa: SLF001
        vision = config.vision_config
        vision.hidden_size = spec.vision_hidden
        vision.intermediate_size = spec.vision_mlp
        vision.num_hidden_layers = spec.vision_layers
        vision.num_attention_heads = spec.vision_heads
        vision.patch_size = spec.patch_size
        vision.projection_dim = config.text_config.hidden_size
        return real_vlm(config=config)

    def tiny_expert(config):
        config.vocab_size = spec.vocab
        return real_expert(config=config)

    old = (mp.get_gemma_config, mp.PaliGemmaForConditionalGenerationWithPiGemma, mp.PiGemmaForCausalLM)
    mp.get_gemma_config = lambda variant: variants[variant]
    mp.PaliGemmaForConditionalGenerationWithPiGemma = tiny_vlm
    mp.PiGemmaForCausalLM = tiny_expert
    try:
        yield
    finally:
        mp.get_gemma_config, mp.PaliGemmaForConditionalGenerationWithPiGemma, mp.PiGemmaForCausalLM = old


@contextlib.contextmanager
def _pi05_meta_build():
    """PI05Policy.__init__ ends with ``self.model.to(config.device)``, which fails on meta."""
    from lerobot.policies.pi05 import modeling_pi05 as mp

    real = mp.PI05Pytorch

    class _MetaPI05Pytorch(real):
        def to(self, *args, **kwargs):  # structure-only build: nothing to move
            return self

    mp.PI05Pytorch = _MetaPI05Pytorch
    try:
        with torch.device("meta"):
            yield
    finally:
        mp.PI05Pytorch = real


@torch.no_grad()
def _reinit_adarms_dense(policy: nn.Module, seed: int) -> None:
    """Seeded values for the expert's adaRMS ``dense`` linears (lerobot zero-inits the weight).

    dense(cond) = [scale | shift | gate]; weight ~ N(0, (0.5 / sqrt(cond_dim))^2), bias 0 for
    scale and shift and 1 for the residual gate, so a random expert behaves like a transformer
    (gate ~ 1) with a visibly timestep-dependent modulation.
    """
    gen = torch.Generator().manual_seed(seed + 104729)
    for module in policy.modules():
        if type(module).__name__ != "PiGemmaRMSNorm" or getattr(module, "dense", None) is None:
            continue
        dense: nn.Linear = module.dense
        dim = module.dim
        w = torch.randn(dense.weight.shape, generator=gen) * (0.5 / dense.in_features ** 0.5)
        b = torch.zeros(dense.out_features)
        b[2 * dim:] = 1.0
        dense.weight.copy_(w.to(dense.weight))
        dense.bias.copy_(b.to(dense.bias))


def build_pi05(
    size: Size = "tiny",
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
    *,
    randomize_norms: bool | None = None,
    spec: Pi05TinySpec = PI05_TINY,
    cameras: tuple[str, ...] | None = None,
    **config_overrides: Any,
):
    """A ``PI05Policy`` built offline from a config with seeded random weights, in eval mode.

    ``dtype`` maps to lerobot's ``config.dtype`` ("float32" or "bfloat16"; in bfloat16 lerobot
    keeps the vision tower, projector and every norm incl. the adaRMS dense in float32). The
    expert's adaRMS dense linears are re-initialised (:func:`_reinit_adarms_dense`) for every
    size: lerobot's zero weight makes every expert residual gate a constant bias.
    """
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    _check_size(size)
    config = pi05_config(size, dtype=dtype, device=device, spec=spec, cameras=cameras, **config_overrides)
    is_meta = torch.device(device).type == "meta"
    tiny = _pi05_tiny_patches(spec) if size == "tiny" else contextlib.nullcontext()
    where = _pi05_meta_build() if is_meta else _build_device_context(device)
    with _seeded(seed, "cpu" if is_meta else device), tiny, where:
        policy = PI05Policy(config)
    if not is_meta:
        _reinit_adarms_dense(policy, seed)
        if randomize_norms if randomize_norms is not None else size == "tiny":
            _perturb_norm_gains(policy, seed)
    policy.eval()
    policy._fq_build = {"family": "pi05", "size": size, "seed": seed,
                        "spec": _spec_to_json(spec) if size == "tiny" else None}
    return policy


def _spec_to_json(spec) -> dict[str, Any]:
    from dataclasses import asdict

    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(spec).items()}


# --------------------------------------------------------------------------------------------
# observations, noise, actions
# --------------------------------------------------------------------------------------------

def _model_device(model: nn.Module) -> torch.device:
    return next(model.parameters()).device


def make_observation(
    model: nn.Module,
    batch: int = 1,
    seed: int = 0,
    *,
    n_images: int = 2,
    text_len: int | None = None,
    image_size: int | None = None,
    embodiment_id: int = 0,
    device: str | torch.device | None = None,
) -> dict[str, torch.Tensor]:
    """A valid, seeded observation batch for ``model`` (what its forward reads after lerobot's
    processor: no tokenizer or image processor needed).

    GR00T N1.7: ``input_ids`` laid out as [3 text tokens, per image (vision_start, image_pad x n,
    vision_end), text tokens], ``attention_mask``, Qwen3-VL ``pixel_values`` (one row per 16x16
    patch and 2 temporal frames) with ``image_grid_thw``, ``state`` (B, 1, max_state_dim) in
    [-1, 1] and ``embodiment_id`` (B,). ``n_images`` views of ``image_size`` px (default: the
    config's image_target_size) give n_images * (image_size/32)^2 image tokens each.

    pi0.5: every configured camera ``observation.images.*`` (B, 3, H, W) in [0, 1], language
    ``observation.language.tokens`` / ``.attention_mask`` (B, tokenizer_max_length, right
    padded: sample i keeps ``L - 2 i`` tokens, at least L/2) and ``observation.state``.
    """
    family = family_of(model)
    gen = torch.Generator().manual_seed(seed)
    dev = torch.device(device) if device is not None else _model_device(model)
    if family == "groot_n17":
        obs = _groot_observation(model, batch, gen, n_images, text_len, image_size, embodiment_id)
    else:
        obs = _pi05_observation(model, batch, gen, text_len)
    return {k: v.to(dev) for k, v in obs.items()}


def _groot_observation(model, batch, gen, n_images, text_len, image_size, embodiment_id):
    qcfg = model.backbone.model.config
    vcfg = qcfg.vision_config
    cfg = model.config
    size = image_size or int(cfg.image_target_size[0])
    patch, merge, tpatch = vcfg.patch_size, vcfg.spatial_merge_size, vcfg.temporal_patch_size
    if size % (patch * merge):
        raise ValueError(f"image_size {size} must be a multiple of patch*merge = {patch * merge}")
    grid = size // patch
    tokens_per_image = grid * grid // (merge * merge)
    text_len = text_len if text_len is not None else (8 if cfg.backbone_embedding_dim <= 512 else 32)
    special = {qcfg.image_token_id, qcfg.video_token_id, qcfg.vision_start_token_id, qcfg.vision_end_token_id}
    high = min(qcfg.text_config.vocab_size, min(special))

    def text(n):
        return torch.randint(0, high, (batch, n), generator=gen)

    parts = [text(3)]
    for _ in range(n_images):
        parts += [torch.full((batch, 1), qcfg.vision_start_token_id),
                  torch.full((batch, tokens_per_image), qcfg.image_token_id),
                  torch.full((batch, 1), qcfg.vision_end_token_id)]
    parts.append(text(text_len))
    input_ids = torch.cat(parts, dim=1)
    n_patches = batch * n_images * grid * grid
    pixel_values = torch.rand(n_patches, vcfg.in_channels * tpatch * patch * patch, generator=gen) * 2 - 1
    return {
        "input_ids": input_ids,
        "attention_mask": torch.ones_like(input_ids),
        "pixel_values": pixel_values,
        "image_grid_thw": torch.tensor([[1, grid, grid]] * (batch * n_images)),
        "state": torch.rand(batch, cfg.state_history_length, cfg.max_state_dim, generator=gen) * 2 - 1,
        "embodiment_id": torch.full((batch,), int(embodiment_id), dtype=torch.long),
    }


def _pi05_observation(policy, batch, gen, text_len):
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE

    cfg = policy.config
    obs: dict[str, torch.Tensor] = {}
    for key, feature in cfg.image_features.items():
        obs[key] = torch.rand(batch, *feature.shape, generator=gen)
    length = text_len or cfg.tokenizer_max_length
    vocab = policy.model.paligemma_with_expert.paligemma.config.text_config.vocab_size
    high = min(vocab, 256000)   # ids >= 256000 are PaliGemma's special/image tokens
    tokens = torch.randint(2, high, (batch, length), generator=gen)
    mask = torch.ones(batch, length, dtype=torch.bool)
    for i in range(batch):
        keep = max(length // 2, length - 2 * i)
        mask[i, keep:] = False
        tokens[i, keep:] = 0
    obs[OBS_LANGUAGE_TOKENS] = tokens
    obs[OBS_LANGUAGE_ATTENTION_MASK] = mask
    state_feature = cfg.input_features.get(OBS_STATE)
    state_dim = state_feature.shape[0] if state_feature is not None else cfg.max_state_dim
    obs[OBS_STATE] = torch.rand(batch, state_dim, generator=gen) * 2 - 1
    return obs


def noise_shape(model: nn.Module, batch: int = 1) -> tuple[int, int, int]:
    """(B, horizon, padded action dim) of the initial denoising noise."""
    if family_of(model) == "groot_n17":
        return (batch, int(model.config.action_horizon), int(model.config.max_action_dim))
    return (batch, int(model.config.chunk_size), int(model.config.max_action_dim))


def make_noise(model: nn.Module, batch: int = 1, seed: int = 0,
               device: str | torch.device | None = None) -> torch.Tensor:
    """Seeded standard-normal initial noise of :func:`noise_shape` (float32, model device).

    Drawn on CPU from its own generator: the same seed gives the same noise on every device.
    """
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randn(noise_shape(model, batch), generator=gen, dtype=torch.float32)
    return noise.to(torch.device(device) if device is not None else _model_device(model))


@torch.no_grad()
def sample_actions(
    model: nn.Module,
    obs: dict[str, torch.Tensor],
    noise: torch.Tensor | None,
    *,
    action_dim: int | None = None,
) -> torch.Tensor:
    """Run the full observation -> action path with the given initial noise; the decoded chunk.

    pi0.5: ``PI05Policy.predict_action_chunk(obs, noise=noise)`` -> (B, chunk_size, action dim of
    the config's output feature); 10 Euler steps of the expert (config.num_inference_steps).

    GR00T N1.7: ``GR00TN17.get_action`` has no noise argument (it draws ``torch.randn``), so the
    noise goes in through the model's own real-time-chunking input: ``action`` = noise as the
    prefix over the whole horizon, zero frozen steps and a ramp rate whose velocity weights are
    exactly 1.0, which leaves every other operation of the native path unchanged (bit-identical,
    see ``_GROOT_NOISE_RAMP_RATE``). Returns ``action_pred`` (B, action_horizon, max_action_dim),
    normalized and padded as the model emits it (4 denoising steps); ``action_dim`` slices it.

    ``noise=None`` runs the native sampling (the model draws its own noise from torch's RNG).
    Same obs + same noise -> bit-identical actions. A model in training mode is put in eval mode
    (its root's flag decides: a submodule switched back to training by hand stays so).
    """
    family = family_of(model)
    if model.training:  # eval() walks every module: once, not at each call (the latency protocol times this)
        model.eval()
    if noise is not None:
        expected = noise_shape(model, noise.shape[0])
        if tuple(noise.shape) != expected:
            raise ValueError(f"noise has shape {tuple(noise.shape)}, {family} expects {expected}")
    if family == "pi05":
        # lerobot draws float32 noise (action_in_proj stays float32 under config.dtype="bfloat16");
        # a model cast to float64 (exactness tests) gets float64 noise, as its action_in_proj expects.
        noise_dtype = torch.float64 if model.model.action_in_proj.weight.dtype == torch.float64 else torch.float32
        kwargs = {} if noise is None else {"noise": noise.to(_model_device(model), noise_dtype)}
        actions = _pi05_action_chunk(model, obs, **kwargs)
    else:
        if noise is None:
            actions = model.get_action(dict(obs))["action_pred"]
        else:
            horizon = int(model.config.action_horizon)
            options = {"action_horizon": horizon, "rtc_overlap_steps": horizon, "rtc_frozen_steps": 0,
                       "rtc_ramp_rate": _GROOT_NOISE_RAMP_RATE}
            actions = model.get_action({**obs, "action": noise}, options=options)["action_pred"]
    if action_dim is not None:
        actions = actions[..., :action_dim]
    return actions


def _pi05_action_chunk(policy: nn.Module, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
    """``PI05Policy.predict_action_chunk(batch, **kwargs)`` without the ``self.eval()`` it makes at
    every call: the same operations in the same order (image preprocessing, the model's
    ``sample_actions``, the slice to the configured action dimension), under ``torch.no_grad``.
    That ``eval()`` walks every module of the policy and sets its flag again (560 modules in
    compiled BF16, 276 in W4A4, whose sites are fused: 2.6 against 1.5 ms of CPU per call on a
    two-core workstation, 2026-12-25), host time a compiled call's GPU waits for; the policy is
    already in eval mode (:func:`sample_actions` switches a model in training mode once).
    tests/test_policies_build.py checks it bit for bit against lerobot's method."""
    from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
    with torch.no_grad():
        images, img_masks = policy._preprocess_images(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        actions = policy.model.sample_actions(images, img_masks, tokens, masks, **kwargs)
        return actions[:, :, :policy.config.output_features[ACTION].shape[0]]


# --------------------------------------------------------------------------------------------
# checkpoints
# --------------------------------------------------------------------------------------------

def save_checkpoint(model: nn.Module, path: str | os.PathLike) -> Path:
    """``save_pretrained`` plus what :func:`load_checkpoint` needs to rebuild a *tiny* model
    (GR00T: the Qwen3-VL backbone config in ``fq_backbone/``; pi0.5: the tiny spec)."""
    family = family_of(model)
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(path)
    build = dict(getattr(model, "_fq_build", {}) or {"family": family, "size": "unknown"})
    if family == "groot_n17":
        (path / GROOT_BACKBONE_DIR).mkdir(exist_ok=True)
        model.backbone.model.config.save_pretrained(path / GROOT_BACKBONE_DIR)
    (path / BUILD_SIDECAR).write_text(json.dumps(build, indent=1, sort_keys=True))
    return path


def _resolve_local(hub_id_or_local_path: str | os.PathLike, revision: str | None) -> tuple[Path, bool]:
    """A local folder holding the checkpoint: the path itself, or the hub snapshot at ``revision``."""
    local = Path(hub_id_or_local_path).expanduser()
    if local.exists():
        if not local.is_dir():
            raise CheckpointLoadError(f"{local} is a file; expected a checkpoint folder")
        if revision is not None:
            logging.getLogger(__name__).warning(
                "load_checkpoint: revision %r ignored for the local folder %s", revision, local)
        return local.resolve(), True
    from huggingface_hub import snapshot_download

    try:
        folder = snapshot_download(str(hub_id_or_local_path), revision=revision, repo_type="model")
    except Exception as exc:  # offline, unknown repo, unknown revision, ...
        raise CheckpointLoadError(
            f"cannot fetch checkpoint {hub_id_or_local_path!r} at revision {revision!r}: "
            f"{type(exc).__name__}: {exc}") from exc
    return Path(folder), False


def _weight_files(folder: Path) -> list[Path]:
    single = folder / "model.safetensors"
    index = folder / "model.safetensors.index.json"
    if single.exists():
        return [single]
    if index.exists():
        try:
            weight_map = json.loads(index.read_text())["weight_map"]
        except Exception as exc:
            raise CheckpointLoadError(f"unreadable weight index {index}: {exc}") from exc
        files = [folder / name for name in sorted(set(weight_map.values()))]
        missing = [str(f) for f in files if not f.exists()]
        if missing:
            raise CheckpointLoadError(f"weight shards listed in {index} are missing: {missing}")
        return files
    raise CheckpointLoadError(f"no model.safetensors (or sharded index) in {folder}")


def _check_weight_headers(files: list[Path]) -> None:
    """Open every weight file's header (cheap) so a corrupt file fails before any loader runs."""
    from safetensors import safe_open

    for file in files:
        try:
            with safe_open(str(file), framework="pt") as handle:
                handle.keys()
        except Exception as exc:
            raise CheckpointLoadError(f"corrupt weight file {file}: {type(exc).__name__}: {exc}") from exc


def _canonical_key(key: str) -> str:
    return ".".join(part for part in key.split(".") if part != "model")


def _verify_loaded(
    model: nn.Module,
    files: list[Path],
    *,
    key_map=None,
    allowed_missing: tuple[str, ...] = (),
    source: str,
) -> None:
    """Every persistent tensor of ``model`` must equal the weight files' tensor (same dtype cast).

    ``key_map(file_key) -> model keys`` (a list, possibly empty) mirrors the loader's own
    renaming; keys that still miss are matched on their form without ``model.`` segments. Model keys in
    ``allowed_missing`` (suffixes; tied or never on the action path) may be absent.
    """
    from safetensors import safe_open

    state = model.state_dict()
    canon: dict[str, str | None] = {}
    for k in state:
        c = _canonical_key(k)
        canon[c] = None if c in canon else k          # None: ambiguous
    checked: set[str] = set()
    unequal: list[str] = []
    unmatched_file: list[str] = []
    for file in files:
        try:
            handle = safe_open(str(file), framework="pt")
        except Exception as exc:
            raise CheckpointLoadError(f"corrupt weight file {file}: {type(exc).__name__}: {exc}") from exc
        with handle:
            for fkey in handle.keys():
                targets = key_map(fkey) if key_map is not None else [fkey]
                resolved = [k if k in state else canon.get(_canonical_key(k)) for k in targets]
                if not resolved or None in resolved:
                    unmatched_file.append(fkey)
                    resolved = [k for k in resolved if k is not None]
                if not resolved:
                    continue
                try:
                    tensor = handle.get_tensor(fkey)
                except Exception as exc:
                    raise CheckpointLoadError(f"corrupt tensor {fkey} in {file}: {exc}") from exc
                for mkey in resolved:
                    have = state[mkey]
                    if have.is_meta or tensor.shape != have.shape or not torch.equal(
                            tensor.to(device=have.device, dtype=have.dtype), have):
                        unequal.append(mkey)
                    checked.add(mkey)
    # Tied tensors (one storage under several names) are saved once: a checked alias counts.
    by_storage: dict[tuple, list[str]] = {}
    for k, v in state.items():
        if not v.is_meta and v.numel():
            by_storage.setdefault((v.device, v.untyped_storage().data_ptr(), v.storage_offset(),
                                   tuple(v.shape)), []).append(k)
    for aliases in by_storage.values():
        if len(aliases) > 1 and any(a in checked for a in aliases):
            checked.update(aliases)
    missing = [k for k in state if k not in checked and not any(k.endswith(s) for s in allowed_missing)]
    if missing or unequal:
        lines = [f"checkpoint {source} did not load exactly into {type(model).__name__}:"]
        if missing:
            lines.append(f"  {len(missing)} model tensors absent from the weight files "
                         f"(lerobot/transformers would leave them random), e.g. {missing[:5]}")
        if unequal:
            lines.append(f"  {len(unequal)} tensors differ from the weight files, e.g. {unequal[:5]}")
        if unmatched_file:
            lines.append(f"  {len(unmatched_file)} file tensors match no model tensor, e.g. {unmatched_file[:5]}")
        raise CheckpointLoadError("\n".join(lines))


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except Exception as exc:
        raise CheckpointLoadError(f"unreadable {path}: {exc}") from exc


def load_checkpoint(
    hub_id_or_local_path: str | os.PathLike,
    revision: str | None = None,
    family: str = "groot_n17",
    *,
    dtype: torch.dtype | None = None,
    device: str | torch.device = "cpu",
):
    """Load a real checkpoint (hub id at a pinned ``revision``, or a local folder) and verify it.

    The folder is resolved first (``snapshot_download(repo, revision=revision)`` for hub ids), so
    config and weights come from the same pinned revision, then loaded through the family's
    ``from_pretrained``:

    - ``groot_n17``: an Isaac-GR00T / transformers folder (config ``model_type`` "Gr00tN1d7") via
      ``GR00TN17.from_pretrained``; a LeRobot ``GrootPolicy`` folder (config ``type`` "groot") via
      ``GrootPolicy.from_pretrained`` (its base model comes from ``base_model_path``), returning
      the inner ``GR00TN17``. The unused LM head is re-tied to the embeddings as GrootPolicy does.
    - ``pi05``: ``PI05Policy.from_pretrained`` (which forwards neither ``revision`` to its weight
      download nor any failure: it prints and returns random weights).

    Afterwards every model tensor is compared with the weight files; anything missing, unequal
    or unreadable raises :class:`CheckpointLoadError`. Returns the model in eval mode.
    """
    family = _canonical_family(family)
    source = f"{hub_id_or_local_path!s}@{revision}" if revision else str(hub_id_or_local_path)
    folder, _is_local = _resolve_local(hub_id_or_local_path, revision)
    if not (folder / "config.json").exists():
        raise CheckpointLoadError(f"no config.json in checkpoint folder {folder} ({source})")
    files = _weight_files(folder)
    _check_weight_headers(files)
    build = _read_json(folder / BUILD_SIDECAR)
    if build and build.get("family") not in (None, family):
        raise CheckpointLoadError(f"{source} holds a {build.get('family')} checkpoint, not {family}")
    if family == "groot_n17":
        model = _load_groot(folder, files, source)
    else:
        model = _load_pi05(folder, files, source, build, dtype, device)
    if family == "groot_n17":
        model = model.to(device=device, dtype=dtype) if dtype is not None else model.to(device=device)
    _realign_tensors(model)
    model.eval()
    model._fq_build = {**build, "source": str(hub_id_or_local_path), "revision": revision}
    return model


def _realign_tensors(model: nn.Module, alignment: int = 64) -> int:
    """Copy every parameter and buffer whose data is not ``alignment``-byte aligned into fresh
    (aligned) memory, in place, keeping tied parameters tied; returns how many were copied.

    Weight files are memory-mapped at 8-byte offsets, and CPU BLAS picks its kernels by operand
    alignment, so without this a loaded model rounds differently from the model that was saved
    (seen: one float32 ulp in GR00T's timestep embedding)."""
    copied = 0
    for p in model.parameters():
        if p.device.type == "cpu" and p.data_ptr() % alignment:
            p.data = p.data.clone()
            copied += 1
    for mod in model.modules():
        for name, b in mod._buffers.items():  # noqa: SLF001
            if b is not None and b.device.type == "cpu" and b.data_ptr() % alignment:
                mod._buffers[name] = b.clone()  # noqa: SLF001
                copied += 1
    return copied


def _load_groot(folder: Path, files: list[Path], source: str):
    from lerobot.policies.groot.groot_n1_7 import GR00TN17, _tie_unused_qwen_lm_head

    config = _read_json(folder / "config.json")
    allowed = ("backbone.model.lm_head.weight",)
    try:
        # transformers reports the tied, unused LM head as MISSING; _verify_loaded checks the rest.
        with _quiet_logger("lerobot.policies.groot.groot_n1_7"), _quiet_logger("transformers.modeling_utils"), \
                _quiet_logger("transformers.integrations.tensor_parallel"):
            if config.get("type") == "groot":              # LeRobot GrootPolicy checkpoint
                from lerobot.policies.groot.modeling_groot import GrootPolicy

                policy = GrootPolicy.from_pretrained(str(folder), local_files_only=True)
                model = policy._groot_model  # noqa: SLF001
                def key_map(k):
                    return [k[len("_groot_model."):]] if k.startswith("_groot_model.") else []
            else:
                overrides: dict[str, Any] = {}
                backbone_dir = folder / GROOT_BACKBONE_DIR
                if (backbone_dir / "config.json").exists():
                    overrides["model_name"] = str(backbone_dir)
                model = GR00TN17.from_pretrained(str(folder), local_files_only=True, **overrides)
                key_map = None
    except CheckpointLoadError:
        raise
    except Exception as exc:
        raise CheckpointLoadError(f"GR00T N1.7 checkpoint {source} failed to load: "
                                  f"{type(exc).__name__}: {exc}") from exc
    _tie_unused_qwen_lm_head(model.backbone.model)
    _verify_loaded(model, files, key_map=key_map, allowed_missing=allowed, source=source)
    return model


class _KeyTag:
    """Stand-in value so lerobot's key fixer can be replayed on key names alone."""

    def __init__(self, key: str):
        self.key = key

    def clone(self):
        return self


def _load_pi05(folder: Path, files: list[Path], source: str, build: dict[str, Any],
               dtype: torch.dtype | None, device: str | torch.device):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    try:
        config = PreTrainedConfig.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:
        raise CheckpointLoadError(f"pi0.5 config of {source} failed to load: {exc}") from exc
    if getattr(config, "type", "pi05") != "pi05":
        raise CheckpointLoadError(f"{source} is a {config.type!r} policy, not pi05")
    if dtype is not None:
        config.dtype = _pi05_dtype_name(dtype)
    config.device = str(torch.device(device))
    tiny = contextlib.nullcontext()
    if build.get("size") == "tiny":
        spec_fields = dict(build.get("spec") or {})
        if "cameras" in spec_fields:
            spec_fields["cameras"] = tuple(spec_fields["cameras"])
        tiny = _pi05_tiny_patches(Pi05TinySpec(**spec_fields))
    printed = io.StringIO()
    try:
        with tiny, contextlib.redirect_stdout(printed):
            policy = PI05Policy.from_pretrained(str(folder), config=config, local_files_only=True, strict=False)
    except Exception as exc:
        raise CheckpointLoadError(f"pi0.5 checkpoint {source} failed to load: {type(exc).__name__}: "
                                  f"{exc}\n{printed.getvalue()}") from exc

    # Replay lerobot's own renaming (_fix_pytorch_state_dict_keys + "model." prefix) on key names.
    from safetensors import safe_open

    fkeys: list[str] = []
    for file in files:
        try:
            with safe_open(str(file), framework="pt") as handle:
                fkeys.extend(handle.keys())
        except Exception as exc:
            raise CheckpointLoadError(f"corrupt weight file {file}: {type(exc).__name__}: {exc}\n"
                                      f"lerobot said:\n{printed.getvalue()}") from exc
    fixed = policy._fix_pytorch_state_dict_keys({k: _KeyTag(k) for k in fkeys}, policy.config)  # noqa: SLF001
    mapping: dict[str, list[str]] = {}
    for new_key, tag in fixed.items():
        mapping.setdefault(tag.key, []).append(new_key if new_key.startswith("model.") else f"model.{new_key}")
    allowed = ("gemma_expert.lm_head.weight",)   # the expert's LM head is never called
    try:
        _verify_loaded(policy, files, key_map=lambda k: mapping.get(k, []), allowed_missing=allowed,
                       source=source)
    except CheckpointLoadError as exc:
        raise CheckpointLoadError(f"{exc}\nlerobot said:\n{printed.getvalue().strip()}") from None
    return policy
