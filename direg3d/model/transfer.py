"""Grow a trained network into a variant without changing what it computes.

The one growth supported: a backbone that averages its last feature map (``grid`` 1) into the
same backbone that flattens it (``grid`` g, ``*_s4``). Every parameter and buffer of the same
name and shape is copied; the fusion layer's image columns are spread over the g x g cells,
each cell getting the averaged column / g^2, so that

    W_new @ flatten(F) = sum_c sum_s W_old[:, c] / g^2 * F[c, s] = W_old @ mean_s(F).

Training then starts from the trained network's outputs and can learn to use where the
features are.
"""

from __future__ import annotations

import torch

from direg3d.model.network import Direg3dNet

FUSION_WEIGHT = "fusion.0.weight"


def grow_network(src: Direg3dNet, dst: Direg3dNet) -> Direg3dNet:
    """Copy ``src``'s weights into ``dst`` (in place), expanding the fusion input if needed.

    Parameters
    ----------
    src : Direg3dNet
        The trained network (backbone with ``grid`` 1, or the same variant as ``dst``).
    dst : Direg3dNet
        A freshly built network whose backbone has the same stage widths and depths.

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
            c, cells = src.backbone.out_dim, gd * gd
            old = torch.cat([old[:, :c].repeat_interleave(cells, dim=1) / cells, old[:, c:]], 1)
        if old.shape != value.shape:
            raise ValueError(
                f"{name}: source shape {tuple(old.shape)} does not fit {tuple(value.shape)}"
            )
        new_state[name] = old
    dst.load_state_dict(new_state)
    return dst
