"""quantize_site: the offline stages of Algorithm 1 for one site and its consumers.

For site v with streamed statistics: fix T_v from eq. (family) and r_v from eq. (quant);
G_v = T_v U U^T T_v^T; for each consumer W~ = W T_v^-1, rounded by GPTQ at 4 bits or RTN at
8 bits; store codes, scales and bias. Walking a model to find sites lives in adapters.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from .calibration import SiteStatistics
from .config import SiteConfig
from .errors import SiteError
from .fold import Site, absorb_diagonal_into_gain
from .gptq import GPTQ
from .hadamard import check_block_size
from .qlinear import QuantLinear, SitePrologue, WeightOnlyLinear
from .quant import fake_quantize_activations, qmax, quantize_weight_rtn
from .smoothing import consumer_input_absmax, smoothquant_scales
from .transforms import BlockHadamard, CompositeRotation, IdentityRotation, Rotation, Transform


def make_rotation(kind: str, stats: SiteStatistics, beta: int, site: str) -> Rotation:
    """The R of eq. (family) chosen by a preset."""
    if kind == "identity":
        return IdentityRotation()
    check_block_size(stats.channels, beta, site)
    if kind == "hadamard":
        return BlockHadamard(beta)
    if kind == "composite":
        stats.require_tokens()
        return CompositeRotation.from_statistics(stats.absmax, stats.G, beta)
    raise SiteError(f"site '{site}': unknown rotation '{kind}'")


def build_transform(stats: SiteStatistics, weights: list[torch.Tensor], cfg: SiteConfig, site: str,
                    rotation: Rotation | None = None) -> Transform:
    """Fix T_v = D_o R D_i (eq. family) with SmoothQuant scales over all consumers.

    Fold-before calibrates S in the original coordinates (a_c = absmax x_c, w_c = max over
    consumers of |W_jc|); fold-after calibrates P after the rotation (absmax of (R x)_c and of
    the rotated weights' columns).
    """
    rot = rotation if rotation is not None else make_rotation(cfg.rotation, stats, cfg.beta, site)
    if cfg.fold == "none":
        return Transform(rotation=rot)
    stats.require_tokens()
    if cfg.fold == "before":
        s = smoothquant_scales(stats.absmax, consumer_input_absmax(weights), cfg.alpha, cfg.scale_floor, cfg.scale_bounds)
        return Transform.fold_before(s, rot)
    # fold-after: statistics in rotated coordinates
    if isinstance(rot, BlockHadamard) and stats.absmax_rotated is not None and stats.beta == rot.beta:
        a = stats.absmax_rotated
    else:
        if stats.reservoir.shape[0] == 0:
            raise SiteError(f"site '{site}': fold-after with this rotation needs reservoir tokens")
        a = rot.apply(stats.reservoir.double()).abs().amax(0)
    w_rot = [rot.apply(w.detach().double()) for w in weights]
    p = smoothquant_scales(a, consumer_input_absmax(w_rot), cfg.alpha, cfg.scale_floor, cfg.scale_bounds)
    return Transform.fold_after(p, rot)


def search_clip_ratio(z: torch.Tensor, folded_weights: list[torch.Tensor], bits: int, grid) -> tuple[float, dict]:
    """Grid-search r minimizing sum_i ||W~_i (z_hat(r) - z)||^2 on calibration tokens (eq. quant's r)."""
    if z.shape[0] == 0:
        return 1.0, {}
    errs = {}
    for r in grid:
        e = fake_quantize_activations(z, bits, float(r)) - z
        errs[float(r)] = float(sum(((e.to(w.device) @ w.double().T) ** 2).sum() for w in folded_weights))
    best = min(errs, key=lambda r: (errs[r], -r))
    return best, errs


@dataclass
class QuantizedSite:
    """The result of quantize_site: the runtime prologue and one module per consumer."""

    name: str
    channels: int
    config: SiteConfig
    prologue: SitePrologue | None
    modules: dict[str, nn.Module]
    transform: Transform
    clip_ratio: float
    gain_absorbed: bool
    spread: dict = field(default_factory=dict)
    clip_errors: dict = field(default_factory=dict)

    def summary(self) -> dict:
        bits = "W4A16" if self.config.weight_only else f"W{self.config.bits}A{self.config.bits}"
        return {"site": self.name, "channels": self.channels, "consumers": list(self.modules), "bits": bits,
                "transform": self.transform.describe(), "clip_ratio": self.clip_ratio,
                "gain_absorbed": self.gain_absorbed, "method": self.config.method,
                "spread_per_tensor": self.spread.get("per_tensor"), "spread_per_token": self.spread.get("per_token")}


def quantize_site(site: Site, stats: SiteStatistics, cfg: SiteConfig, backend: str = "auto") -> QuantizedSite:
    """Algorithm 1, offline stages, for one site: fix T_v and r_v, fold, round, pack.

    ``site`` carries the consumers (nn.Linear) and the preceding norm gain if any; ``stats``
    the streamed calibration statistics of the site's input. Modifies the norm gain in place
    when D_i is absorbed (eq. norm); consumers' original modules are left untouched, and the
    returned modules replace them.
    """
    stats.require_tokens()
    if stats.channels != site.channels:
        raise SiteError(f"site '{site.name}': statistics have {stats.channels} channels, site {site.channels}")
    weights = [c.weight.detach() for c in site.consumers]

    if cfg.weight_only:
        modules = {}
        G = stats.G
        for c in site.consumers:
            if cfg.method == "gptq" and cfg.bits == 4 and G is not None:
                g = GPTQ(site.channels, site.name)
                g.set_second_moment(G, stats.tokens)
                codes, scales = g.quantize(c.weight.detach(), cfg.bits, damp=cfg.gptq_damp,
                                           block_size=cfg.gptq_block_size, act_order=cfg.act_order)
            else:
                codes, scales = quantize_weight_rtn(c.weight.detach(), cfg.bits)
            modules[c.name] = WeightOnlyLinear(c.name, codes, scales, c.bias, cfg.bits, backend, c.weight.dtype,
                                               site=site.name)
        return QuantizedSite(site.name, site.channels, cfg, None, modules, Transform.identity(), 1.0, False,
                             stats.spread_audit())

    # 1. the shared transform T_v (and, for the ablation, a second consumer's own T_i)
    T = build_transform(stats, weights, cfg, site.name)
    site.transform = T
    if cfg.mismatch_rotation is not None and len(site.consumers) > 1:
        site.allow_mismatch = True
        alt = build_transform(stats, weights, cfg, site.name,
                              rotation=make_rotation(cfg.mismatch_rotation, stats, cfg.beta, site.name))
        site.consumers[1].transform = alt
    site.check_consistent()

    # 2. fold: W~_i = W_i T_i^-1 (T_i = T_v unless the ablation asked otherwise)
    folded = [site.consumer_transform(c).fold_into_weight(c.weight.detach().double()) for c in site.consumers]

    # 3. the clipping ratio r_v on calibration tokens in the transformed frame
    z_res = T.apply(stats.reservoir.double()) if stats.reservoir.shape[0] else stats.reservoir.double()
    clip_errors = {}
    if cfg.clip_ratio == "search":
        r, clip_errors = search_clip_ratio(z_res, folded, cfg.bits, cfg.clip_grid)
    else:
        r = float(cfg.clip_ratio)
    site.clip_ratio = r

    # 4. round: GPTQ with G_v = T U U^T T^T at 4 bits, RTN at 8 bits (or as the preset says)
    gptq = None
    if cfg.method == "gptq" and cfg.bits == 4:
        gptq = GPTQ(site.channels, site.name)
        gptq.set_second_moment(stats.transformed_second_moment(T), stats.tokens)

    # 5. gain absorption (eq. norm): the prologue applies only the remaining factors
    absorbed = bool(cfg.absorb_gain and site.norm is not None and T.d_in is not None)
    runtime = T
    if absorbed:
        absorb_diagonal_into_gain(site.norm, T.d_in)
        runtime = T.without_input_diagonal()

    static_delta = None
    if cfg.granularity == "tensor":
        if z_res.shape[0] == 0:
            raise SiteError(f"site '{site.name}': per-tensor scales need calibration tokens")
        static_delta = float(r * z_res.abs().max() / qmax(cfg.bits))
    prologue = SitePrologue(site.name, runtime, cfg.bits, r, cfg.granularity, static_delta, backend)
    prologue.to(site.consumers[0].weight.device)

    modules = {}
    for c, w in zip(site.consumers, folded):
        if gptq is not None:
            codes, scales = gptq.quantize(w, cfg.bits, damp=cfg.gptq_damp, block_size=cfg.gptq_block_size,
                                          act_order=cfg.act_order)
        else:
            codes, scales = quantize_weight_rtn(w, cfg.bits)
        modules[c.name] = QuantLinear(c.name, codes, scales, c.bias, cfg.bits, prologue, c.weight.dtype)
    return QuantizedSite(site.name, site.channels, cfg, prologue, modules, T, r, absorbed, stats.spread_audit(),
                         clip_errors)


def replace_module(root: nn.Module, dotted: str, new: nn.Module) -> nn.Module:
    """Swap the submodule at ``dotted`` (e.g. 'layers.0.self_attn.q_proj') for ``new``; returns the old one."""
    parent_name, _, child = dotted.rpartition(".")
    parent = root.get_submodule(parent_name) if parent_name else root
    old = getattr(parent, child)
    setattr(parent, child, new)
    return old
