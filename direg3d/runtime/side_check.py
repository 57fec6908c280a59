"""The hand model's word on a candidate's side: its crop run as a right hand and as a left hand.

The detector and its verifier tell left from right on a small patch; on the held-out frames
they get about one matched hand in eight wrong (``docs/experiments.md``). The hand model has
learnt far more about hands, but only right ones: a left hand reaches it mirrored. Fed a hand
of the wrong side, it sees the mirror image of a hand it has never seen, and its outputs
disagree with themselves: the 3D head's keypoints leave the 2D head's rays, the 2D heatmaps
spread out, the variance head is less sure. :func:`side_features` reads five such figures off
one crop; :class:`HandSideCheck` runs each candidate's crop both ways in one ``session.run``
and adds ``SideCheckWeights`` (a logistic combination fitted on held-out frames,
``tools/fit_side_check.py``) of the differences to the candidate's side logit, before
the views are fused and each camera's sides assigned (``detector/stereo.py``).

It needs a model with the 2D head (``keypoints_2d`` outputs). NumPy and onnxruntime only.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from direg3d.detector.decode import Candidates, box_iou, logit, sigmoid
from direg3d.geometry.ray_fusion import crop_rays
from direg3d.geometry.views import camera_params, prepare_views, warp_crops

#: what :func:`side_features` returns, per crop
SIDE_FEATURES = (
    "logvar_mean",  # the variance head's mean log variance
    "log_spread_mean",  # log of the 2D heatmaps' mean spread (px)
    "log_ray_residual",  # log RMS of (3D keypoint direction - 2D keypoint ray)
    "log_ray_residual_centred",  # the same with its mean over keypoints taken out
    "log_spread_median",  # log of the 2D heatmaps' median spread (px)
)
#: 2D keypoints this close to the crop border (px) are left out of the ray residuals
BORDER_PX = 4.0
LOGIT_CLIP = 20.0


def side_features(out: dict[str, np.ndarray], metadata: np.ndarray) -> np.ndarray:
    """(N, 5) float64 :data:`SIDE_FEATURES` of N crops from the model's outputs.

    Parameters
    ----------
    out : dict
        ``keypoints`` (N, 21, 3) metres, virtual camera frame; ``logvar`` (N, 21);
        ``keypoints_2d`` (N, 21, 2) crop pixels; ``keypoints_2d_spread`` (N, 21) px.
    metadata : np.ndarray, (N, 28)
        The crops' raw metadata (their virtual cameras, for the rays).
    """
    kp = np.asarray(out["keypoints"], np.float64)
    k2 = np.asarray(out["keypoints_2d"], np.float64)
    spread = np.maximum(np.asarray(out["keypoints_2d_spread"], np.float64), 1e-3)
    rays = crop_rays(k2, np.asarray(metadata, np.float64))
    dirs = kp / np.maximum(np.linalg.norm(kp, axis=-1, keepdims=True), 1e-9)
    diff = dirs - rays  # (N, 21, 3), radians for small angles
    inside = ((k2 > BORDER_PX) & (k2 < 128 - BORDER_PX)).all(-1) & np.isfinite(diff).all(-1)
    few = inside.sum(1) < 3
    inside[few] = np.isfinite(diff[few]).all(-1)
    w = inside / np.maximum(inside.sum(1, keepdims=True), 1)
    diff = np.where(inside[..., None], diff, 0.0)
    raw = np.sqrt(((diff**2).sum(-1) * w).sum(1))
    centred = diff - (diff * w[..., None]).sum(1, keepdims=True)
    cen = np.sqrt(((centred**2).sum(-1) * w).sum(1))
    return np.stack(
        [
            np.asarray(out["logvar"], np.float64).mean(1),
            np.log(spread.mean(1)),
            np.log(np.maximum(raw, 1e-6)),
            np.log(np.maximum(cen, 1e-6)),
            np.log(np.median(spread, axis=1)),
        ],
        axis=1,
    )


@dataclass(frozen=True)
class SideCheckWeights:
    """The logistic combination: left logit = ``prior`` x the candidate's own side logit +
    ``features`` . (its :data:`SIDE_FEATURES` as a right hand - as a left hand) + ``bias``.
    ``models``: sha256 of the model files it was fitted for; ``fitted_on``: the data and its
    figures, in words."""

    prior: float
    features: tuple[float, ...]
    bias: float
    models: tuple[str, ...] = ()
    fitted_on: str = ""

    def __post_init__(self) -> None:
        if len(self.features) != len(SIDE_FEATURES):
            raise ValueError(
                f"features: expected {len(SIDE_FEATURES)} weights ({', '.join(SIDE_FEATURES)}), "
                f"got {len(self.features)}"
            )
        if not all(np.isfinite([self.prior, self.bias, *self.features])):
            raise ValueError("prior, features, bias: expected finite numbers")

    @classmethod
    def load(cls, path: str | Path) -> SideCheckWeights:
        """Read a weights file (:meth:`save`); a missing or foreign one raises ``ValueError``."""
        try:
            d = json.loads(Path(path).read_text())
            return cls(
                float(d["prior"]),
                tuple(float(x) for x in d["features"]),
                float(d["bias"]),
                tuple(d.get("models", ())),
                str(d.get("fitted_on", "")),
            )
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"side check weights {path}: not readable ({exc})") from None

    def save(self, path: str | Path) -> None:
        d = asdict(self)
        d["feature_names"] = list(SIDE_FEATURES)
        Path(path).write_text(json.dumps(d, indent=1) + "\n")


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclass(frozen=True)
class SideCheckOptions:
    """floor: the least candidate score that is checked (the shipped verifier's threshold: a
    weaker candidate that cross-view confirmation lifts gets its partner's evidence, the two
    views' side logits being summed; on the held-out set a floor of 0.25 checked 1.26x the
    candidates for the same side accuracy); max_per_view: the most candidates of a view
    checked (best first); known_iou: a candidate whose box overlaps a ``known`` box (a tracked
    hand's) at least this much is not checked."""

    floor: float = 0.6
    max_per_view: int = 2
    known_iou: float = 0.3

    def __post_init__(self) -> None:
        if not 0 < self.floor < 1:
            raise ValueError(f"floor: expected in (0, 1), got {self.floor!r}")
        m = self.max_per_view
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"max_per_view: expected a whole number >= 1, got {m!r}")
        if not 0 < self.known_iou <= 1:
            raise ValueError(f"known_iou: expected in (0, 1], got {self.known_iou!r}")


