"""The real lerobot 0.6.1 policies build offline (tiny and full-size structure), run the
observation -> action path with shared noise, and round-trip through checkpoints.

Everything here runs on CPU with no hub access (HF_HUB_OFFLINE=1); the whole file takes well
under a minute on two cores.
"""
from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import shutil
import time

import pytest
import torch
from torch import nn

from fq.policies import (
    GROOT_TINY,
    PI05_TINY,
    CheckpointLoadError,
    build_groot_n17,
    build_pi05,
    groot_n17_config,
    load_checkpoint,
    make_noise,
    make_observation,
    noise_shape,
    sample_actions,
    save_checkpoint,
)

BUILDERS = {"groot_n17": build_groot_n17, "pi05": build_pi05}


@pytest.fixture(autouse=True)
def _offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import huggingface_hub.constants as hub_constants

    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", True, raising=False)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Tiny models are overhead-bound; on a shared 2-core box two OpenMP threads spin-wait on
    each other (a first GR00T call took ~2 s with 2 threads, 0.06 s with 1)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def models():
    return {family: build("tiny", seed=0) for family, build in BUILDERS.items()}


@pytest.fixture(scope="module")
def saved(models, tmp_path_factory):
    out = {}
    for family, model in models.items():
        path = tmp_path_factory.mktemp(f"ckpt_{family}")
        save_checkpoint(model, path)
        out[family] = path
    return out


def _quantized_linears(model: nn.Module, family: str) -> dict[str, nn.Linear]:
    """The projections the paper quantizes (see docs/model_structure.md)."""
    if family == "groot_n17":
        keep = ("language_model.layers.", "vl_self_attention.", "action_head.model.transformer_blocks.",
                "action_head.model.proj_out_1")
    else:
        keep = ("language_model.layers.", "gemma_expert.model.layers.", "gemma_expert.model.norm.dense")
    return {n: m for n, m in model.named_modules() if isinstance(m, nn.Linear) and any(k in n for k in keep)}


@pytest.mark.parametrize("family", sorted(BUILDERS))
def test_tiny_builds_fast_offline_with_64_multiple_widths(family):
    build = BUILDERS[family]
    build("tiny", seed=1)  # warm lazy imports
    start = time.perf_counter()
    model = build("tiny", seed=0)
    elapsed = time.perf_counter() - start
    assert elapsed < 5.0, f"tiny {family} took {elapsed:.2f}s"
    assert not model.training
    linears = _quantized_linears(model, family)
    assert linears
    for name, lin in linears.items():
        assert lin.in_features % 64 == 0, (name, lin.in_features)
    if family == "groot_n17":
        assert len(model.backbone.model.model.language_model.layers) == GROOT_TINY.select_layer < GROOT_TINY.text_layers
        assert len(model.action_head.vl_self_attention.transformer_blocks) == 2
        dit = model.action_head.model.transformer_blocks
        assert len(dit) == 4
        assert dit[0].attn1.to_k.in_features == GROOT_TINY.text_hidden          # cross-attention reads vl_embeds
        assert dit[1].attn1.to_k.in_features == GROOT_TINY.dit_heads * GROOT_TINY.dit_head_dim
    else:
        vlm = model.model.paligemma_with_expert.paligemma.model.language_model
        expert = model.model.paligemma_with_expert.gemma_expert.model
        assert len(vlm.layers) == len(expert.layers) == PI05_TINY.depth
        assert vlm.layers[0].self_attn.q_proj.in_features == PI05_TINY.width
        assert expert.layers[0].self_attn.o_proj.in_features == PI05_TINY.num_heads * PI05_TINY.head_dim
        dense = expert.layers[0].input_layernorm.dense
        assert dense.weight.abs().sum() > 0, "adaRMS dense must be re-initialised (lerobot zero-inits it)"
    assert sum(p.numel() for p in model.parameters()) < 20_000_000


def test_builds_are_seeded_and_leave_the_global_rng_alone():
    state = torch.random.get_rng_state()
    a, b, c = build_pi05("tiny", seed=3), build_pi05("tiny", seed=3), build_pi05("tiny", seed=4)
    assert torch.equal(torch.random.get_rng_state(), state)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)


