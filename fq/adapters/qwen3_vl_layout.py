"""GR00T N1.7's Qwen3-VL backbone, run for a fixed observation layout: one graph, no host reads.

lerobot's ``Qwen3Backbone.forward`` reaches transformers' Qwen3-VL code, which works out the
geometry of every observation on the host while it runs: ``grid_thw.tolist()`` for the vision
tower's position embeddings and rotary table, the per-image split of its attention, the
multimodal RoPE index (``.item()`` per image), boolean indexing at the image tokens (DeepStack)
and a token-count check. Under ``torch.compile`` each of those is a graph break (32 breaks, 39
graphs in the 16-layer backbone) and, on the GPU, a wait for the device: on the H100 the
compiled BF16 backbone took 36.0 of the policy's 52.0 ms per call while the GPU ran kernels for
13.0 ms of the whole call (results/bench/policy-groot_n17-h100-2026-12-14-partial.json).

All of that geometry depends only on the observation's *layout*: the images' patch grids and
where the image tokens and padding sit in the prompt. A deployed policy sees one layout per
camera setup and prompt, so an inference engine computes it once. :func:`install_layout_forward`
gives a backbone that behaviour:

- ``forward`` (eager) reads the layout key of the observation in one small device-to-host copy,
  and takes the :class:`ObservationLayout` from a cache (built on the first observation of a
  layout with transformers' and lerobot's own functions: the vision tower's interpolated position
  embeddings and rotary table, the 4-row position ids, the causal mask, the image-token indices);
- ``forward_with_layout`` is the tensor work alone, the compile target: the same modules in the
  same order as the stock forward (bit-identical outputs in eager mode: tests/test_qwen3_vl_layout.py),
  with the layout's Python ints fixed at trace time.

Skipped because nothing reaches the actions: the final text norm and ``lm_head`` (lerobot computes
them and keeps the last decoder layer's output), the hidden-state recording, and the key/value
cache (never read). Videos and flash attention are not handled (the GR00T latency protocol uses
neither): a backbone configured for them is refused, never run on a different path.
"""
from __future__ import annotations

from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import nn

LAYOUT_CACHE_SIZE = 8
IMAGE_INPUTS = ("input_ids", "attention_mask", "pixel_values", "image_grid_thw")  # what the backbone reads


@dataclass(frozen=True, eq=False)
class ObservationLayout:
    """What the Qwen3-VL forward derives from an observation's layout, computed once per layout.

    ``patch_lengths``: vision patches per image (the blocks of the vision attention);
    ``vision_pos_embeds``: the interpolated absolute position embeddings of the patches;
    ``vision_cos``/``vision_sin``: the vision rotary table; ``image_index``: the flattened
    (batch x sequence) indices of the image tokens, in order; ``position_ids``: the 4-row
    (text, temporal, height, width) position ids; ``causal_mask``: the text attention mask
    transformers builds from the attention mask (None where SDPA's causal flag does it)."""

    patch_lengths: tuple[int, ...]
    vision_pos_embeds: torch.Tensor
    vision_cos: torch.Tensor
    vision_sin: torch.Tensor
    image_index: torch.Tensor
    position_ids: torch.Tensor
    causal_mask: torch.Tensor | None