class HandSideCheck:
    """Candidates' side logits moved by the hand model's evidence (module docstring).

    ``model``: a ``runtime.session.ModelSession`` of a model with the 2D head (the tracker's
    own); ``weights``; ``model_path``: its file, to warn when the weights were fitted for
    another model.
    """

    def __init__(
        self,
        model,
        weights: SideCheckWeights,
        options: SideCheckOptions | None = None,
        model_path: str | Path | None = None,
    ) -> None:
        if "keypoints_2d" not in model.output_names:
            raise ValueError(
                "side check: the model has no 2D head (keypoints_2d output), which it reads"
            )
        self.model = model
        self.weights = weights
        self.options = options or SideCheckOptions()
        self._w = np.asarray(weights.features, np.float64)
        if model_path is not None and weights.models:
            if file_sha256(model_path) not in weights.models:
                warnings.warn(
                    f"side check: its weights were fitted for other models than {model_path}; "
                    "refit them with tools/fit_side_check.py",
                    stacklevel=2,
                )
        c = model.contract
        self._per_run = max(c.max_crops // 2, 1)
        self._crops = np.zeros((2 * self._per_run, 1, c.crop_size, c.crop_size), np.uint8)
        self._no_pairs = np.zeros((0, 2), np.int64)
        self._no_stereo = np.zeros((0, c.stereo_dim), np.float32)

    def features(
        self,
        images: Sequence[np.ndarray],
        cameras: Sequence,
        rotations: np.ndarray,
        view: np.ndarray,
        boxes: np.ndarray,
    ) -> np.ndarray:
        """(M, 2, 5) :data:`SIDE_FEATURES` of M boxes (M, 4) raw px run as a right hand ([:, 0])
        and as a left hand ([:, 1]); box m in ``images[view[m]]`` seen by ``cameras[view[m]]``
        (FisheyeCamera) with R_rig_cam ``rotations[view[m]]`` (3, 3); about ``max_crops / 2``
        boxes a ``session.run``. NaN for a box whose centre lies past its lens' valid angle
        (no virtual camera there)."""
        m = len(boxes)
        feats = np.full((m, 2, len(SIDE_FEATURES)), np.nan)
        boxes = np.asarray(boxes, np.float64)
        view = np.asarray(view, np.intp)
        centres = 0.5 * (boxes[:, :2] + boxes[:, 2:])
        # the centre and its mirror image (the left-hand crop's) within the valid angle
        ok = np.flatnonzero(
            [
                cameras[v].in_lens(c) and cameras[v].in_lens([2 * cameras[v].cx - c[0], c[1]])
                for v, c in zip(view, centres, strict=True)
            ]
        )
        if not len(ok):
            return feats
        params = camera_params(cameras)
        size = self.model.contract.crop_size
        for s in range(0, len(ok), self._per_run):
            rows = ok[s : s + self._per_run]
            idx = np.repeat(view[rows], 2)
            v = prepare_views(
                cameras,
                idx,
                np.repeat(boxes[rows], 2, axis=0),
                np.tile([False, True], len(rows)),
                size=size,
                params=params,
                rig_rotations=np.asarray(rotations),
            )
            n = 2 * len(rows)
            warp_crops(images, idx, v.affines, self._crops[:n, 0], size)
            meta = v.metadata.astype(np.float32)
            out = self.model.run(self._crops[:n], meta, self._no_pairs, self._no_stereo)
            feats[rows] = side_features(out, v.metadata).reshape(len(rows), 2, -1)
        return feats

    def evidence(self, features: np.ndarray) -> np.ndarray:
        """(M,) the hand model's left logit (without ``prior``) from :meth:`features` (0
        where they are NaN)."""
        e = (features[:, 0] - features[:, 1]) @ self._w + self.weights.bias
        return np.where(np.isfinite(e), e, 0.0)

    def selected(
        self, cands: Sequence[Candidates], known: Sequence[Sequence[np.ndarray]] | None = None
    ) -> list[tuple[int, int]]:
        """(view, candidate) of the candidates :meth:`refine` checks: score at least ``floor``,
        the best ``max_per_view`` of a view, none over a ``known`` box of its view."""
        o = self.options
        which = []
        for v, c in enumerate(cands):
            mine = known[v] if known is not None else ()
            for i in np.flatnonzero(np.asarray(c.score) >= o.floor)[: o.max_per_view]:
                if not any(box_iou(c.box[i], np.asarray(b)) >= o.known_iou for b in mine):
                    which.append((v, int(i)))
        return which

    def refine(
        self,
        images: Sequence[np.ndarray],
        cameras: Sequence,
        rotations: np.ndarray,
        cands: Sequence[Candidates],
        known: Sequence[Sequence[np.ndarray]] | None = None,
    ) -> list[Candidates]:
        """A frame's candidates per view (raw-pixel boxes, best first; view v is ``images[v]``,
        ``cameras[v]``, ``rotations[v]``) -> the same with the checked ones' ``p_left`` moved;
        ``known[v]``: boxes of view v (tracked hands) whose candidates are left as they are."""
        which = self.selected(cands, known)
        if not which:
            return list(cands)
        boxes = np.stack([cands[v].box[i] for v, i in which])
        view = np.array([v for v, _ in which])
        ev = self.evidence(self.features(images, cameras, rotations, view, boxes))
        p_left = [np.array(c.p_left, np.float64) for c in cands]
        for (v, i), e in zip(which, ev, strict=True):
            moved = self.weights.prior * logit(p_left[v][i], LOGIT_CLIP) + e
            p_left[v][i] = sigmoid(np.clip(moved, -LOGIT_CLIP, LOGIT_CLIP))
        return [replace(c, p_left=p) for c, p in zip(cands, p_left, strict=True)]