@pytest.mark.parametrize("family", sorted(BUILDERS))
def test_actions_shape_and_shared_noise(models, family):
    model = models[family]
    obs = make_observation(model, batch=2, seed=0)
    noise = make_noise(model, batch=2, seed=0)
    assert tuple(noise.shape) == noise_shape(model, 2)
    first = sample_actions(model, obs, noise)
    second = sample_actions(model, obs, noise.clone())
    other = sample_actions(model, obs, make_noise(model, batch=2, seed=1))
    if family == "groot_n17":
        assert first.shape == (2, GROOT_TINY.action_horizon, GROOT_TINY.max_action_dim)
    else:
        assert first.shape == (2, PI05_TINY.chunk_size, PI05_TINY.action_dim)
    assert torch.isfinite(first).all()
    assert torch.equal(first, second), "same observation + same noise must be bit-identical"
    assert (first - other).abs().max() > 1e-3, "different noise must change the actions"
    assert not torch.equal(first[0], first[1]), "the two observations of the batch should differ"
    with pytest.raises(ValueError, match="noise has shape"):
        sample_actions(model, obs, noise[:, :-1])


@pytest.mark.parametrize("family", sorted(BUILDERS))
def test_sample_actions_puts_a_training_model_in_eval_mode_and_does_not_walk_an_eval_one(models, family,
                                                                                        monkeypatch):
    """eval() visits every module (about 4 ms per call for the full pi0.5 on a workstation CPU,
    at the start of each timed call while the GPU waits): done once, not at every call, neither
    by sample_actions nor inside lerobot's call."""
    model = models[family]
    obs, noise = make_observation(model, batch=1, seed=0), make_noise(model, batch=1, seed=0)
    model.train()
    first = sample_actions(model, obs, noise)
    assert not any(m.training for m in model.modules())
    walked = []
    real = nn.Module.train

    def train(self, mode=True):
        walked.append(self)
        return real(self, mode)
    monkeypatch.setattr(nn.Module, "train", train)
    assert torch.equal(sample_actions(model, obs, noise), first)
    # lerobot's PI05Policy.predict_action_chunk calls self.eval() at every call; sample_actions runs
    # its steps without it (_pi05_action_chunk); GR00T's get_action has none
    assert walked == [], len(walked)


def test_pi05_call_without_its_eval_walk_is_lerobots_predict_action_chunk(models):
    """The pi0.5 path of sample_actions (lerobot's predict_action_chunk less its per-call eval())
    against lerobot's own method on fresh observations and noise: bit for bit."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from fq.policies.build import _pi05_action_chunk
    model = models["pi05"]
    model.eval()
    for seed in (3, 4):
        obs, noise = make_observation(model, batch=2, seed=seed), make_noise(model, batch=2, seed=seed)
        want = PI05Policy.predict_action_chunk(model, obs, noise=noise)
        assert torch.equal(_pi05_action_chunk(model, obs, noise=noise), want)
        assert torch.equal(sample_actions(model, obs, noise), want)


def test_groot_noise_injection_is_the_native_path(models):
    """The RTC-prefix injection equals lerobot's own sampling when fed the noise it would draw."""
    model = models["groot_n17"]
    obs = make_observation(model, batch=2, seed=5)
    torch.manual_seed(123)
    native = sample_actions(model, obs, None)
    torch.manual_seed(123)
    drawn = torch.randn(noise_shape(model, 2))
    assert torch.equal(native, sample_actions(model, obs, drawn))


@pytest.mark.parametrize("family", sorted(BUILDERS))
def test_checkpoint_round_trip_gives_identical_actions(models, saved, family):
    model = models[family]
    loaded = load_checkpoint(saved[family], family=family)
    assert type(loaded) is type(model)
    obs = make_observation(model, batch=2, seed=2)
    noise = make_noise(model, batch=2, seed=2)
    assert torch.equal(sample_actions(model, obs, noise), sample_actions(loaded, obs, noise))


