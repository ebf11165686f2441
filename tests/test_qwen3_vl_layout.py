"""GR00T N1.7's backbone with the layout forward (fq.adapters.qwen3_vl_layout) against lerobot's
stock forward of the same model: identical outputs, bit for bit in eager mode, on fresh random
observations of several layouts; one graph and no graph break under torch.compile; the layout
computed once per layout; clear refusals of what it does not handle."""
import random

import pytest
import torch

from fq.adapters.qwen3_vl_layout import LAYOUT_CACHE_SIZE, install_layout_forward
from fq.policies.build import build_groot_n17, make_observation


def _observation(model, seed: int, *, batch=1, n_images=2, text_len=None, image_size=None, pad=0):
    obs = make_observation(model, batch=batch, seed=seed, n_images=n_images, text_len=text_len, image_size=image_size)
    if pad:  # the last sample left-padded: its first ``pad`` tokens (text) masked out
        obs["attention_mask"][-1, :pad] = 0
    return model.prepare_input(obs)[0]


def _stock(model):
    """The model's backbone without the layout forward (its lerobot class)."""
    bb = model.backbone
    if getattr(type(bb), "_fq_layout_forward", False):
        bb.__class__ = type(bb).__mro__[2]
    return bb


@pytest.fixture(scope="module", params=[torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def model(request):
    seed = random.Random().randrange(1 << 16)  # fresh weights each run; failures name the seeds
    m = build_groot_n17("tiny", seed=seed)
    m._test_seed = seed
    m.backbone.to(request.param)
    for cfg in (m.backbone.model.config, m.backbone.model.config.text_config):
        cfg.use_cache = False  # as the latency protocol runs it (a cache is never read)
    return m


LAYOUTS = [dict(), dict(n_images=1), dict(batch=2, pad=2), dict(text_len=5, image_size=96), dict(batch=2, n_images=3)]


@pytest.mark.parametrize("layout", LAYOUTS, ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()) or "default")
def test_layout_forward_equals_stock_forward_bitwise(model, layout):
    seed = random.Random().randrange(1 << 30)
    vl = _observation(model, seed, **layout)
    with torch.no_grad():
        want = _stock(model)(vl)
        install_layout_forward(model.backbone)
        got = model.backbone(vl)
        again = model.backbone(_observation(model, seed, **layout))  # the cached layout
    assert set(got) == set(want)
    for k in want:
        assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape, k
        assert torch.equal(got[k], want[k]), (f"{k} differs (weights seed {model._test_seed}, input seed {seed}): "
                                              f"max |d| {(got[k].float() - want[k].float()).abs().max().item()}")
        assert torch.equal(again[k], want[k]), k
    assert torch.isfinite(want["backbone_features"].float()).all()


def test_one_layout_built_per_layout(model):
    install_layout_forward(model.backbone)
    bb = model.backbone
    bb.__dict__.pop("_fq_layouts", None)
    built = []
    inner = type(bb).build_layout
    bb.build_layout = lambda vl: built.append(1) or inner(bb, vl)
    try:
        with torch.no_grad():
            for seed in range(3):  # new pixels and text, same layout
                bb(_observation(model, 10 + seed))
            assert len(built) == 1
            bb(_observation(model, 20, pad=1))  # the padding moves the positions: a new layout
            bb(_observation(model, 21, n_images=1))
            assert len(built) == 3
            for n in range(LAYOUT_CACHE_SIZE + 2):  # the cache keeps the most recent layouts
                bb(_observation(model, 30 + n, text_len=2 + n))
            assert len(bb._fq_layouts) == LAYOUT_CACHE_SIZE
    finally:
        del bb.build_layout


def test_compiled_layout_forward_is_one_graph_without_breaks(model):
    from torch._dynamo.utils import counters

    from fq.bench.policy import compile_model, compile_stats
    install_layout_forward(model.backbone)
    vl = _observation(model, 5)
    with torch.no_grad():
        want = model.backbone(vl)
    torch._dynamo.reset()
    counters.clear()
    graphs = []

    def backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward
    compile_model(model, [("backbone", "forward_with_layout")], "default", backend=backend)
    try:
        with torch.no_grad():
            got = model.backbone(vl)
            model.backbone(_observation(model, 6))  # same layout: no recompilation
        stats = compile_stats()
        assert stats["graph_breaks"] == 0, stats["graph_break_reasons"]
        assert len(graphs) == 1 and stats["unique_graphs"] == 1
        ops = {str(n.target) for n in graphs[0].graph.nodes if n.op == "call_function"}
        assert not any("nonzero" in o or "_local_scalar_dense" in o for o in ops)
        torch.testing.assert_close(got["backbone_features"], want["backbone_features"], rtol=0, atol=0)
    finally:
        model.backbone.__dict__.pop("forward_with_layout", None)
        torch._dynamo.reset()


def test_refusals_name_the_problem(model):
    install_layout_forward(model.backbone)
    vl = _observation(model, 1)
    with pytest.raises(NotImplementedError, match="pixel_values_videos"):
        model.backbone({**vl, "pixel_values_videos": vl["pixel_values"]})
    bad = dict(vl)
    bad["image_grid_thw"] = bad["image_grid_thw"][:1]  # two images' tokens, one image's grid
    with pytest.raises(ValueError, match="image tokens"):
        model.backbone(bad)
    missing = {k: v for k, v in vl.items() if k != "attention_mask"}
    with pytest.raises(KeyError, match="attention_mask"):
        model.backbone(missing)


def test_flash_attention_backbone_is_refused():
    m = build_groot_n17("tiny", seed=0)
    m.backbone.visual.config._attn_implementation = "flash_attention_2"
    with pytest.raises(NotImplementedError, match="flash_attention_2"):
        install_layout_forward(m.backbone)
    assert not getattr(type(m.backbone), "_fq_layout_forward", False)


def test_install_is_idempotent_and_keeps_the_state_dict():
    m = build_groot_n17("tiny", seed=0)
    before = {k: v.clone() for k, v in m.backbone.state_dict().items()}
    install_layout_forward(m.backbone)
    cls = type(m.backbone)
    install_layout_forward(m.backbone)
    assert type(m.backbone) is cls and cls.__mro__[2].__name__ == "Qwen3Backbone"
    after = m.backbone.state_dict()
    assert list(after) == list(before) and all(torch.equal(after[k], before[k]) for k in before)
