"""The hand verifier's network: a small CNN on an upright 64x64 patch about a candidate box.

Input: (N, 1, 64, 64) uint8 patches (``detector/patches.py``), scaled to [0, 1] inside the graph.
Output: (N, 5) float32 (``contract.VerifierContract``): hand logit, left-hand logit, the hand
box's centre offset x, y (candidate box sides) and log side ratio.

Four strided 3x3 conv-BN-ReLU stages (each two convolutions, the first strided) to 4x4, a
global average, one linear layer. About 7 M multiply-adds a patch at the default widths: the
canvas shows a hand in 8-15 pixels, the patch in 30-40, where its side (the thumb's place
against the palm and the forearm) can be seen.
"""

from __future__ import annotations

import torch
from torch import nn

from direg3d.contract import VerifierContract
from direg3d.detector.network import _cbr

DEFAULT_VERIFIER_WIDTHS = (16, 32, 48, 64)
PATCH_SIZE = VerifierContract().patch_size
NUM_OUTPUTS = VerifierContract().outputs


class HandVerifierNet(nn.Module):
    """``widths``: channels at strides 2, 4, 8 and 16."""

    def __init__(self, widths: tuple[int, int, int, int] = DEFAULT_VERIFIER_WIDTHS) -> None:
        super().__init__()
        if len(widths) != 4 or any(int(w) < 1 for w in widths):
            raise ValueError(f"widths: expected 4 channel counts >= 1, got {widths!r}")
        a, b, c, d = (int(w) for w in widths)
        self.widths = (a, b, c, d)
        self.features = nn.Sequential(
            _cbr(1, a, 2),
            _cbr(a, a),
            _cbr(a, b, 2),
            _cbr(b, b),
            _cbr(b, c, 2),
            _cbr(c, c),
            _cbr(c, d, 2),
            _cbr(d, d),
        )
        self.head = nn.Linear(d, NUM_OUTPUTS)
        with torch.no_grad():
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        x = self.features(patches.float() * (1.0 / 255.0))
        return self.head(x.mean((2, 3)))