def test_lerobot_grootpolicy_checkpoint_loads(models, saved, tmp_path):
    """A LeRobot GrootPolicy folder (config type "groot", base model from base_model_path)."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.groot.configuration_groot import GrootConfig
    from lerobot.policies.groot.modeling_groot import GrootPolicy

    config = GrootConfig(base_model_path=str(saved["groot_n17"]), max_state_dim=GROOT_TINY.max_state_dim,
                         max_action_dim=GROOT_TINY.max_action_dim, chunk_size=GROOT_TINY.action_horizon,
                         n_action_steps=GROOT_TINY.action_horizon, device="cpu", use_bf16=False)
    config.input_features = {"observation.images.cam": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 64, 64))}
    GrootPolicy(config).save_pretrained(tmp_path)
    loaded = load_checkpoint(tmp_path, family="groot")
    model = models["groot_n17"]
    obs, noise = make_observation(model, 1, seed=4), make_noise(model, 1, seed=4)
    assert torch.equal(sample_actions(model, obs, noise), sample_actions(loaded, obs, noise))


def _break(folder, how):
    weights = folder / "model.safetensors"
    if how == "missing":
        weights.unlink()
    elif how == "corrupted":
        weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    elif how == "tensor_dropped":
        from safetensors.torch import load_file, save_file

        tensors = load_file(weights)
        victim = next(k for k in tensors if "down_proj" in k)
        del tensors[victim]
        save_file(tensors, weights, metadata={"format": "pt"})


@pytest.mark.parametrize("how", ["missing", "corrupted", "tensor_dropped"])
@pytest.mark.parametrize("family", sorted(BUILDERS))
def test_broken_checkpoint_raises_clear_error(saved, tmp_path, family, how):
    broken = tmp_path / "broken"
    shutil.copytree(saved[family], broken)
    _break(broken, how)
    with pytest.raises(CheckpointLoadError) as info:
        load_checkpoint(broken, family=family)
    message = str(info.value)
    expected = {"missing": "no model.safetensors", "corrupted": "corrupt", "tensor_dropped": "absent"}[how]
    assert expected in message, message


def test_unreachable_hub_id_raises_clear_error():
    with pytest.raises(CheckpointLoadError, match="cannot fetch checkpoint"):
        load_checkpoint("nvidia/GR00T-N1.7-3B", revision="0" * 40, family="groot_n17")


def test_full_size_configs_and_structure_on_meta():
    config = groot_n17_config("full")
    assert config.model_name == "nvidia/Cosmos-Reason2-2B" and config.select_layer == 16
    groot = build_groot_n17("full", device="meta")
    text = groot.backbone.model.config.text_config
    assert (text.hidden_size, text.num_hidden_layers, text.intermediate_size) == (2048, 28, 6144)
    assert len(groot.backbone.model.model.language_model.layers) == 16
    assert len(groot.action_head.model.transformer_blocks) == 32
    assert len(groot.action_head.vl_self_attention.transformer_blocks) == 4
    block0 = groot.action_head.model.transformer_blocks[0]
    assert (block0.attn1.to_k.in_features, block0.attn1.to_q.in_features, block0.ff.net[2].in_features) == (
        2048, 1536, 6144)
    assert 3.0e9 < sum(p.numel() for p in groot.parameters()) < 3.3e9

    pi05 = build_pi05("full", device="meta")
    vlm = pi05.model.paligemma_with_expert.paligemma.model.language_model
    expert = pi05.model.paligemma_with_expert.gemma_expert.model
    assert (len(vlm.layers), vlm.layers[0].mlp.down_proj.in_features) == (18, 16384)
    assert (expert.layers[0].self_attn.q_proj.in_features, expert.layers[0].self_attn.o_proj.in_features) == (
        1024, 2048)
    for module in list(_quantized_linears(groot, "groot_n17").values()) + list(
            _quantized_linears(pi05, "pi05").values()):
        assert module.in_features % 64 == 0


def test_realign_copies_only_misaligned_tensors_and_keeps_ties():
    """Memory-mapped weights sit at 8-byte offsets; the loader moves them to aligned memory."""
    from fq.policies.build import _realign_tensors

    g = torch.Generator().manual_seed(11)
    flat = torch.randn(6 * 5 + 3, generator=g)
    emb, head = nn.Embedding(6, 5), nn.Linear(5, 6, bias=False)
    emb.weight = nn.Parameter(flat[3:].view(6, 5))  # 12 bytes past an aligned start
    head.weight = emb.weight                         # tied
    model = nn.Sequential(emb, head)
    model.register_buffer("offs", flat[1:4])
    model.register_buffer("ok", torch.arange(4.0))
    before = emb.weight.detach().clone(), model.offs.clone(), model.ok.data_ptr()
    assert emb.weight.data_ptr() % 64 != 0
    assert _realign_tensors(model) == 2
    assert emb.weight.data_ptr() % 64 == 0 and model.offs.data_ptr() % 64 == 0
    assert head.weight is emb.weight and model.ok.data_ptr() == before[2]
    assert torch.equal(emb.weight, before[0]) and torch.equal(model.offs, before[1])
