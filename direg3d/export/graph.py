"""The inference graph that is exported to ONNX (tensors only in and out).

Inputs (dynamic variant): ``crops`` uint8 [N, 1, 128, 128] (N = 1..4), raw ``meta`` float32
[N, 28], ``pairs`` int64 [P, 2] (indices into the crops, P = 0..2) and raw ``stereo`` float32
[P, 12]. Normalisation of the metadata and the stereo extrinsics with the stored training
statistics happens inside the graph. Outputs: per crop ``keypoints`` [N, 21, 3], ``logvar``
[N, 21], ``vertices`` [N, V, 3], ``rotation`` [N, 3, 3], ``pose`` [N, 45], ``shape`` [N, 10],
``wrist`` [N, 3] (``keypoints``: the network's ``keypoints_reported``); per pair the same with
a ``pair_`` prefix, all in the crop's (pair: its first crop's) virtual camera frame, metres. A network with the 2D head also gives per crop
``keypoints_2d`` [N, 21, 2] (crop pixels) and ``keypoints_2d_spread`` [N, 21] (pixels), after
the pair outputs.

The fixed variant takes exactly 4 crops and 2 pairs plus ``crop_valid`` [4] and ``pair_valid``
[2] float masks (an accelerator such as QNN wants static shapes); outputs of invalid slots are
zero.
"""

from __future__ import annotations

import torch
from torch import nn

from direg3d.contract import OUTPUTS
from direg3d.model import Direg3dNet
from direg3d.train.data import Normalizers

# the graph's ``keypoints`` are the network's reported ones (the head / hand-layer blend)
_SOURCE = {"keypoints": "keypoints_reported"}


class InferenceGraph(nn.Module):
    def __init__(
        self, net: Direg3dNet, norm: Normalizers, fixed: bool = False, with_decoder: bool = False
    ) -> None:
        super().__init__()
        self.net = net.eval()
        self.fixed = fixed
        self.with_decoder = with_decoder and net.decoder is not None
        a, b = norm.meta.scale_offset()
        sa, sb = norm.stereo.scale_offset()
        self.register_buffer("meta_scale", torch.as_tensor(a, dtype=torch.float32))
        self.register_buffer("meta_offset", torch.as_tensor(b, dtype=torch.float32))
        self.register_buffer("stereo_scale", torch.as_tensor(sa, dtype=torch.float32))
        self.register_buffer("stereo_offset", torch.as_tensor(sb, dtype=torch.float32))

    def forward(self, crops, meta, pairs, stereo, crop_valid=None, pair_valid=None):
        x = crops.to(torch.float32) * (1.0 / 255.0)
        m = meta * self.meta_scale + self.meta_offset
        feats, kp2d = self.net.forward_image(x, m)
        s = stereo * self.stereo_scale + self.stereo_offset
        pf = self.net.forward_stereo_features(feats, pairs, s)
        # the crops' and the pairs' raw head outputs decoded as one batch: one hand layer in the
        # graph, not two (its many small nodes cost more than its arithmetic)
        raw_mono, raw_pair = self.net.heads(feats), self.net.stereo_heads(pf)
        n = feats.shape[0]
        both = self.net.decode_head({k: torch.cat([v, raw_pair[k]]) for k, v in raw_mono.items()})
        mono = {k: v[:n] for k, v in both.items()}
        pair = {k: v[n:] for k, v in both.items()}
        if self.with_decoder:  # the crops' mesh decoder, about their keypoint wrist
            mono["vertices_decoder"] = (
                self.net.decoder(raw_mono["latent"]) + mono["keypoints"][:, :1]
            )
        outs = [out[_SOURCE.get(k, k)] for out in (mono, pair) for k in OUTPUTS]
        if kp2d is not None:
            outs += list(kp2d[:2])  # keypoints and spread; the logits are for training
        if self.with_decoder:
            outs.append(mono["vertices_decoder"])
        if self.fixed:
            cv = crop_valid
            pv = pair_valid
            outs = [
                o
                * (pv if len(OUTPUTS) <= i < 2 * len(OUTPUTS) else cv).reshape(
                    -1, *([1] * (o.dim() - 1))
                )
                for i, o in enumerate(outs)
            ]
        return tuple(outs)
