"""The hand detector's network: a small centre-heatmap CNN on the upright canvas (160x160 by
default, any multiple of 32).

Input: (N, 1, S, S) uint8 canvases (``detector/frames.py``), scaled to [0, 1] inside the graph.
Output: (N, 5, S / 4, S / 4) float32 maps at stride 4:

* channel 0: logit of "a hand's centre is in this cell", whichever its side (so a hand whose
  side is in doubt still scores as a hand: its score is not split between two heatmaps);
* channel 1: logit of "the hand centred here is a left hand" (read at the peak);
* channels 2, 3: the centre's offset from the cell's centre, in cells (x, y);
* channel 4: log(box side / ``SIZE_UNIT_PX``), the square box in canvas pixels.

Backbone: strided 3x3 conv-BN-ReLU stages to stride 32; the stride-32 features are added to the
stride-16 ones, those merged with stride 8's, and those with stride 4's (a small FPN), then one
3x3 conv and 1x1 heads at stride 4, where a 10-pixel hand spans more than two cells. About 57 M
multiply-adds per canvas at the default widths.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from direg3d.contract import DetectorContract, check_canvas_size

_C = DetectorContract()
STRIDE = _C.stride
NUM_MAP_CHANNELS = _C.map_channels
#: the heatmap logit's initial bias: sigmoid(-4.6) = 0.01, the prior of a centre in a cell
HEAT_PRIOR_BIAS = -4.6
DEFAULT_WIDTHS = (12, 24, 48, 96, 32)


def _cbr(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class HandDetectorNet(nn.Module):
    """``widths``: channels at strides 2, 4, 8 and 16 (stride 32 keeps the last), and of the
    stride-4 head. ``canvas_size``: the canvas side it is trained and exported for (the
    convolutions take any multiple of 32; the export fixes it)."""

    def __init__(
        self,
        widths: tuple[int, int, int, int, int] = DEFAULT_WIDTHS,
        canvas_size: int = _C.canvas_size,
    ) -> None:
        super().__init__()
        if len(widths) != 5 or any(int(w) < 1 for w in widths):
            raise ValueError(f"widths: expected 5 channel counts >= 1, got {widths!r}")
        self.canvas_size = check_canvas_size(canvas_size)
        a, b, c, d, e = (int(w) for w in widths)
        self.widths = (a, b, c, d, e)
        self.stem = _cbr(1, a, 2)
        self.stage4 = nn.Sequential(_cbr(a, b, 2), _cbr(b, b))
        self.stage8 = nn.Sequential(_cbr(b, c, 2), _cbr(c, c))
        self.stage16 = nn.Sequential(_cbr(c, d, 2), _cbr(d, d))
        self.stage32 = nn.Sequential(_cbr(d, d, 2), _cbr(d, d))
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.merge8 = _cbr(c + d, c, 1, 1)
        self.merge4 = _cbr(b + c, e, 1, 1)
        self.neck = _cbr(e, e)
        self.head = nn.Conv2d(e, NUM_MAP_CHANNELS, 1)
        with torch.no_grad():
            self.head.bias.zero_()
            self.head.bias[0] = HEAT_PRIOR_BIAS

    def arch(self) -> dict:
        """What a checkpoint stores to build this network again."""
        return {"widths": list(self.widths), "canvas_size": self.canvas_size}

    def forward(self, canvas: torch.Tensor) -> torch.Tensor:
        x = canvas.float() * (1.0 / 255.0)
        x4 = self.stage4(self.stem(x))
        x8 = self.stage8(x4)
        x16 = self.stage16(x8)
        x16 = x16 + self.up(self.stage32(x16))
        f8 = self._merge(self.merge8, x8, x16, self.widths[2])
        f4 = self._merge(self.merge4, x4, f8, self.widths[1])
        return self.head(self.neck(f4))

    def _merge(self, block: nn.Sequential, fine: torch.Tensor, coarse: torch.Tensor, c: int):
        """``block`` (1x1 conv, BN, ReLU) on ``cat([fine, up(coarse)])``, computed as
        ``conv_a(fine) + up(conv_b(coarse))``: a 1x1 convolution commutes with nearest
        upsampling, so the coarse half is convolved at a quarter of the pixels and the
        upsampled tensor has the block's channels, not the coarse input's (the exported graph
        upsamples fewer channels and concatenates nothing). Out of training the BN is folded
        into both halves, so the export has two convolutions, one resize and one add. ``c``:
        the fine input's channels (a constant, so the export slices the weights once)."""
        conv, bn, relu = block
        w = conv.weight
        if self.training:
            y = F.conv2d(fine, w[:, :c]) + self.up(F.conv2d(coarse, w[:, c:]))
            return relu(bn(y))
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        w = w * scale[:, None, None, None]
        bias = bn.bias - bn.running_mean * scale
        return relu(F.conv2d(fine, w[:, :c], bias) + self.up(F.conv2d(coarse, w[:, c:])))
