"""The hand verifier's network: a small CNN on an upright 64x64 patch about a candidate box.

Input: (N, 1, 64, 64) uint8 patches (``detector/patches.py``), scaled to [0, 1] inside the graph.
Output: (N, 5) float32 (``contract.VerifierContract``): hand logit, left-hand logit, the hand
box's centre offset x, y (candidate box sides) and log side ratio.

Four strided 3x3 conv-BN-ReLU stages (each two convolutions, the first strided) to 4x4, then
a head (``head``):

* ``"mean"``: a global average and one linear layer;
* ``"flat"``: the 4x4 map flattened, a hidden layer of ``FLAT_HIDDEN`` and a linear layer, so
  that where a feature lies in the patch (the forearm below or beside the hand, the thumb on
  one side of the palm; the hand's offset from the candidate's centre) reaches the outputs.

About 12 M multiply-adds a patch at the default widths: the canvas shows a hand in 8-15
pixels, the patch in 30-40, where its side (the thumb's place against the palm and the
forearm) can be seen.
"""

from __future__ import annotations

import torch
from torch import nn

from direg3d.contract import VerifierContract
from direg3d.detector.network import _cbr

DEFAULT_VERIFIER_WIDTHS = (16, 32, 64, 96)
VERIFIER_HEADS = ("mean", "flat")
DEFAULT_VERIFIER_HEAD = "flat"
FLAT_HIDDEN = 128
PATCH_SIZE = VerifierContract().patch_size
NUM_OUTPUTS = VerifierContract().outputs


class HandVerifierNet(nn.Module):
    """``widths``: channels at strides 2, 4, 8 and 16; ``head``: one of ``VERIFIER_HEADS``
    (module docstring)."""

    def __init__(
        self,
        widths: tuple[int, int, int, int] = DEFAULT_VERIFIER_WIDTHS,
        head: str = DEFAULT_VERIFIER_HEAD,
    ) -> None:
        super().__init__()
        if len(widths) != 4 or any(int(w) < 1 for w in widths):
            raise ValueError(f"widths: expected 4 channel counts >= 1, got {widths!r}")
        if head not in VERIFIER_HEADS:
            raise ValueError(f"head: expected one of {VERIFIER_HEADS}, got {head!r}")
        a, b, c, d = (int(w) for w in widths)
        self.widths = (a, b, c, d)
        self.head_kind = head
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
        last = nn.Linear(d if head == "mean" else FLAT_HIDDEN, NUM_OUTPUTS)
        if head == "mean":
            self.head = last
        else:
            cells = (PATCH_SIZE // 16) ** 2
            self.head = nn.Sequential(
                nn.Flatten(), nn.Linear(d * cells, FLAT_HIDDEN), nn.ReLU(inplace=True), last
            )
        with torch.no_grad():
            last.weight.mul_(0.1)
            last.bias.zero_()

    def arch(self) -> dict:
        """What a checkpoint stores to build this network again."""
        return {"widths": list(self.widths), "head": self.head_kind}

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        x = self.features(patches.float() * (1.0 / 255.0))
        return self.head(x.mean((2, 3)) if self.head_kind == "mean" else x)