class LayoutForward:
    """Mixed into the backbone's class by :func:`install_layout_forward` (class methods, so a
    compile target on ``forward_with_layout`` can be wrapped and unwrapped on the instance)."""

    _fq_layout_forward = True

    def forward(self, vl_input):
        self.set_frozen_modules_to_eval_mode()
        return self.forward_with_layout(vl_input, self.observation_layout(vl_input))

    # ---- the layout: host work, once per layout ------------------------------------------------
    def layout_key(self, vl_input) -> tuple:
        """The observation's layout in one device-to-host copy: the images' patch grids, the
        token types (text, image, video) and the attention mask, with the tensors' shapes and the
        version of the weights the layout's cached embeddings derive from."""
        ids, grid = vl_input["input_ids"], vl_input["image_grid_thw"]
        mask = vl_input["attention_mask"]
        cfg = self.model.config
        types = (ids == cfg.image_token_id).to(torch.int64) + 2 * (ids == cfg.video_token_id).to(torch.int64)
        flat = torch.cat([grid.reshape(-1).to(ids.device, torch.int64), types.reshape(-1),
                          mask.reshape(-1).to(ids.device, torch.int64)])
        w = self.visual.pos_embed.weight
        return (tuple(ids.shape), tuple(grid.shape), tuple(flat.cpu().tolist()), w.data_ptr(), w._version,
                str(ids.device))

    def observation_layout(self, vl_input) -> ObservationLayout:
        for key in ("pixel_values_videos", "video_grid_thw"):
            if key in vl_input:
                raise NotImplementedError(f"the layout forward of the GR00T backbone takes images only; "
                                          f"the observation has '{key}'")
        for key in IMAGE_INPUTS:
            if key not in vl_input:
                raise KeyError(f"the GR00T backbone's input has no '{key}'")
        cache = self.__dict__.setdefault("_fq_layouts", OrderedDict())
        key = self.layout_key(vl_input)
        layout = cache.get(key)
        if layout is None:
            layout = cache[key] = self.build_layout(vl_input)
            while len(cache) > LAYOUT_CACHE_SIZE:
                cache.popitem(last=False)
        cache.move_to_end(key)
        return layout

    @torch.no_grad()
    def build_layout(self, vl_input) -> ObservationLayout:
        """The layout of one observation, with the functions the stock forward calls."""
        from transformers.masking_utils import create_causal_mask
        visual, cfg = self.visual, self.model.config
        grid = vl_input["image_grid_thw"]
        rows = [tuple(int(v) for v in r) for r in grid.tolist()]
        merge = visual.spatial_merge_size
        n_tokens = sum(t * h * w for t, h, w in rows) // (merge * merge)
        ids = vl_input["input_ids"]
        image_index = (ids == cfg.image_token_id).reshape(-1).nonzero().reshape(-1)
        if image_index.numel() != n_tokens:
            raise ValueError(f"the prompt has {image_index.numel()} image tokens, the images' grids "
                             f"{rows} give {n_tokens}")
        rot = visual.rot_pos_emb(grid).reshape(n_tokens * merge * merge, -1)
        emb = torch.cat((rot, rot), dim=-1)
        model_input = {k: vl_input[k] for k in IMAGE_INPUTS}
        self._ensure_mm_token_type_ids(model_input)
        self._ensure_legacy_qwen3_position_ids(model_input)
        position_ids = model_input.get("position_ids")
        if position_ids is None or position_ids.shape[0] != 4:
            raise NotImplementedError("the layout forward expects lerobot's 4-row Qwen3-VL position ids")
        text = self.language_model
        embeds_like = torch.empty(*ids.shape, text.config.hidden_size, dtype=text.embed_tokens.weight.dtype,
                                  device=ids.device)
        causal_mask = create_causal_mask(config=text.config, inputs_embeds=embeds_like,
                                         attention_mask=vl_input["attention_mask"], past_key_values=None,
                                         position_ids=position_ids[0])
        return ObservationLayout(
            patch_lengths=tuple(t * h * w for t, h, w in rows),
            vision_pos_embeds=visual.fast_pos_embed_interpolate(grid),
            vision_cos=emb.cos(), vision_sin=emb.sin(),
            image_index=image_index, position_ids=position_ids, causal_mask=causal_mask)

    # ---- the tensor work: the compile target ---------------------------------------------------
    def forward_with_layout(self, vl_input, layout: ObservationLayout):
        from transformers.feature_extraction_utils import BatchFeature
        ids, attention_mask = vl_input["input_ids"], vl_input["attention_mask"]
        with _no_output_recording():
            image_embeds, deepstack = vision_tower(self.visual, vl_input["pixel_values"], layout)
            features = text_model(self.language_model, ids, image_embeds, deepstack, layout)
        return BatchFeature(data={"backbone_features": features,
                                  "backbone_attention_mask": attention_mask == 1,
                                  "image_mask": ids == self.model.config.image_token_id})


@contextmanager
def _no_output_recording():
    """What transformers' ``capture_outputs`` does around a forward that records nothing: its
    output-recording hooks (installed on the decoder layers by the first stock call with
    ``output_hidden_states``) see an empty collector. Inside ``torch.compile`` the collector is a
    plain attribute, so the hooks trace away instead of breaking the graph at ``ContextVar.get``."""
    try:
        from transformers.utils.output_capturing import _active_collector
    except ImportError:  # a transformers without output recording: no hooks to quiet
        yield
        return
    token = _active_collector.set({})
    try:
        yield
    finally:
        _active_collector.reset(token)


