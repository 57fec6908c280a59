"""Grow a trained network into a larger variant without changing what it computes.

Two growths, alone or together:

- **grid**: a backbone that averages its last feature map (``grid`` 1) into the same backbone
  that flattens it (``grid`` g, ``*_s4``). The fusion layer's image columns are spread over the
  g x g cells, each cell getting the averaged column / g^2, so that

      W_new @ flatten(F) = sum_c sum_s W_old[:, c] / g^2 * F[c, s] = W_old @ mean_s(F).

- **width**: a backbone with the same stages and blocks but at least as many channels in each
  layer (``resnet10_w16`` -> ``resnet10_w24``). Each backbone tensor keeps the trained values in
  its leading corner; the weights from a new input channel to a trained output channel are zero,
  and the fusion layer's columns of the new image channels are zero. The trained channels
  therefore compute exactly what they did (batch normalisation is per channel, in training mode
  too), and the new channels, with the fresh network's random weights, reach the output only
  through those zero weights: they start silent, and the gradient reaches them at once (the
  zero weights' gradient is the new channels' activation, which is not zero).

Every other parameter and buffer must have the same name and shape in both networks.
Training then starts from the trained network's outputs.
"""

from __future__ import annotations

import dataclasses

import torch

from direg3d.model.network import Direg3dNet

FUSION_WEIGHT = "fusion.0.weight"


def _widen(old: torch.Tensor, fresh: torch.Tensor, name: str) -> torch.Tensor:
    """``old`` in the leading corner of ``fresh``; the rows of trained outputs (dim 0) are zero
    outside that corner, so new inputs do not reach trained outputs."""
    if old.ndim != fresh.ndim or any(a > b for a, b in zip(old.shape, fresh.shape, strict=True)):
        raise ValueError(
            f"{name}: source shape {tuple(old.shape)} does not fit {tuple(fresh.shape)} "
            "(a grown layer needs at least the trained one's channels)"
        )
    new = fresh.detach().clone()
    if old.ndim >= 2:
        new[: old.shape[0]] = 0
    new[tuple(slice(0, n) for n in old.shape)] = old
    return new


def _grow_fusion(old: torch.Tensor, src: Direg3dNet, dst: Direg3dNet) -> torch.Tensor:
    """The fusion weight (fused, image + meta) with the image columns regridded and widened."""
    gs, gd = src.backbone.grid, dst.backbone.grid
    cs, cells = src.backbone.out_dim, gd * gd
    c_src = cs // (gs * gs)  # trained image channels
    c_dst = dst.backbone.out_dim // cells
    image, meta = old[:, :cs], old[:, cs:]
    if gs != gd:  # grid 1 -> g: spread each averaged column over the cells
        image = image.repeat_interleave(cells, dim=1) / cells
    # channel-major layout: the trained channels' columns come first, new channels' are zero
    new_image = old.new_zeros(old.shape[0], c_dst * cells)
    new_image[:, : c_src * cells] = image
    return torch.cat([new_image, meta], 1)


def grow_network(src: Direg3dNet, dst: Direg3dNet) -> Direg3dNet:
    """Copy ``src``'s weights into ``dst`` (in place), growing the backbone where ``dst`` is
    wider and the fusion input where ``dst`` flattens the last map or is wider.

    Parameters
    ----------
    src : Direg3dNet
        The trained network (backbone with ``grid`` 1, or the same grid as ``dst``).
    dst : Direg3dNet
        A freshly built network whose backbone has the same stages and blocks as ``src``'s,
        each layer at least as wide; its random weights seed the new channels.

    Returns
    -------
    Direg3dNet
        ``dst``, whose outputs now equal ``src``'s on every input (up to float rounding).
    """
    gs, gd = src.backbone.grid, dst.backbone.grid
    if gs not in (1, gd):
        raise ValueError(
            f"src: expected a backbone with grid 1 or {gd} (the destination's), got grid {gs}"
        )
    s_state, d_state = src.state_dict(), dst.state_dict()
    missing = sorted(set(d_state) - set(s_state))
    if missing:
        raise ValueError(f"src: lacks parameters the destination needs: {missing[:5]}")
    new_state = {}
    for name, value in d_state.items():
        old = s_state[name]
        if name == FUSION_WEIGHT and old.shape != value.shape:
            old = _grow_fusion(old, src, dst)
        elif name.startswith("backbone.") and old.shape != value.shape:
            old = _widen(old, value, name)
        if old.shape != value.shape:
            raise ValueError(
                f"{name}: source shape {tuple(old.shape)} does not fit {tuple(value.shape)}"
            )
        new_state[name] = old
    dst.load_state_dict(new_state)
    return dst


def add_keypoints_2d_head(net: Direg3dNet) -> Direg3dNet:
    """A copy of a trained network with a fresh 2D keypoint head (``NetworkConfig.keypoints_2d``);
    every other output is unchanged (the head only reads the backbone's maps)."""
    if net.config.keypoints_2d:
        return net
    from direg3d.handmodel import HandModel

    grown = Direg3dNet(HandModel.default(), dataclasses.replace(net.config, keypoints_2d=True))
    missing, unexpected = grown.load_state_dict(net.state_dict(), strict=False)
    if unexpected or any(not k.startswith("keypoints_2d.") for k in missing):
        raise ValueError(f"network: cannot add a 2D head (missing {missing}, extra {unexpected})")
    return grown
