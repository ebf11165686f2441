"""fq.bench graph_launch on a machine without a GPU: its refusals name what is wrong, and the
chains it captures compute what they claim (the timing itself runs on the device)."""
import pytest
import torch

from fq.bench import graph_launch


def test_refuses_to_run_without_a_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit, match="needs a CUDA GPU"):
        graph_launch.main(["--out", "unused"])


def test_bad_arguments_are_named(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    with pytest.raises(SystemExit, match="--nodes must be integers"):
        graph_launch.main(["--nodes", "256,many"])
    with pytest.raises(SystemExit, match="--kinds: unknown warp"):
        graph_launch.main(["--kinds", "elementwise,warp"])
    with pytest.raises(ValueError, match="unknown kind 'warp'"):
        graph_launch._step("warp", torch.device("cpu"))


@pytest.mark.parametrize("kind", ["elementwise", "cublas_bf16", "cublas_f32_gemv"])
def test_float_chains_are_what_they_say(kind):
    x, step, per = graph_launch._step(kind, torch.device("cpu"))
    assert per == 1
    x0 = x.clone()
    y = step(x)
    if kind == "elementwise":
        torch.testing.assert_close(y, x0 + 1.0, rtol=0, atol=0)
    else:
        assert y.shape == x0.shape and y.dtype == x0.dtype  # chainable: the next link reads it
        assert y.dtype == (torch.bfloat16 if kind == "cublas_bf16" else torch.float32)
        assert not torch.equal(y, x0)
