"""The hand detector's network: a tiny centre-heatmap CNN on the upright 160x160 canvas.

Input: (N, 1, S, S) uint8 canvases (``detector/frames.py``), scaled to [0, 1] inside the graph.
Output: (N, 5, S / 8, S / 8) float32 maps at stride 8:

* channels 0, 1: logits of "a right / left hand's centre is in this cell" (one heatmap per side:
  a user has one hand of each, so each side's best peak is its detection, and two overlapping
  hands of different sides never compete for one peak);
* channels 2, 3: the centre's offset from the cell's centre, in cells (x, y);
* channel 4: log(box side / ``SIZE_UNIT_PX``), the square box in canvas pixels.

Backbone: strided 3x3 conv-BN-ReLU stages to stride 32, the stride-16 and stride-32 features
brought up to stride 8 and merged there (a small FPN), one 3x3 conv, 1x1 heads. About 24 M
multiply-adds per canvas at the default widths.
"""

from __future__ import annotations

import torch
from torch import nn

from direg3d.contract import DetectorContract

_C = DetectorContract()
STRIDE = _C.stride
NUM_MAP_CHANNELS = _C.map_channels
#: the heatmap logits' initial bias: sigmoid(-4.6) = 0.01, the prior of a centre in a cell
HEAT_PRIOR_BIAS = -4.6


def _cbr(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class HandDetectorNet(nn.Module):
    """``widths``: channels at strides 2, 4, 8 and 16 (stride 32 keeps the last)."""

    def __init__(self, widths: tuple[int, int, int, int] = (8, 16, 32, 64)) -> None:
        super().__init__()
        a, b, c, d = widths
        self.widths = tuple(widths)
        self.stem = _cbr(1, a, 2)
        self.stage4 = nn.Sequential(_cbr(a, b, 2), _cbr(b, b))
        self.stage8 = nn.Sequential(_cbr(b, c, 2), _cbr(c, c))
        self.stage16 = nn.Sequential(_cbr(c, d, 2), _cbr(d, d))
        self.stage32 = nn.Sequential(_cbr(d, d, 2), _cbr(d, d))
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.merge = _cbr(c + d, c, 1, 1)
        self.neck = _cbr(c, c)
        self.head = nn.Conv2d(c, NUM_MAP_CHANNELS, 1)
        with torch.no_grad():
            self.head.bias.zero_()
            self.head.bias[:2] = HEAT_PRIOR_BIAS

    def forward(self, canvas: torch.Tensor) -> torch.Tensor:
        x = canvas.float() * (1.0 / 255.0)
        x8 = self.stage8(self.stage4(self.stem(x)))
        x16 = self.stage16(x8)
        x16 = x16 + self.up(self.stage32(x16))
        f = self.merge(torch.cat([x8, self.up(x16)], 1))
        return self.head(self.neck(f))
