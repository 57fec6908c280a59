"""Residual CNN backbones on the 128x128 grayscale crop, registered by name.

A cheap stem (3x3 stride-2 convolutions instead of a 7x7 on one channel, which int8 runs badly
on CPUs without VNNI) then four stages of basic residual blocks; global average pooling gives
the image feature. ``resnet10_w16`` is 16-32-64-128 channels with one block per stage.

``*_s4`` variants keep where things are: instead of averaging the last 4x4 map they flatten it
(``grid=4``, feature = channels x 16, channel-major), so the fusion layer sees which part of the
crop each feature comes from. Direct regression from an averaged feature has to encode the
fingers' positions in the channels alone. A trained ``grid=1`` network grows into its ``grid=4``
twin without changing its outputs (``direg3d.model.transfer``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

BACKBONES: dict[str, Callable[[], nn.Module]] = {}


def register(name: str):
    def deco(fn):
        BACKBONES[name] = fn
        return fn

    return deco


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.down is None else self.down(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """Input (N, 1, 128, 128) float in [0, 1]; output (N, widths[-1] x grid^2).

    ``grid`` 1 averages the last (4x4) feature map; ``grid`` 4 flattens it (channel-major:
    feature c * 16 + 4 * row + column).
    """

    INPUT = 128
    STRIDE = 32  # two stride-2 stem convolutions and three stride-2 stages

    def __init__(
        self, widths: tuple[int, ...], depths: tuple[int, ...], stem: int, grid: int = 1
    ) -> None:
        super().__init__()
        final = self.INPUT // self.STRIDE
        if grid not in (1, final):
            raise ValueError(f"grid: expected 1 or {final}, got {grid}")
        self.stem = nn.Sequential(
            nn.Conv2d(1, stem, 3, 2, 1, bias=False),
            nn.BatchNorm2d(stem),
            nn.ReLU(inplace=True),
            nn.Conv2d(stem, widths[0], 3, 2, 1, bias=False),
            nn.BatchNorm2d(widths[0]),
            nn.ReLU(inplace=True),
        )  # 128 -> 32
        stages = []
        cin = widths[0]
        for i, (w, d) in enumerate(zip(widths, depths, strict=True)):
            blocks = [BasicBlock(cin, w, 1 if i == 0 else 2)]
            blocks += [BasicBlock(w, w, 1) for _ in range(d - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = w
        self.stages = nn.Sequential(*stages)  # 32 -> 4
        self.grid = grid
        self.pool = nn.AdaptiveAvgPool2d(1) if grid == 1 else nn.Identity()
        self.widths = tuple(widths)
        self.out_dim = widths[-1] * grid * grid

    def forward_maps(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The four stages' feature maps: (N, widths[i], 32 / 2^i, 32 / 2^i)."""
        maps = []
        x = self.stem(x)
        for stage in self.stages:
            x = stage(x)
            maps.append(x)
        return maps

    def forward(
        self, x: torch.Tensor, return_maps: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor]]:
        """The image feature (N, out_dim); with ``return_maps`` also :meth:`forward_maps`'s
        output, from the same pass."""
        maps = self.forward_maps(x)
        feature = self.pool(maps[-1]).flatten(1)
        return (feature, maps) if return_maps else feature


@register("resnet10_w16")
def resnet10_w16() -> ResNet:
    return ResNet((16, 32, 64, 128), (1, 1, 1, 1), stem=8)


@register("resnet10_w16_s4")
def resnet10_w16_s4() -> ResNet:
    """resnet10_w16 with the last 4x4 map flattened (2048-D feature) instead of averaged."""
    return ResNet((16, 32, 64, 128), (1, 1, 1, 1), stem=8, grid=4)


@register("resnet10_w24")
def resnet10_w24() -> ResNet:
    return ResNet((24, 48, 96, 192), (1, 1, 1, 1), stem=12)


@register("resnet10_w24_s4")
def resnet10_w24_s4() -> ResNet:
    """resnet10_w24 with the last 4x4 map flattened (3072-D feature); a trained
    ``resnet10_w16_s4`` grows into it (``direg3d.model.transfer``)."""
    return ResNet((24, 48, 96, 192), (1, 1, 1, 1), stem=12, grid=4)


@register("resnet10_w32")
def resnet10_w32() -> ResNet:
    return ResNet((32, 64, 128, 256), (1, 1, 1, 1), stem=16)


@register("resnet6_w8")
def resnet6_w8() -> ResNet:
    """A tiny variant for tests."""
    return ResNet((8, 16, 16, 32), (1, 1, 1, 1), stem=4)


@register("resnet6_w8_s4")
def resnet6_w8_s4() -> ResNet:
    """The tiny test variant with the last 4x4 map flattened."""
    return ResNet((8, 16, 16, 32), (1, 1, 1, 1), stem=4, grid=4)


def create_backbone(name: str) -> ResNet:
    if name not in BACKBONES:
        raise ValueError(f"backbone: expected one of {sorted(BACKBONES)}, got {name!r}")
    return BACKBONES[name]()