def vision_attention(attn: nn.Module, x: torch.Tensor, layout: ObservationLayout) -> torch.Tensor:
    """Qwen3-VL's vision self-attention, block-diagonal over the images, with the blocks' lengths
    fixed by the layout (the stock code reads them from ``cu_seqlens`` on the host)."""
    from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS
    from transformers.models.qwen3_vl.modeling_qwen3_vl import apply_rotary_pos_emb_vision, eager_attention_forward
    n = x.shape[0]
    q, k, v = attn.qkv(x).reshape(n, 3, attn.num_heads, -1).permute(1, 0, 2, 3).unbind(0)
    q, k = apply_rotary_pos_emb_vision(q, k, layout.vision_cos, layout.vision_sin)
    q, k, v = (t.transpose(0, 1).unsqueeze(0) for t in (q, k, v))
    interface = ALL_ATTENTION_FUNCTIONS.get_interface(attn.config._attn_implementation, eager_attention_forward)
    lengths = list(layout.patch_lengths)
    out = [interface(attn, qi, ki, vi, attention_mask=None, scaling=attn.scaling, dropout=0.0, is_causal=False)[0]
           for qi, ki, vi in zip(q.split(lengths, 2), k.split(lengths, 2), v.split(lengths, 2))]
    return attn.proj(torch.cat(out, dim=1).reshape(n, -1).contiguous())


def vision_tower(visual: nn.Module, pixel_values: torch.Tensor, layout: ObservationLayout):
    """The vision tower's merged patch embeddings and DeepStack features (its blocks, with
    :func:`vision_attention`)."""
    h = visual.patch_embed(pixel_values.type(visual.dtype)) + layout.vision_pos_embeds
    h = h.reshape(h.shape[0], -1)
    deepstack = []
    for i, blk in enumerate(visual.blocks):
        h = h + vision_attention(blk.attn, blk.norm1(h), layout)
        h = h + blk.mlp(blk.norm2(h))
        if i in visual.deepstack_visual_indexes:
            deepstack.append(visual.deepstack_merger_list[visual.deepstack_visual_indexes.index(i)](h))
    return visual.merger(h), deepstack


def _add_at(h: torch.Tensor, index: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``h`` with ``values`` added at the flattened token indices (DeepStack's injection)."""
    h = h.clone()
    flat = h.view(-1, h.shape[-1])
    flat[index] = flat[index] + values.to(h.dtype)
    return h


def text_model(text: nn.Module, ids: torch.Tensor, image_embeds: torch.Tensor, deepstack: list,
               layout: ObservationLayout) -> torch.Tensor:
    """The Qwen3-VL text layers lerobot keeps, on the prompt with the image embeddings in place of
    its image tokens; the output of the last decoder layer (before the final norm), which is what
    lerobot hands to the action head."""
    x = text.embed_tokens(ids)
    flat = x.view(-1, x.shape[-1]).clone()
    flat[layout.image_index] = image_embeds.to(x.dtype)
    h = flat.view_as(x)
    pos = layout.position_ids
    rope = text.rotary_emb(h, pos[1:])
    last = len(text.layers) - 1
    for i, layer in enumerate(text.layers):
        h = layer(h, attention_mask=layout.causal_mask, position_ids=pos[0], past_key_values=None,
                  position_embeddings=rope)
        if i == last:
            return h
        if i < len(deepstack):
            h = _add_at(h, layout.image_index, deepstack[i])
    return h


_CLASSES: dict[type, type] = {}


def install_layout_forward(backbone: nn.Module) -> nn.Module:
    """Give a lerobot ``Qwen3Backbone`` the layout forward (its class becomes a subclass with
    :class:`LayoutForward` mixed in; weights, submodules and state dict unchanged). Idempotent."""
    base = type(backbone)
    if getattr(base, "_fq_layout_forward", False):
        return backbone
    attn = getattr(backbone.visual.config, "_attn_implementation", None)
    if attn is not None and "flash" in str(attn):
        raise NotImplementedError(f"the layout forward of the GR00T backbone runs the vision attention per "
                                  f"image with SDPA or eager attention, not '{attn}'")
    if base not in _CLASSES:
        _CLASSES[base] = type(base.__name__ + "WithLayout", (LayoutForward, base), {"__module__": __name__})
    backbone.__class__ = _CLASSES[base]
    return backbone
