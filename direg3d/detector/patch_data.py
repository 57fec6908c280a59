"""The verifier's training patches of one rendered frame (``direg3d-synth --verifier-patches``).

Per camera, patches (``detector/patches.py``) about three kinds of box, so that the verifier
learns on what it will be shown:

* ``SOURCE_DETECTOR``: the shipped detector's own candidates on that frame (its canvas through
  its network, decoded down to ``PROPOSAL_FLOOR``, boxes in raw pixels: the runtime's decoding
  before cross-view confirmation): its real box errors and its real false hands;
* ``SOURCE_JITTER``: boxes jittered about each required hand's box (``patches.jittered_boxes``);
* ``SOURCE_RANDOM``: a box anywhere and one beside a hand (forearms, clutter, the other hand).

Labels come from the hands' masks (``targets.labels_from_views``) and are matched by IoU
(``patches.match_hands``). The patch stream has its own random generator, so a data set of a
seed has the same frames with or without patches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from direg3d.detector.frames import (
    canvas_affine,
    fill_canvas,
    invert_affine,
    quarter_turns,
)
from direg3d.detector.patches import (
    PATCH_SIZE,
    box_targets,
    cut_patch,
    jittered_boxes,
    match_hands,
    patch_affine,
    random_boxes,
)
from direg3d.detector.stereo import raw_candidates
from direg3d.detector.targets import labels_from_views

SOURCE_DETECTOR, SOURCE_JITTER, SOURCE_RANDOM = 0, 1, 2
#: the least detector score whose candidate becomes a patch
PROPOSAL_FLOOR = 0.1
JITTER_PER_HAND = 2

#: array name -> (dtype, per-row shape) of the stored patches (``synth/dataset.py``)
PATCH_ARRAYS: dict[str, tuple[type, tuple[int, ...]]] = {
    "patch_frame": (np.int32, ()),
    "patch_camera": (np.int8, ()),
    "patch_source": (np.int8, ()),
    "patch_image": (np.uint8, (PATCH_SIZE, PATCH_SIZE)),
    "patch_box": (np.float64, (4,)),
    "patch_affine": (np.float64, (2, 3)),
    "patch_iou": (np.float32, ()),
    "patch_side": (np.int8, ()),
    "patch_required": (bool, ()),
    "patch_target": (np.float32, (3,)),
    "patch_det_score": (np.float32, ()),
    "patch_det_p_left": (np.float32, ()),
}


@dataclass(frozen=True)
class ProposalModel:
    """The detector whose candidates become patches: an onnxruntime session and its contract."""

    session: object
    contract: object

    @classmethod
    def load(cls, path) -> ProposalModel:
        from direg3d.runtime.detector import detector_session

        session, contract = detector_session(path, threads=1)
        return cls(session, contract)

    def propose(self, images, rig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per view: (scores (K,), p_left (K,), raw square boxes (K, 4))."""
        size = self.contract.canvas_size
        turns = [quarter_turns(rc.T_rig_cam) for rc in rig]
        batch = np.zeros((len(images), 1, size, size), np.uint8)
        for k, img in enumerate(images):
            fill_canvas(img, turns[k], size, batch[k, 0])
        maps = self.session.run(None, {"frames": batch})[0]
        to_raw = np.stack([
            invert_affine(canvas_affine(rc.camera.width, rc.camera.height, t, size))
            for rc, t in zip(rig, turns, strict=True)
        ])  # fmt: skip
        return [
            (np.asarray(c.score), np.asarray(c.p_left), np.asarray(c.box).reshape(-1, 4))
            for c in raw_candidates(maps, to_raw, PROPOSAL_FLOOR, self.contract)
        ]


def frame_patches(
    rng: np.random.Generator, views, rig, sides: list[str], proposals: ProposalModel | None
) -> dict[str, np.ndarray]:
    """The patches of one frame's ``views`` (``RenderedView`` per camera of ``rig``), its
    hands' ``sides``: a dict of ``PATCH_ARRAYS`` (``patch_frame`` 0)."""
    cams = [rc.camera for rc in rig]
    labels = labels_from_views(views, sides, cams)
    proposed = proposals.propose([v.image for v in views], rig) if proposals else None
    rows: dict[str, list] = {k: [] for k in PATCH_ARRAYS}
    for k, view in enumerate(views):
        turns = quarter_turns(rig.cameras[k].T_rig_cam)
        hands = labels.boxes_raw[k]  # (2, 4), slot = side
        boxes, source, score, p_left = [], [], [], []
        if proposed is not None:
            s, p, b = proposed[k]
            boxes += list(b)
            source += [SOURCE_DETECTOR] * len(b)
            score += list(s)
            p_left += list(p)
        for s in range(2):
            if labels.required[k, s]:
                boxes += list(jittered_boxes(rng, hands[s], JITTER_PER_HAND))
                source += [SOURCE_JITTER] * JITTER_PER_HAND
        w, h = cams[k].width, cams[k].height
        extra = [random_boxes(rng, w, h, 1)]
        present = [s for s in range(2) if labels.side[k, s] >= 0]
        if present:
            extra.append(
                random_boxes(rng, w, h, 1, near=hands[present[rng.integers(len(present))]])
            )
        for e in extra:
            boxes += list(e)
            source += [SOURCE_RANDOM] * len(e)
        n_new = len(boxes) - len(score)
        score += [np.nan] * n_new
        p_left += [np.nan] * n_new
        if not boxes:
            continue
        boxes_a = np.asarray(boxes, np.float64)
        iou, side = match_hands(boxes_a, hands)
        affines = np.stack([patch_affine(b, turns) for b in boxes_a])
        matched = np.where(side[:, None] >= 0, hands[np.maximum(side, 0)], np.nan)
        target = box_targets(boxes_a, matched, affines)
        for i, b in enumerate(boxes_a):
            rows["patch_frame"].append(0)
            rows["patch_camera"].append(k)
            rows["patch_source"].append(source[i])
            rows["patch_image"].append(cut_patch(view.image, b, turns))
            rows["patch_box"].append(b)
            rows["patch_affine"].append(affines[i])
            rows["patch_iou"].append(iou[i])
            rows["patch_side"].append(side[i])
            rows["patch_required"].append(bool(side[i] >= 0 and labels.required[k, side[i]]))
            rows["patch_target"].append(target[i])
            rows["patch_det_score"].append(score[i])
            rows["patch_det_p_left"].append(p_left[i])
    return {
        name: np.asarray(rows[name], dtype).reshape((len(rows[name]), *tail))
        for name, (dtype, tail) in PATCH_ARRAYS.items()
    }
