"""GR00T N1.7's backbone with the layout forward (fq.adapters.qwen3_vl_layout) on the GPU: bit for
bit lerobot's stock forward in eager bf16, and compiled as the latency benchmark compiles it
(Inductor, CUDA graphs) one graph without breaks, within bf16 rounding of the eager output.
Marked gpu: skipped where there is no CUDA device (the CPU twin: tests/test_qwen3_vl_layout.py)."""
from __future__ import annotations

import random

import pytest
import torch

from fq.adapters.qwen3_vl_layout import install_layout_forward
from fq.policies.build import build_groot_n17, make_observation

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def _model():
    m = build_groot_n17("tiny", seed=random.Random().randrange(1 << 16), device="cuda")
    m.backbone.to(torch.bfloat16)
    for cfg in (m.backbone.model.config, m.backbone.model.config.text_config):
        cfg.use_cache = False
    return m


def _vl(m, seed, **kw):
    return m.prepare_input(make_observation(m, batch=1, seed=seed, device="cuda", **kw))[0]


@pytest.mark.parametrize("n_images", [1, 2])
def test_layout_forward_equals_stock_on_gpu(n_images):
    m = _model()
    vl = _vl(m, random.Random().randrange(1 << 30), n_images=n_images)
    with torch.no_grad():
        want = m.backbone(vl)
        install_layout_forward(m.backbone)
        got = m.backbone(vl)
    for k in want:
        assert torch.equal(got[k], want[k]), k


def test_compiled_layout_forward_one_graph_on_gpu():
    from torch._dynamo.utils import counters

    from fq.bench.policy import compile_model, compile_stats
    m = _model()
    install_layout_forward(m.backbone)
    vl = _vl(m, 3)
    with torch.no_grad():
        want = m.backbone(vl)["backbone_features"].float()
    torch._dynamo.reset()
    counters.clear()
    compile_model(m, [("backbone", "forward_with_layout")], "reduce-overhead")
    try:
        with torch.no_grad():
            for _ in range(3):
                torch.compiler.cudagraph_mark_step_begin()
                got = m.backbone(vl)["backbone_features"].float().clone()
        stats = compile_stats()
        assert stats["graph_breaks"] == 0 and stats["unique_graphs"] == 1, stats
        assert stats["cudagraph_skips"] == 0, stats
        ref = want.abs().max()
        assert (got - want).abs().max() <= 0.05 * ref, float((got - want).abs().max() / ref)
    finally:
        m.backbone.__dict__.pop("forward_with_layout", None)
        torch._dynamo.reset()
