"""Multiply-accumulate counts and parameter counts of a network (for sizing the backbone).

MACs are counted by forward hooks on ``Conv2d`` (output elements x input channels per group x
kernel area) and ``Linear`` (batch rows x in x out) layers, for the inputs actually passed;
element-wise ops, pooling, BatchNorm and the hand layer's skinning are not counted.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn


def count_macs(
    module: nn.Module, *inputs: torch.Tensor, call: Callable | None = None, **kwargs
) -> int:
    """MACs of one call of ``module`` (or of ``call``, e.g. one of its methods, with hooks on
    ``module``'s layers) on ``inputs``, all rows of the batch together."""
    total = 0

    def conv_hook(m: nn.Conv2d, _inp, out: torch.Tensor) -> None:
        nonlocal total
        k = m.kernel_size[0] * m.kernel_size[1] * (m.in_channels // m.groups)
        total += out.numel() * k

    def linear_hook(m: nn.Linear, inp, _out) -> None:
        nonlocal total
        total += inp[0].numel() // m.in_features * m.in_features * m.out_features

    handles = []
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            handles.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.Linear):
            handles.append(m.register_forward_hook(linear_hook))
    try:
        with torch.no_grad():
            (call or module)(*inputs, **kwargs)
    finally:
        for h in handles:
            h.remove()
    return total


def count_parameters(module: nn.Module) -> int:
    """Trainable parameters (buffers such as the hand template or spiral indices excluded)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
