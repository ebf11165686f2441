"""Reuse a module's output while it is called again with the very same input tensor.

A denoising loop calls the policy's cross-attention key/value projections on the observation's
fixed context (GR00T's ``vl_embeds``) once per step; an inference engine computes them once per
observation. Eagerly, :func:`memoize_same_input` gives a module that behaviour: its output is kept
with the input tensor (the object itself and its version counter, so a recycled address or an
in-place update never matches) and returned while that same tensor comes back. Inside
``torch.compile`` the memo is bypassed (graphs are functional) and the identical calls are merged by
:mod:`fq.compile_passes` instead, so eager and compiled arms skip the same work.
"""
from __future__ import annotations

import torch
from torch import nn


def memoize_same_input(module: nn.Module) -> nn.Module:
    """Patch ``module.forward`` (one tensor argument) in place; idempotent; returns the module."""
    if getattr(module, "_fq_memo", False):
        return module
    from .compile_passes import install
    install()  # compiled graphs: the identical calls are merged there instead
    inner = module.forward
    state: dict = {"last": None}

    def forward(x: torch.Tensor) -> torch.Tensor:
        if torch.compiler.is_compiling():
            return inner(x)
        last = state["last"]
        if last is not None and last[0] is x and last[1] == x._version:
            return last[2]
        y = inner(x)
        state["last"] = (x, x._version, y)
        return y

    module.forward = forward
    module._fq_memo = True
    module._fq_memo_state = state
    return module
