"""The hand verifier at run time: the detector's candidates looked at again at full resolution.

Between decoding and cross-view confirmation (``stereo.decode_views``' ``refine`` step), every
candidate of a frame (raw-pixel boxes) gets its upright patch (``patches.cut_patch``); all of a
frame's patches go through the verifier network in one ``session.run``, and each candidate's

* score becomes ``sigmoid((1 - w) logit(s) + w v_hand)`` (``score_weight`` w: the detector's
  and the verifier's evidence, as logits),
* side logit becomes ``detector_side_weight x`` the detector's ``+ v_left``,
* box moves to the verifier's hand box (``patches.refined_boxes``, ``refine_boxes``);

then a candidate whose box now overlaps a better one's is that hand again and is dropped.

NumPy, OpenCV and onnxruntime only.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from direg3d.contract import VERIFIER_FORMAT_VERSION, VerifierContract
from direg3d.detector.decode import Candidates, box_cover, distinct, logit, sigmoid
from direg3d.detector.patches import cut_patch, patch_affine, refined_boxes

LOGIT_CLIP = 8.0


@dataclass(frozen=True)
class VerifierOptions:
    """How the verifier's verdict and the detector's evidence combine (module docstring).

    score_weight: w in [0, 1] (0: the detector's score alone, 1: the verifier's alone).
    detector_side_weight: the detector's side logit's weight beside the verifier's (>= 0).
    refine_boxes: whether candidates move to the verifier's box. max_per_view: the most
    candidates of a view that are looked at (best first; the rest keep the detector's figures).
    flip: each patch is looked at as it is and mirrored (a mirrored right hand is a left hand),
    in the same run, and the two verdicts averaged (twice the patches).
    floor: the least detector score of a candidate it looks at (the runtime decodes down to
    it; an evaluation that decodes lower for its precision-recall curve leaves the rest as the
    detector scored them, so both see the same detections).
    proposal_prior: the detector score a box proposed from another camera
    (``stereo.proposals``) is combined with as if the detector had given it; proposal_keep: the
    least combined score of a proposed box that becomes a candidate; proposal_cover: the share
    of it that may lie inside a candidate of that camera (at least ``floor``'s score): more, and
    something else is there (the other hand over the one sought, or that hand boxed already).
    """

    score_weight: float = 0.5
    detector_side_weight: float = 0.5
    refine_boxes: bool = True
    max_per_view: int = 4
    floor: float = 0.2
    flip: bool = False
    proposal_prior: float = 0.5
    proposal_keep: float = 0.6
    proposal_cover: float = 0.5

    def __post_init__(self) -> None:
        if not 0 <= self.score_weight <= 1:
            raise ValueError(f"score_weight: expected in [0, 1], got {self.score_weight!r}")
        if not self.detector_side_weight >= 0:
            raise ValueError(
                f"detector_side_weight: expected >= 0, got {self.detector_side_weight!r}"
            )
        m = self.max_per_view
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"max_per_view: expected a whole number >= 1, got {m!r}")
        if not 0 < self.floor < 1:
            raise ValueError(f"floor: expected in (0, 1), got {self.floor!r}")
        for name in ("proposal_prior", "proposal_keep", "proposal_cover"):
            value = getattr(self, name)
            if not 0 < value < 1:
                raise ValueError(f"{name}: expected in (0, 1), got {value!r}")


def verifier_session(path: Path, threads: int = 2):
    """The onnxruntime session of a verifier file and its contract, checked against the graph;
    a foreign or broken file raises ``ValueError``."""
    from direg3d.runtime.session import open_session

    source = f"verifier path {path}"
    session = open_session(path, threads, source)
    meta = session.get_modelmeta().custom_metadata_map
    if meta.get("format_version") != VERIFIER_FORMAT_VERSION:
        raise ValueError(
            f"{source}: not a direg3d hand verifier of this version (format_version "
            f"{meta.get('format_version')!r}, expected {VERIFIER_FORMAT_VERSION!r})"
        )
    contract = VerifierContract.from_json(meta.get("contract", ""), source)
    contract.check_session(session, source)
    return session, contract


class HandVerifier:
    """Refines a frame's candidates with the verifier file ``path`` (``refine``)."""

    def __init__(
        self, path: str | Path, threads: int = 2, options: VerifierOptions | None = None
    ) -> None:
        self.path = Path(path)
        self.session, self.contract = verifier_session(self.path, threads)
        meta = self.session.get_modelmeta().custom_metadata_map
        #: the combined score's operating threshold, chosen on held-out frames at export
        self.threshold = float(meta["threshold"]) if "threshold" in meta else None
        self.quantization = json.loads(meta.get("quantization", "null"))
        if options is None and "options" in meta:  # the combination chosen at export
            options = VerifierOptions(**json.loads(meta["options"]))
        self.options = options or VerifierOptions()

    def verdicts(self, patches: np.ndarray) -> np.ndarray:
        """(M, 5) float32 outputs of patches (M, S, S) uint8 (with ``options.flip``, each the
        mean of the patch's verdict and its mirror's, read back unmirrored)."""
        if not len(patches):
            return np.zeros((0, self.contract.outputs), np.float32)
        if not self.options.flip:
            return self.session.run(None, {"patches": patches[:, None]})[0]
        both = np.concatenate([patches, patches[:, :, ::-1]])[:, None]
        out = self.session.run(None, {"patches": both})[0]
        a, b = out[: len(patches)], out[len(patches) :]
        # the mirror's left logit and x offset change sign; hand, y offset and size do not
        return 0.5 * (a + b * np.float32([1, -1, -1, 1, 1]))

    def look(
        self, images: Sequence[np.ndarray], turns: Sequence[int], boxes: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The verdicts (M, 5) float64 of boxes (M, 4) raw px, box m in ``images[m]`` turned
        ``turns[m]``, in one run, and the boxes moved to the verifier's (the boxes themselves
        where ``refine_boxes`` is off)."""
        size, context = self.contract.patch_size, self.contract.context
        patches = np.empty((len(boxes), size, size), np.uint8)
        affines = np.empty((len(boxes), 2, 3))
        for m, box in enumerate(boxes):
            affines[m] = patch_affine(box, turns[m], size, context)
            cut_patch(images[m], box, turns[m], size, context, out=patches[m])
        out = self.verdicts(patches).astype(np.float64)
        if not self.options.refine_boxes:
            return out, np.asarray(boxes, np.float64)
        return out, refined_boxes(boxes, out[:, 2:], affines, size)

    def refine(
        self, images: Sequence[np.ndarray], turns: Sequence[int], cands: Sequence[Candidates]
    ) -> list[Candidates]:
        """A frame's candidates per view (raw-pixel boxes, best first) -> the same refined;
        ``images`` the views' raw frames (h, w) uint8, ``turns`` their quarter turns."""
        o = self.options
        which = [
            (v, int(i))
            for v, c in enumerate(cands)
            for i in np.flatnonzero(np.asarray(c.score) >= o.floor)[: o.max_per_view]
        ]
        if not which:
            return list(cands)
        boxes = np.stack([cands[v].box[i] for v, i in which])
        out, moved = self.look([images[v] for v, _ in which], [turns[v] for v, _ in which], boxes)
        score = [np.array(c.score, np.float64) for c in cands]
        p_left = [np.array(c.p_left, np.float64) for c in cands]
        box = [np.array(c.box, np.float64) for c in cands]
        s1, p1 = self._combine(
            np.array([score[v][i] for v, i in which]),
            np.array([p_left[v][i] for v, i in which]),
            out,
        )
        for m, (v, i) in enumerate(which):
            score[v][i], p_left[v][i], box[v][i] = s1[m], p1[m], moved[m]
        return [_suppress(replace(c, score=s, p_left=p, box=b))
                for c, s, p, b in zip(cands, score, p_left, box, strict=True)]  # fmt: skip

    def _combine(
        self, score: np.ndarray, p_left: np.ndarray, out: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Detector scores and left-hand probabilities (M,) with the verifier's outputs (M, 5)
        -> the combined scores and left-hand probabilities (module docstring)."""
        o = self.options
        w = o.score_weight
        s = sigmoid((1 - w) * logit(score, LOGIT_CLIP) + w * out[:, 0])
        side = o.detector_side_weight * logit(p_left, LOGIT_CLIP) + out[:, 1]
        return s, sigmoid(np.clip(side, -LOGIT_CLIP, LOGIT_CLIP))

    def propose(
        self,
        images: Sequence[np.ndarray],
        turns: Sequence[int],
        cands: Sequence[Candidates],
        proposed: Sequence[tuple[int, np.ndarray]],
    ) -> list[Candidates]:
        """A frame's refined candidates per view plus the boxes ``proposed`` from another camera
        (``stereo.proposals``: (view, box raw px)) that the verifier sees a hand in: each is
        looked at (one run for all), scored as a candidate of detector score
        ``proposal_prior`` (its side the verifier's alone) and, at ``proposal_keep`` or more,
        added to its view at the verifier's box, unless more than ``proposal_cover`` of the
        proposed or the verifier's box lies inside one of the view's candidates (of ``floor``'s
        score or more)."""
        if not proposed:
            return list(cands)
        o = self.options
        views = [v for v, _ in proposed]
        out, moved = self.look(
            [images[v] for v in views],
            [turns[v] for v in views],
            np.stack([b for _, b in proposed]),
        )
        n = len(proposed)  # the detector's side in doubt: the verifier's alone
        score, p_left = self._combine(np.full(n, o.proposal_prior), np.full(n, 0.5), out)
        cands = list(cands)
        for v, s, p, b, asked in zip(views, score, p_left, moved, proposed, strict=True):
            c = cands[v]
            there = c.box[np.asarray(c.score) >= o.floor]
            covered = max(box_cover(x, there).max() for x in (asked[1], b)) if len(there) else 0.0
            if s < o.proposal_keep or covered > o.proposal_cover:
                continue
            cands[v] = _suppress(
                Candidates(np.append(c.score, s), np.append(c.p_left, p), np.vstack([c.box, b]))
            )
        return cands


def _suppress(c: Candidates) -> Candidates:
    """Best first again, and a candidate whose (refined) box overlaps a better one's at IoU >=
    ``decode.SAME_HAND_IOU`` dropped: two boxes on one hand move to the same place."""
    kept = distinct(c.box, np.argsort(-c.score, kind="stable"))
    return Candidates(c.score[kept], c.p_left[kept], c.box[kept])
