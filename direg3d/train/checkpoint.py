"""Checkpoints: network weights, its config, the metadata normalisers and the training state."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from direg3d.handmodel import HandModel
from direg3d.handmodel.builtin import RETIRED_TEMPLATES
from direg3d.model import Direg3dNet, NetworkConfig
from direg3d.train.data import Normalizers

CHECKPOINT_VERSION = 1


def save_checkpoint(path: Path, net: Direg3dNet, norm: Normalizers, extra: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "version": CHECKPOINT_VERSION,
            "network": asdict(net.config),
            "template_id": net.layer.template_id,
            "state_dict": net.state_dict(),
            "normalizers": _plain(norm.to_dict()),
            **_plain(extra),
        },
        tmp,
    )
    tmp.replace(path)


def _plain(value):
    """``value`` with NumPy scalars and arrays as Python numbers and lists (tensors kept), so
    that the checkpoint reads back with ``weights_only=True``."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    return value


def read_checkpoint(path: Path) -> dict:
    """The checkpoint's dict, read with ``weights_only=True``: a ``.pt`` file is a pickle, and a
    pickle may carry code; tensors, numbers, strings and containers are all ours has."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint: no such file {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a truncated, foreign or unsafe file
        raise ValueError(
            f"checkpoint {path}: cannot read it as a direg3d checkpoint (loaded with "
            f"weights_only=True; {type(exc).__name__}: {str(exc).splitlines()[0]})"
        ) from None
    if not isinstance(ck, dict) or ck.get("version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"checkpoint {path}: not a direg3d checkpoint (version {CHECKPOINT_VERSION})"
        )
    return ck


#: state-dict keys that belong to the hand (its template and pose prior), not the learnt network
_HAND_CONSTANTS = ("pose_mean", "layer.")


def load_checkpoint(
    path: Path, hand_model: HandModel | None = None, weights_only_init: bool = False
) -> tuple[Direg3dNet, Normalizers, dict]:
    """The network, its normalisers and the checkpoint's dict.

    A checkpoint made on another hand template than ``hand_model`` (default: the built-in
    hand) is refused: its hand layer and pose prior belong to that hand. With
    ``weights_only_init`` (``direg3d-train --init``, fine-tuning) its learnt weights are taken
    anyway and the hand's constants (template, pose prior) come from ``hand_model``.
    """
    ck = read_checkpoint(path)
    model = hand_model or HandModel.default()
    made_on = ck.get("template_id", "")
    state = ck["state_dict"]
    if made_on != model.template_id:
        if not weights_only_init:
            raise ValueError(
                f"checkpoint {path}: made on hand template {made_on!r}, but this hand is "
                f"{model.template_id!r} ({RETIRED_TEMPLATES.get(made_on, 'another hand')}); its "
                "outputs would be wrong: retrain, or fine-tune from it (direg3d-train --init)"
            )
        state = {k: v for k, v in state.items() if not k.startswith(_HAND_CONSTANTS)}
    net = Direg3dNet(model, NetworkConfig(**ck["network"]))
    missing, unexpected = net.load_state_dict(state, strict=made_on == model.template_id)
    if unexpected or any(not k.startswith(_HAND_CONSTANTS) for k in missing):
        raise ValueError(f"checkpoint {path}: weights do not fit the network ({unexpected[:3]})")
    net.eval()
    return net, Normalizers.from_dict(ck["normalizers"]), ck


class TorchPredictor:
    """The eval ``Predictor`` protocol over a torch network (eager)."""

    def __init__(self, net: Direg3dNet, norm: Normalizers, zero_metadata: bool = False) -> None:
        self.net, self.norm, self.zero = net.eval(), norm, zero_metadata
        self.network = asdict(net.config)  # recorded in eval reports

    @classmethod
    def load(cls, path: Path, zero_metadata: bool = False) -> TorchPredictor:
        net, norm, ck = load_checkpoint(path)
        return cls(net, norm, zero_metadata or bool(ck.get("config", {}).get("no_metadata", False)))

    @torch.no_grad()
    def __call__(self, crops, meta_raw, pairs, stereo_raw):
        dev = next(self.net.parameters()).device  # inputs go where the network is (a GPU too)
        meta = torch.as_tensor(self.norm.meta(meta_raw), dtype=torch.float32, device=dev)
        if self.zero:
            meta = torch.zeros_like(meta)
        stereo = (
            torch.as_tensor(self.norm.stereo(stereo_raw), dtype=torch.float32, device=dev)
            if len(pairs)
            else torch.zeros(0, 12, device=dev)
        )
        x = torch.as_tensor(np.asarray(crops), device=dev).float() / 255.0
        pairs_t = torch.as_tensor(pairs, dtype=torch.long, device=dev).reshape(-1, 2)
        mono, pair = self.net(x, meta, pairs_t, stereo)

        def pair_np(key: str, shape: tuple[int, ...]) -> np.ndarray:
            return pair[key].cpu().numpy() if pair is not None else np.zeros((0, *shape))

        pk = pair_np("keypoints_reported", (21, 3))
        extras = {
            "logvar": mono["logvar"].cpu().numpy(),
            "pair_logvar": pair_np("logvar", (21,)),
            # both 3D predictions unblended (benchmarks/ray_fusion_scale.py chooses the blend)
            "keypoints_head": mono["keypoints"].cpu().numpy(),
            "keypoints_param": mono["keypoints_param"].cpu().numpy(),
            "pair_keypoints_head": pair_np("keypoints", (21, 3)),
            "pair_keypoints_param": pair_np("keypoints_param", (21, 3)),
        }
        if "keypoints_2d" in mono:
            extras["keypoints_2d"] = mono["keypoints_2d"].cpu().numpy()
            extras["keypoints_2d_spread"] = mono["keypoints_2d_spread"].cpu().numpy()
        return mono["keypoints_reported"].cpu().numpy(), pk, extras


def slim_checkpoint(
    src: Path, dst: Path, note: dict | None = None, network: dict | None = None
) -> Path:
    """Copy of a checkpoint without the optimizer state (for shipping), with extra notes.

    ``network``: :class:`NetworkConfig` fields to change that need no retraining (inference
    settings such as ``keypoints_param_weight``); an unknown field is an error.
    """
    ck = read_checkpoint(Path(src))
    ck.pop("optimizer", None)
    ck.update(note or {})
    if network:
        fields = set(NetworkConfig.__dataclass_fields__)
        if not set(network) <= fields:
            raise ValueError(
                f"network: expected NetworkConfig fields, got unknown {sorted(set(network) - fields)}"
            )
        ck["network"] = {**ck["network"], **network}
        NetworkConfig(**ck["network"])  # validates the values
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ck, dst)
    return dst
