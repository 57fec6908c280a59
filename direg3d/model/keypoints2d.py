"""A 2D keypoint head: the 21 keypoints' crop pixels by integral regression on a 32x32 map.

Direct 3D regression reads where the fingers are through fully connected layers; this head
reads it off the feature maps, which keep the image's layout. A small top-down pathway
(feature-pyramid style) merges the backbone's last three stages (4x4, 8x8, 16x16) at 16x16,
where two 3x3 convolutions work; it is then upsampled onto the first stage's 32x32 map, and a
depthwise 3x3 and a 1x1 convolution give one logit map per keypoint (the expensive
convolutions stay at 16x16). Each map's softmax is a distribution over the 1024 cells (4 x 4
crop pixels each); its mean is the keypoint (soft-argmax, Sun et al., ECCV 2018:
differentiable and finer than the grid) and its spread (the RMS distance from the mean,
pixels) a confidence.

Outputs are in crop pixels (DESIGN.md: ``(u - x0) / s``), (N, 21, 2), the spread (N, 21), and
for the training losses the logits (N, 21, 1024) (cell c = 32 * row + column).
The mean of a distribution over cell centres lies in [2, 126]: keypoints outside the crop are
not learnt (the loss masks them) and come out near its border with a large spread.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

GRID = 32
CELL = 128 // GRID


class Keypoints2DHead(nn.Module):
    """Backbone stage maps [s1 (32x32), s2 (16x16), s3 (8x8), s4 (4x4)] -> (keypoints_2d,
    spread)."""

    def __init__(self, widths: tuple[int, ...], channels: int = 32, keypoints: int = 21) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(w, channels, 1) for w in widths[:4])
        self.smooth = nn.Sequential(
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
        )
        self.fine = nn.Sequential(
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, 1, 1, groups=channels, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
        )
        self.logits = nn.Conv2d(channels, keypoints, 1)
        centres = (torch.arange(GRID, dtype=torch.float32) + 0.5) * CELL
        self.register_buffer("cell_u", centres.repeat(GRID))  # cell c = 32 * row + column
        self.register_buffer("cell_v", centres.repeat_interleave(GRID))
        # (1024, 3): u, v and u^2 + v^2 of each cell, so that the soft-argmax and the spread
        # are one matmul of the cell probabilities (derived, not stored in checkpoints)
        moments = torch.stack([self.cell_u, self.cell_v, self.cell_u**2 + self.cell_v**2], 1)
        self.register_buffer("cell_moments", moments, persistent=False)

    def forward(self, maps: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.lateral[3](maps[3])
        x = F.interpolate(x, scale_factor=2.0, mode="nearest") + self.lateral[2](maps[2])
        x = F.interpolate(x, scale_factor=2.0, mode="nearest") + self.lateral[1](maps[1])
        x = self.smooth(x)
        x = F.interpolate(x, scale_factor=2.0, mode="nearest") + self.lateral[0](maps[0])
        logits = self.logits(self.fine(x)).flatten(2)  # (N, 21, 1024)
        # the moments in fp32 under bf16 autocast (training): bf16 pixel coordinates near 128
        # would be 0.5 px apart
        with torch.autocast(device_type=logits.device.type, enabled=False):
            logits = logits.float()
            m = torch.softmax(logits, dim=-1) @ self.cell_moments  # (N, 21, 3)
            mean = m[..., :2]
            # E|x - mean|^2 = E|x|^2 - |mean|^2 (px^2; float32 leaves ~1e-3 px^2 of rounding)
            var = (m[..., 2] - (mean * mean).sum(-1)).clamp(min=0.0)
            return mean, torch.sqrt(var + 1e-6), logits
