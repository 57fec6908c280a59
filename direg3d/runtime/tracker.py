"""``HandTracker``: frames (+ detections) in, 3D hands in the rig frame out, one forward pass.

Data flow of one frame: validate -> the built-in detector where its policy says (below) ->
(detection-free) predicted boxes for hands without a detection -> choose <= 4 crops by score,
drop what the latency budget sheds -> square, mirror left hands, R_vc, metadata, crop affines
for all boxes in one vectorised pass -> crops into the preallocated batch -> one
``session.run`` -> (a model with the 2D head) 3D keypoints fused with
the 2D keypoints' rays, ``geometry/ray_fusion.py`` -> virtual camera -> camera -> rig,
un-mirror -> One Euro filter -> confidence gating -> results.

Bad input: a frame of the wrong dtype, shape or size, or an unknown camera, raises
``ValueError`` naming the argument before any state changes. A detection with NaN, a degenerate
box, a box entirely off the image or one centred past the lens' valid angle is skipped (listed
in ``result.skipped``; the frame's other detections are still tracked); of duplicate
detections of one hand in one camera the higher score is kept. The tracker stays usable after
any of these.

The built-in detector (``runtime/detector.py``, ``DetectorOptions``) runs when ``track`` gets no
detections (mode "auto"; "always": beside them too; "off": never): every frame while a side is
not tracked, every ``interval`` frames (default 1) while both are. Precedence per camera and
side: a passed detection, then the detector's box, then the tracked hand's predicted box (the
frames the detector misses). A detector box that overlaps another side's tracked hand (IoU >=
``IDENTITY_IOU``, or >= ``OTHER_HAND_IOU`` and more than its own side's) is dropped: a track
keeps its side; and where the detector's boxes made a
right and a left hand whose wrists are closer than ``GHOST_DISTANCE_M``, they are one hand seen
as both sides, and the less confident goes; while one hand is tracked, a detector box of its
side off its predicted box is the other hand (``DetectorOptions.one_hand_each``). A detector
candidate that is not over a tracked hand's predicted box may start a track: the side check
(``runtime/side_check.py``) runs its crop through this tracker's own model as a right and as
a left hand, and what the model makes of each moves the candidate's side before the sides are
assigned. Latency budget: above shed
level 0 the detector looks at one camera a frame (alternating), skips the while-tracked
refresh and the side check; then crops are shed as ``runtime/budget.py`` says.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from direg3d.detector.decode import box_cover, box_iou, sigmoid
from direg3d.detector.verify import HandVerifier
from direg3d.geometry import Rig, default_rig
from direg3d.geometry.boxes import square_boxes
from direg3d.geometry.mirror import MIRROR_CAMERA, mirror_transform
from direg3d.geometry.ray_fusion import RayFusionSettings, fuse_frame
from direg3d.geometry.stereo import stereo_extrinsics
from direg3d.geometry.transforms import kabsch_rotations
from direg3d.geometry.views import camera_params, prepare_views, warp_crops
from direg3d.runtime.budget import BudgetSettings, LatencyBudget
from direg3d.runtime.detector import DetectorOptions, HandDetector
from direg3d.runtime.filters import OneEuroFilter, OneEuroSettings
from direg3d.runtime.results import (
    SIDES,
    Detection,
    FrameTimings,
    HandResult,
    HandTrackerResult,
    Skip,
    SkipReason,
)
from direg3d.runtime.scale import MonoScaleCalibration, MonoScaleSettings, scale_about_origin
from direg3d.runtime.session import ModelSession
from direg3d.runtime.side_check import HandSideCheck, SideCheckWeights

#: keypoint confidence = exp(-sigma / CONFIDENCE_SCALE_M), sigma the predicted error scale
CONFIDENCE_SCALE_M = 0.05
#: a tracked hand's predicted (or verified) box overlapping another side's detector box this
#: much is not verified: one hand over the other, whose patch shows the other hand
TRACK_OVERLAP_IOU = 0.2
#: a detector box overlapping another side's predicted box this much is that hand, not a new one
IDENTITY_IOU = 0.5
#: a detector box of the tracked side overlapping the tracked hand's predicted box less than
#: this is another hand (``DetectorOptions.one_hand_each``)
NEW_HAND_IOU = 0.1
#: a detector box overlapping another side's predicted box this much, and more than its own
#: side's, is that hand too
OTHER_HAND_IOU = 0.2
#: a tracked hand whose predicted box lies this much (a share of its area) inside another
#: side's detector box is under that hand (``DetectorOptions.hold_occluded``)
HOLD_COVER = 0.5
#: two wrists are never this close (m): a right and a left result this close are one hand
GHOST_DISTANCE_M = 0.04


def _default_model() -> Path:
    from direg3d.assets import shipped_int8_model

    return shipped_int8_model()


@dataclass(frozen=True)
class HandTrackerOptions:
    """Options of a ``HandTracker``; invalid or conflicting values fail at creation.

    model_path: ONNX model (default: the shipped int8 build for this CPU,
    ``direg3d.assets.shipped_int8_model()``); rig: the headset (default: ``default_rig()``);
    threads: onnxruntime intra-op threads; budget: latency budget and shed
    policy; filter: One Euro settings; detection_free: predict next boxes from the tracked 3D
    hand; min_confidence: hands whose mean keypoint confidence falls below are dropped, and so
    are hands whose wrist is farther than max_distance_m from the rig origin (a lost track);
    box_scale: detector boxes are squared and scaled by this; tracking_padding: a tracked
    hand's predicted box is this x the extent of its previous keypoints projected into the
    camera (the box the tracker's rules compare with detector boxes); tracking_crop_scale: the
    crop cut about a predicted box is that box scaled by this, to the size of the boxes the
    network was trained on (the keypoints' extent leaves out the fingers' width: predicted boxes
    were 0.85 of the true boxes' side, median), unless the scaled box would overlap another
    side's crop in that camera (it would show the other hand); stereo_scale_gate: a stereo
    result is a hand only where each view's mono prediction, which reads the hand's distance
    from its angular size, agrees with the stereo one in scale about the camera centre to
    within this (|log s - log mono_scale|; 0.4: 1.5x): a box on something that is not a hand,
    confirmed in both cameras, gives a stereo result whose size and distance disagree (None: no
    gate; ``HandTracker._scale_disagrees``); warmup_runs at creation.
    hand_size_m: the user's calibrated hand size (sum of the 20 bone lengths, metres; the mean
    built-in hand is about 0.83): one camera sees a hand's angular size only, so the network
    places a mono hand as if it were the mean hand; with this set, mono results are scaled
    about their camera's centre by hand_size_m / mean size (stereo results are metric already
    and are left alone). None: mono_scale decides. mono_scale: without hand_size_m, the scale
    of mono results is learnt online from the frames where both cameras see the hand
    (``runtime/scale.py``; it outlives lost tracks, since the user stays the same: call
    ``HandTracker.scale_calibration.reset()`` when another user puts the headset on);
    ``MonoScaleSettings(enabled=False)``: no correction. ray_fusion: how a model with the 2D
    head refines its 3D keypoints with the 2D keypoints' rays (one view: across the ray; two
    views: triangulated against the prediction); ``RayFusionSettings(enabled=False)``: the 3D
    heads alone. Models without the 2D head ignore it. detector: the built-in hand detector
    (``DetectorOptions``: mode, interval, threshold, model file).
    """

    model_path: Path = field(default_factory=_default_model)
    rig: Rig = field(default_factory=default_rig)
    threads: int = 2
    budget: BudgetSettings = field(default_factory=BudgetSettings)
    filter: OneEuroSettings = field(default_factory=OneEuroSettings)
    detection_free: bool = True
    min_confidence: float = 0.1
    box_scale: float = 1.0
    tracking_padding: float = 1.25
    tracking_crop_scale: float = 1.16
    stereo_scale_gate: float | None = 0.4
    max_distance_m: float = 1.25
    warmup_runs: int = 10
    hand_size_m: float | None = None
    mono_scale: MonoScaleSettings = field(default_factory=MonoScaleSettings)
    ray_fusion: RayFusionSettings = field(default_factory=RayFusionSettings)
    detector: DetectorOptions = field(default_factory=DetectorOptions)

    def __post_init__(self) -> None:
        if self.hand_size_m is not None and not 0.5 <= self.hand_size_m <= 1.2:
            raise ValueError(
                f"hand_size_m: expected a bone-length sum in [0.5, 1.2] m, got {self.hand_size_m}"
            )
        if not isinstance(self.threads, int) or isinstance(self.threads, bool) or self.threads < 1:
            raise ValueError(f"threads: expected a whole number >= 1, got {self.threads!r}")
        if not isinstance(self.warmup_runs, int) or self.warmup_runs < 0:
            raise ValueError(f"warmup_runs: expected a whole number >= 0, got {self.warmup_runs!r}")
        if not 1.0 <= self.tracking_padding <= 3.0:
            raise ValueError(
                f"tracking_padding: expected in [1, 3] (box side / hand extent), got "
                f"{self.tracking_padding!r}"
            )
        if not 1.0 <= self.tracking_crop_scale <= 2.0:
            raise ValueError(
                f"tracking_crop_scale: expected in [1, 2] (crop side / predicted box side), got "
                f"{self.tracking_crop_scale!r}"
            )
        g = self.stereo_scale_gate
        if g is not None and not 0.0 < g <= 2.0:
            raise ValueError(
                f"stereo_scale_gate: expected None or a log scale in (0, 2], got {g!r}"
            )
        if not 0.0 < self.max_distance_m < 10.0:
            raise ValueError(f"max_distance_m: expected in (0, 10) m, got {self.max_distance_m!r}")
        if not 0 <= self.min_confidence < 1:
            raise ValueError(f"min_confidence: expected in [0, 1), got {self.min_confidence}")
        if not 0.5 <= self.box_scale <= 3:
            raise ValueError(f"box_scale: expected in [0.5, 3], got {self.box_scale}")
        if len(self.rig) > 2:
            raise ValueError(
                f"rig: the network fuses at most two views; got {len(self.rig)} cameras "
                f"({list(self.rig.names)}): pass a two-camera rig, e.g. rig.subset(('left', "
                "'right')) of the two that see the hands"
            )


@dataclass
class _Crop:
    camera: int
    side: str
    box: np.ndarray
    score: float
    from_detection: bool
    detection: int | None = None  # index in the frame's detections (None: predicted)
    from_detector: bool = False  # the built-in detector's box


def _skip(
    detection: int | None, camera: str, side: str, reason: SkipReason, why: str, what: str = ""
) -> Skip:
    """A skipped box: ``detections[i] (camera, side): why``, or ``predicted box (...)``."""
    what = what or ("predicted box" if detection is None else f"detections[{detection}]")
    return Skip(f"{what} ({camera}, {side}): {why}", reason, detection, camera, side)


class HandTracker:
    """Create with :meth:`create` (or the constructor); use as a context manager."""

    def __init__(
        self, options: HandTrackerOptions | None = None, session=None, detector_session=None
    ) -> None:
        self.options = options or HandTrackerOptions()
        o = self.options
        self.model = ModelSession(o.model_path, o.threads, session)
        self.detector: HandDetector | None = None
        if o.detector.mode != "off":
            verifier = None
            if o.detector.verifier_path is not None:
                verifier = HandVerifier(o.detector.verifier_path, o.threads, o.detector.verifier)
            side_check = None
            if (
                o.detector.side_check
                and o.detector.side_check_path is not None
                and "keypoints_2d" in self.model.output_names
            ):
                weights = SideCheckWeights.load(o.detector.side_check_path)
                side_check = HandSideCheck(self.model, weights, model_path=o.model_path)
            self.detector = HandDetector(
                o.detector.model_path,
                o.rig,
                o.threads,
                o.detector.threshold,
                detector_session,
                o.detector.stereo,
                verifier,
                side_check,
            )
        self._since_detector = 0  # frames since the detector last ran
        self._unconfirmed = dict.fromkeys(SIDES, 0)  # detector runs in a row without its box
        self._held = dict.fromkeys(SIDES, 0)  # frames in a row held under the other hand
        self._detector_camera = 0  # the camera it looks at next when shedding
        self.rig = o.rig
        self.cameras = [rc.camera for rc in self.rig]
        self._t_rig_cam = np.stack([rc.T_rig_cam for rc in self.rig])
        self._params = camera_params(self.cameras)
        self._rig_rotations = self.rig.rotations  # upright crops whatever the cameras' roll
        # camera 0 -> camera 1, and its twin in the mirrored world of left hands, fixed per rig:
        # stereo_extrinsics with identity R_vc gives (C, c), so that a pair per frame needs only
        # R_ab = R_vc_b C R_vc_a^T, t_ab = R_vc_b c
        self._cam_ab = {}
        if len(self.cameras) == 2:
            eye = np.eye(3)[None]
            for side, ts in (
                ("right", self._t_rig_cam),
                ("left", mirror_transform(self._t_rig_cam)),
            ):
                c_rot, c_t = stereo_extrinsics(eye, ts[0], eye, ts[1])
                self._cam_ab[side] = (c_rot[0], c_t[0])
        c = self.model.contract  # sizes and limits come from the model, not constants
        self._crops = np.zeros((c.max_crops, 1, c.crop_size, c.crop_size), np.uint8)
        self._meta = np.zeros((c.max_crops, c.metadata_dim), np.float32)
        self.budget = LatencyBudget(o.budget)
        self._filters = {s: OneEuroFilter(o.filter) for s in SIDES}
        self._timestamp: float | None = None  # the last tracked frame's, seconds
        self._busy = threading.Lock()
        self._last: dict[str, HandResult] = {}
        self._mono_scale = None  # hand_size_m's fixed factor; None: the online estimate
        self.scale_calibration = MonoScaleCalibration(o.mono_scale)
        if o.hand_size_m is not None:
            self._mono_scale = o.hand_size_m / c.mean_hand_size_m
        if o.warmup_runs:
            self.model.warm_up(o.warmup_runs)
            if self.detector is not None:
                self.detector.warm_up(o.warmup_runs)

    @classmethod
    def create(cls, options: HandTrackerOptions | None = None, **kwargs) -> HandTracker:
        """``HandTracker.create(model_path=..., rig=...)`` or with an options object."""
        if options is not None and kwargs:
            raise ValueError("create: pass either an options object or keyword options, not both")
        return cls(options or HandTrackerOptions(**kwargs))

    def __enter__(self) -> HandTracker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.model.session = None  # releases onnxruntime's memory

    def mono_scale(self, side: str) -> float | None:
        """The factor a mono result of ``side`` is scaled by about its camera centre now:
        hand_size_m / mean size where given, else the online estimate (None until enough frames
        have seen that hand, or the other, in stereo)."""
        if side not in SIDES:
            raise ValueError(f"side: expected 'left' or 'right', got {side!r}")
        if self._mono_scale is not None:
            return self._mono_scale
        return self.scale_calibration.scale(side)

    @property
    def tracked_sides(self) -> tuple[str, ...]:
        """Sides tracked from the last frame (their next boxes come from the 3D hand)."""
        return tuple(self._last)

    def reset(self) -> None:
        self._last.clear()
        self._timestamp = None
        self._since_detector = 0
        self._unconfirmed = dict.fromkeys(SIDES, 0)
        self._held = dict.fromkeys(SIDES, 0)
        for f in self._filters.values():
            f.reset()

    # ------------------------------------------------------------------ validation
    def _check_frames(self, frames: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        if not isinstance(frames, Mapping):
            raise ValueError(
                f"frames: expected a mapping camera name -> image, got {type(frames).__name__}"
            )
        unknown = set(frames) - set(self.rig.names)
        if unknown:
            raise ValueError(
                f"frames: unknown camera {sorted(unknown)[0]!r} (rig cameras: {list(self.rig.names)})"
            )
        out = []
        for name, cam in zip(self.rig.names, self.cameras, strict=True):
            img = frames.get(name)
            if img is None:
                out.append(None)
                continue
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
                raise ValueError(
                    f"frames[{name!r}]: expected a uint8 array, got {getattr(img, 'dtype', type(img).__name__)}"
                )
            if img.shape != (cam.height, cam.width):
                raise ValueError(
                    f"frames[{name!r}]: expected shape ({cam.height}, {cam.width}) for this rig, got {img.shape}"
                )
            out.append(img)
        return out

    def _collect(
        self,
        images,
        detections: Sequence[Detection],
        skipped: list[str],
        found: Sequence[Detection] = (),
        predicted: dict[tuple[int, str], np.ndarray] | None = None,
    ) -> list[_Crop]:
        """Crops of the passed detections, the tracked hands' predicted boxes (``predicted``,
        ``_predicted``'s) and the detector's boxes (``found``), by the precedence in the module
        docstring."""
        best: dict[tuple[int, str], _Crop] = {}
        for i, d in enumerate(detections):
            k = self.rig.index(d.camera)
            box = np.asarray(d.box, dtype=np.float64)
            why = self._box_problem(box, k, images)
            if why:
                skipped.append(_skip(i, d.camera, d.side, *why))
                continue
            key = (k, d.side)
            if key in best:
                why = "duplicate hand, kept the higher score"
                skipped.append(_skip(i, d.camera, d.side, SkipReason.DUPLICATE, why))
                if best[key].score >= d.score:
                    continue
            best[key] = _Crop(k, d.side, box, float(d.score), True, i)
        predicted = dict(predicted or {})  # popped below where a detector box replaces one
        if self.options.detector.one_hand_each:
            found = self._one_hand_each(found, predicted)
        for d in found:
            k = self.rig.index(d.camera)
            key, box = (k, d.side), np.asarray(d.box, np.float64)
            if key in best:
                continue  # a passed detection of this hand
            if self._owner(d, predicted) != d.side:
                continue  # another side's tracked hand: the track keeps its side
            why = self._box_problem(box, k, images)
            if why:
                skipped.append(_skip(None, d.camera, d.side, *why, "detector box"))
                continue
            predicted.pop(key, None)
            best[key] = _Crop(k, d.side, box, float(d.score), True, None, True)
        for (k, side), box in predicted.items():
            if (k, side) not in best:
                hand = self._last[side]
                best[(k, side)] = _Crop(k, side, box, float(hand.confidence.mean()) * 0.5, False)
        crops = list(best.values())
        f = self.options.tracking_crop_scale
        if f != 1.0:
            grown = {}
            for i, c in enumerate(crops):
                if c.from_detection:
                    continue
                box = square_boxes(c.box, f)[0]
                if all(
                    box_iou(box, o.box) <= 0.0
                    for o in crops
                    if o.camera == c.camera and o.side != c.side
                ):
                    grown[i] = box
            for i, box in grown.items():
                crops[i] = replace(crops[i], box=box)
        return crops

    def _one_hand_each(self, found, predicted) -> list[Detection]:
        """While one side is tracked: in a camera where the tracked hand has a predicted box, a
        detector box of the tracked side that lies off it (IoU < ``NEW_HAND_IOU``) is a new hand,
        and a user's new hand is the other one: it takes the untracked side; where the detector
        gave the untracked side to the tracked hand's box (IoU >= ``IDENTITY_IOU``) instead, the
        two boxes swap sides."""
        if len(self._last) != 1:
            return list(found)
        (tracked,) = self._last
        other = SIDES[1 - SIDES.index(tracked)]
        out = list(found)
        for k in range(len(self.cameras)):
            mine = predicted.get((k, tracked))
            if mine is None:
                continue
            name = self.rig.names[k]
            t = next((i for i, d in enumerate(out) if d.camera == name and d.side == tracked), None)
            o = next((i for i, d in enumerate(out) if d.camera == name and d.side == other), None)
            if t is None or box_iou(np.asarray(out[t].box), mine) >= NEW_HAND_IOU:
                continue
            if o is None:
                out[t] = replace(out[t], side=other)
            elif box_iou(np.asarray(out[o].box), mine) >= IDENTITY_IOU:
                out[t], out[o] = replace(out[t], side=other), replace(out[o], side=tracked)
        return out

    def _check_detections(self, detections) -> None:
        """Raise ``ValueError`` for detections that are not a sequence of ``Detection`` of this
        rig's cameras (before anything, the detector's policy included, changes)."""
        if detections is None:
            return
        if isinstance(detections, (str, bytes)) or not isinstance(detections, Sequence):
            raise ValueError(
                f"detections: expected a sequence of Detection or None, got "
                f"{type(detections).__name__}"
            )
        for i, d in enumerate(detections):
            if not isinstance(d, Detection):
                raise ValueError(f"detections[{i}]: expected a Detection, got {type(d).__name__}")
            if d.camera not in self.rig:
                raise ValueError(
                    f"detections[{i}].camera: unknown camera {d.camera!r} (rig cameras: "
                    f"{list(self.rig.names)})"
                )
            if d.side not in SIDES:
                raise ValueError(
                    f"detections[{i}].side: expected 'left' or 'right', got {d.side!r}"
                )

    def _box_problem(self, box: np.ndarray, k: int, images) -> tuple[SkipReason, str] | None:
        """Why a box (passed or the detector's) in camera k cannot be tracked, or None."""
        cam = self.cameras[k]
        if box.shape != (4,) or not np.isfinite(box).all():
            return SkipReason.BAD_BOX, "box is not 4 finite numbers"
        if box[2] <= box[0] or box[3] <= box[1]:
            return SkipReason.DEGENERATE_BOX, "box is degenerate (x1 <= x0 or y1 <= y0)"
        if box[2] < 0 or box[3] < 0 or box[0] >= cam.width or box[1] >= cam.height:
            return SkipReason.OFF_IMAGE, "box is entirely off the image"
        if not cam.in_lens(0.5 * (box[:2] + box[2:])):
            return (
                SkipReason.OUTSIDE_LENS,
                "box centre lies outside the lens' valid angle (no virtual camera there)",
            )
        if images[k] is None:
            return SkipReason.NO_FRAME, f"no frame for camera {self.rig.names[k]!r}"
        return None

    def _detect(
        self, images, detections, level: int, predicted: dict
    ) -> tuple[list[Detection], tuple[str, ...]]:
        """The detector's boxes of this frame when its policy says it runs (module docstring);
        returns (detections, the cameras it looked at)."""
        d = self.options.detector
        if self.detector is None or (d.mode == "auto" and detections is not None):
            return [], ()
        self._since_detector += 1
        untracked = any(s not in self._last for s in SIDES)
        refresh = d.interval > 0 and self._since_detector >= d.interval and level == 0
        if not (untracked or refresh):
            return [], ()
        cams = [k for k in range(len(images)) if images[k] is not None]
        if level >= 1 and len(cams) > 1:  # shedding: one camera a frame, alternating
            self._detector_camera = (self._detector_camera + 1) % len(cams)
            cams = [cams[self._detector_camera]]
        self._since_detector = 0
        known: dict[int, list[np.ndarray]] = {}  # tracked hands' boxes: their sides are known
        for (k, _), box in predicted.items():
            known.setdefault(k, []).append(box)
        found, _ = self.detector.detect(images, cams, known, check_sides=level == 0)
        return found, tuple(self.rig.names[k] for k in cams)

    def _verified_tracks(
        self, images, found, ran: tuple[str, ...], predicted: dict
    ) -> list[Detection]:
        """Tracked hands the detector did not box in a camera it looked at, looked at by its
        verifier at their predicted boxes (``predicted``, ``_predicted``'s;
        ``DetectorOptions.verify_tracks``): where it sees a
        hand (its own probability at least the detector's threshold) of the track's side, and
        no other side's detector box lies over the predicted one, its refined box is the
        hand's box this frame, as a detection, and confirms the track."""
        det = self.detector
        if det is None or det.verifier is None or not self._last:
            return []
        boxed = {(d.camera, d.side) for d in found}

        def over_other(box, name: str, side: str) -> bool:
            """One hand over the other: its patch would show (or it moved onto) that hand."""
            return any(
                box_iou(box, np.asarray(d.box)) >= TRACK_OVERLAP_IOU
                for d in found
                if d.camera == name and d.side != side
            )

        wanted: list[tuple[int, str, np.ndarray]] = []
        for side in self._last:
            for name in ran:
                k = self.rig.index(name)
                box = predicted.get((k, side))
                if (
                    box is not None
                    and (name, side) not in boxed
                    and not over_other(box, name, side)
                ):
                    wanted.append((k, side, box))
        if not wanted:
            return []
        out, moved = det.verifier.look(
            [images[k] for k, _, _ in wanted],
            [det.turns[k] for k, _, _ in wanted],
            np.stack([b for _, _, b in wanted]),
        )
        kept = []
        for (k, side, _), p, o, b in zip(wanted, sigmoid(out[:, 0]), out, moved, strict=True):
            name = self.rig.names[k]
            if p >= det.threshold and (o[1] > 0) == (side == "left"):
                if not over_other(b, name, side):
                    kept.append(Detection(name, side, tuple(map(float, b)), float(p)))
        return kept

    def _predicted(self, images) -> dict[tuple[int, str], np.ndarray]:
        """Each tracked hand's predicted box (raw px) by (camera, side), in the cameras with a
        frame (none without ``detection_free``)."""
        predicted: dict[tuple[int, str], np.ndarray] = {}
        if not self.options.detection_free or not self._last:
            return predicted
        hands = list(self._last.values())
        cams = [k for k in range(len(self.cameras)) if images[k] is not None]
        boxes = {k: self._predict_boxes(k, hands) for k in cams}  # one projection a camera
        for j, side in enumerate(self._last):
            for k in cams:
                if boxes[k][j] is not None:
                    predicted[(k, side)] = boxes[k][j]
        return predicted

    def _owner(self, d: Detection, predicted: dict) -> str:
        """The side whose hand a detector box is: another side's tracked hand where the box
        lies on its predicted box (IoU >= ``IDENTITY_IOU``, or >= ``OTHER_HAND_IOU`` and more
        than on its own side's), else its own side."""
        k = self.rig.index(d.camera)
        box = np.asarray(d.box, np.float64)
        own = predicted.get((k, d.side))
        own_iou = box_iou(box, own) if own is not None else 0.0
        for (kk, s), b in predicted.items():
            if kk == k and s != d.side:
                iou = box_iou(box, b)
                if iou >= IDENTITY_IOU or own_iou < iou >= OTHER_HAND_IOU:
                    return s
        return d.side

    def _occluded(self, owners, ran: tuple[str, ...], detections, predicted: dict) -> set[str]:
        """The tracked sides to hold this frame (``DetectorOptions.hold_occluded``): the
        detector ran and boxed no hand of theirs (``_owner``), nor was one passed, and in every
        camera it looked at where the track has a predicted box, at least ``HOLD_COVER`` of
        that box lies inside a detector box of another tracked side's hand (a box of an
        untracked side over it may be this hand mislabelled); a side held past the limit in a row
        is lost. While the detector does not run, a held side stays held (and counts). Held
        sides are not counted as unconfirmed (``_expire_unconfirmed``) and get no crops.
        ``owners``: the frame's detector boxes with their ``_owner``."""
        limit = self.options.detector.hold_occluded
        held: set[str] = set()
        if not limit or not self._last:
            return held
        passed = {d.side for d in detections or ()}
        for side in list(self._last):
            if side in passed:
                under = False
            elif not ran:
                under = self._held[side] > 0
            else:
                cams = [
                    (name, predicted[(k, side)])
                    for name in ran
                    if (k := self.rig.index(name), side) in predicted
                ]
                under = (
                    bool(cams)
                    and all(o != side for _, o in owners)
                    and all(
                        any(
                            d.camera == name
                            and o != side
                            and o in self._last
                            and box_cover(box, d.box) >= HOLD_COVER
                            for d, o in owners
                        )
                        for name, box in cams
                    )
                )
            if not under:
                self._held[side] = 0
                continue
            self._held[side] += 1
            if self._held[side] > limit:
                self._lose(side)
            else:
                held.add(side)
        return held

    def _expire_unconfirmed(self, owners, ran, detections, held=()) -> None:
        """Drop a track that the detector has run past ``unconfirmed_frames`` times in a row
        without a box of its hand (nor a passed detection of it): its predicted boxes have
        drifted off the hand, or it was born on something else. A detector box is the hand
        ``_owner`` says, which for a box on another side's tracked hand is that hand."""
        limit = self.options.detector.unconfirmed_frames
        for side in SIDES:
            if side not in self._last:  # also a track ended without _lose (no crops at all)
                self._unconfirmed[side] = 0
        if not ran or not limit:
            return
        boxed = {o for _, o in owners} | {d.side for d in detections or ()}
        for side in list(self._last):
            if side in held:  # under the other hand: held, its own limit
                continue
            self._unconfirmed[side] = 0 if side in boxed else self._unconfirmed[side] + 1
            if self._unconfirmed[side] >= limit:
                self._lose(side)

    def _lose(self, side: str) -> None:
        """End the track of ``side``: no predicted boxes from it, its filter and counts reset."""
        self._last.pop(side, None)
        self._filters[side].reset()
        self._unconfirmed[side] = 0
        self._held[side] = 0

    def _predict_boxes(self, k: int, hands: list[HandResult]) -> list[np.ndarray | None]:
        """Next frame's boxes: the previous 3D hands projected into camera k (None for a hand
        it does not see), in one projection."""
        t = self._t_rig_cam[k]
        n = len(hands[0].keypoints)
        pc = (np.concatenate([h.keypoints for h in hands]) - t[:3, 3]) @ t[:3, :3]
        cam = self.cameras[k]
        pix, valid = cam.project(pc)
        inside = valid & cam.in_image(pix)
        out: list[np.ndarray | None] = []
        for j in range(len(hands)):
            mine = inside[j * n : (j + 1) * n]
            if mine.sum() < 10:
                out.append(None)
                continue
            p = pix[j * n : (j + 1) * n][mine]
            lo, hi = p.min(0), p.max(0)
            c = 0.5 * (lo + hi)
            if not cam.in_lens(c):  # no virtual camera for a centre past the valid angle
                out.append(None)
                continue
            half = 0.5 * self.options.tracking_padding * (hi - lo).max()
            out.append(np.array([c[0] - half, c[1] - half, c[0] + half, c[1] + half]))
        return out

    # ------------------------------------------------------------------ one frame
    def track(
        self,
        frames: Mapping[str, np.ndarray],
        detections: Sequence[Detection] | None = None,
        timestamp: float | None = None,
    ) -> HandTrackerResult:
        """Track one frame. See the module docstring for validation, skips and the detector.

        ``detections``: your detector's boxes, or None to let the built-in detector find the
        hands (``HandTrackerOptions.detector``).

        ``timestamp``: the frame's capture time in seconds, finite and not before the previous
        frame's (``reset()`` starts a new sequence); None: ``time.monotonic()`` at the call,
        for live frames tracked as they arrive (pass the camera's own timestamps for recorded
        frames, and do not mix the two clocks in one sequence). Bad input raises ``ValueError``
        before anything changes, so the next valid frame is tracked as if the bad one never came.
        One tracker serves one thread at a time: a call entered while another runs raises
        ``RuntimeError`` (use a tracker per thread, or serialise the calls).
        """
        if not self._busy.acquire(blocking=False):
            raise RuntimeError(
                "tracker: track() entered while another call runs (from another thread); use "
                "one HandTracker per thread or serialise the calls"
            )
        try:
            return self._track(frames, detections, timestamp)
        finally:
            self._busy.release()

    def _track(
        self,
        frames: Mapping[str, np.ndarray],
        detections: Sequence[Detection] | None,
        timestamp: float | None,
    ) -> HandTrackerResult:
        if self.model.session is None:
            raise ValueError("tracker: closed; create a new HandTracker")
        t0 = time.perf_counter()
        if timestamp is None:
            timestamp = time.monotonic()
        if isinstance(timestamp, bool) or not isinstance(timestamp, (int, float, np.number)):
            raise ValueError(f"timestamp: expected seconds as a number, got {timestamp!r}")
        if not math.isfinite(float(timestamp)):
            raise ValueError(f"timestamp: expected finite seconds, got {timestamp!r}")
        if self._timestamp is not None and float(timestamp) < self._timestamp:
            raise ValueError(
                f"timestamp: expected seconds >= the previous frame's {self._timestamp}, got "
                f"{timestamp!r} (call reset() to start a new sequence)"
            )
        self._check_detections(detections)
        images = self._check_frames(frames)
        skipped: list[str] = []
        level = self.budget.level
        td = time.perf_counter()
        predicted = self._predicted(images)  # the tracked hands' boxes, once a frame
        found, ran = self._detect(images, detections, level, predicted)
        if ran and self.options.detector.verify_tracks:
            found = found + self._verified_tracks(images, found, ran, predicted)
        detector_ms = (time.perf_counter() - td) * 1e3 if ran else 0.0
        owners = [(d, self._owner(d, predicted)) for d in found]  # once: both rules ask
        held = self._occluded(owners, ran, detections, predicted)
        self._expire_unconfirmed(owners, ran, detections, held)
        predicted = {
            key: b for key, b in predicted.items() if key[1] in self._last and key[1] not in held
        }
        crops = self._collect(images, list(detections or ()), skipped, found, predicted)
        self._timestamp = float(timestamp)
        crops = self._shed(crops, level)
        views = None
        if crops:
            crops, views = self._views(crops, skipped)
        if views is None:
            for side in [s for s in self._last if s not in held]:
                self._lose(side)
            hands = self._hold(held, [])
            total = (time.perf_counter() - t0) * 1e3
            timings = self._timings(level, total - detector_ms, 0, 0, total, detector_ms)
            return HandTrackerResult(
                timestamp, tuple(hands), timings, tuple(skipped), tuple(found), ran
            )
        n = len(crops)
        idx = np.array([c.camera for c in crops])
        warp_crops(images, idx, views.affines, self._crops[:n, 0], self.model.contract.crop_size)
        self._meta[:n] = views.metadata
        pairs, stereo, pair_sides = self._pairs(crops, views.rotations, level)
        t1 = time.perf_counter()
        out = self.model.run(self._crops[:n], self._meta[:n], pairs, stereo)
        self._fuse_rays(out, self._meta[:n], pairs, stereo)
        t2 = time.perf_counter()
        hands = self._postprocess(
            crops, views.rotations, out, pair_sides, pairs, stereo, timestamp, held
        )
        hands = self._hold(held, hands)
        t3 = time.perf_counter()
        total = (t3 - t0) * 1e3
        self.budget.update(total, True)
        pre = (t1 - t0) * 1e3 - detector_ms
        timings = self._timings(level, pre, (t2 - t1) * 1e3, (t3 - t2) * 1e3, total, detector_ms, n)
        return HandTrackerResult(
            timestamp, tuple(hands), timings, tuple(skipped), tuple(found), ran
        )

    def _fuse_rays(
        self, out: dict, meta: np.ndarray, pairs: np.ndarray, stereo: np.ndarray
    ) -> None:
        """With the 2D head: keypoints fused with the rays in place; the meshes follow each
        hand's mean keypoint shift (the fusion moves keypoints, not the parametric hand)."""
        if "keypoints_2d" not in out:
            return
        fused = fuse_frame(out, meta, pairs, stereo, self.options.ray_fusion)
        for pre, new in zip(("", "pair_"), fused, strict=True):
            shift = (new - out[pre + "keypoints"]).mean(axis=1, keepdims=True)
            out[pre + "vertices"] = out[pre + "vertices"] + shift
            out[pre + "keypoints"] = new

    def _views(self, crops: list[_Crop], skipped: list[str]):
        """``prepare_views`` of the crops; a box it refuses (a centre a rounding past the lens'
        valid angle: _collect and _predict_boxes test the centre, not the mirrored one) is
        skipped alone, and the frame's other hands go on. Returns (crops, views or None)."""

        def views_of(cs: list[_Crop]):
            return prepare_views(
                self.cameras,
                np.array([c.camera for c in cs]),
                np.stack([c.box for c in cs]),
                np.array([c.side == "left" for c in cs]),
                self.options.box_scale,
                size=self.model.contract.crop_size,
                params=self._params,
                rig_rotations=self._rig_rotations,
            )

        try:
            return crops, views_of(crops)
        except ValueError:
            pass
        kept = []
        for c in crops:
            try:
                views_of([c])
                kept.append(c)
            except ValueError as exc:
                name = self.rig.names[c.camera]
                skipped.append(_skip(c.detection, name, c.side, SkipReason.OUTSIDE_LENS, str(exc)))
        return (kept, views_of(kept)) if kept else (kept, None)

    def _shed(self, crops: list[_Crop], level: int) -> list[_Crop]:
        crops = sorted(crops, key=lambda c: -c.score)[: self.model.contract.max_crops]
        if level >= 1:  # one view per hand
            seen, keep = set(), []
            for c in crops:
                if c.side not in seen:
                    seen.add(c.side)
                    keep.append(c)
            crops = keep
        if level >= 2:
            crops = crops[:1]
        return crops

    def _pairs(self, crops: list[_Crop], rotations: np.ndarray, level: int):
        pairs, stereo, sides = [], [], []
        if level == 0 and len(self.cameras) == 2:
            for side in SIDES:
                a = [i for i, c in enumerate(crops) if c.side == side and c.camera == 0]
                b = [i for i, c in enumerate(crops) if c.side == side and c.camera == 1]
                if a and b:
                    c_rot, c_t = self._cam_ab[side]
                    rb = rotations[b[0]]
                    r_ab = rb @ c_rot @ rotations[a[0]].T
                    pairs.append((a[0], b[0]))
                    stereo.append(np.concatenate([r_ab.reshape(9), rb @ c_t]))
                    sides.append(side)
        p = np.array(pairs, np.int64).reshape(-1, 2)
        s = np.array(stereo, np.float32).reshape(-1, self.model.contract.stereo_dim)
        return p, s, sides

    def _postprocess(
        self, crops, rotations, out, pair_sides, pairs, stereo, timestamp, held=()
    ) -> list[HandResult]:
        kept = []  # per hand: side, its crops, output row and prefix, views, R, scale, verts, conf
        raw_kps = []  # per hand: its keypoints, rig frame, before the filter
        for side in SIDES:
            mine = [i for i, c in enumerate(crops) if c.side == side]
            if not mine:
                if side not in held:
                    self._lose(side)
                continue
            if side in pair_sides:
                p = pair_sides.index(side)
                i, pre, row = int(pairs[p, 0]), "pair_", p
                names = self.rig.names
                views = (names[crops[i].camera], names[crops[int(pairs[p, 1])].camera])
            else:
                i = max(mine, key=lambda j: crops[j].score)
                pre, row = "", i
                views = (self.rig.names[crops[i].camera],)
            k = crops[i].camera
            # virtual -> camera (R_vc^T), un-mirror (left), camera -> rig
            to_cam = rotations[i].T
            if side == "left":
                to_cam = MIRROR_CAMERA @ to_cam
            t = self._t_rig_cam[k]
            r = t[:3, :3] @ to_cam
            # a calibrated hand size, or the scale learnt from stereo frames, fixes a mono
            # hand's depth (scale about the camera centre)
            f = 1.0 if pre else (self.mono_scale(side) or 1.0)
            kps = (f * out[pre + "keypoints"][row]) @ r.T + t[:3, 3]
            conf = np.exp(-np.exp(0.5 * out[pre + "logvar"][row]) / CONFIDENCE_SCALE_M)
            lost = math.hypot(*kps[0]) > self.options.max_distance_m
            # both views' mono predictions against the metric stereo result
            scales = self._pair_scales(out, pairs[p], p, stereo[p]) if pre else ()
            if (
                conf.mean() < self.options.min_confidence
                or lost
                or self._scale_disagrees(side, scales)
            ):
                self._lose(side)
                continue
            for sc in scales:  # the mono scale learnt from stereo frames
                self.scale_calibration.add_scale(side, sc)
            verts = (f * out[pre + "vertices"][row]) @ r.T + t[:3, 3]
            kept.append((side, mine, row, pre, views, r, f, verts, conf))
            raw_kps.append(kps)
        # the mesh and the hand's rotation follow the filtered skeleton: the rigid motion that
        # takes the raw keypoints onto the filtered ones (identity when unfiltered), one
        # batched fit for the frame's hands
        filtered = [self._filters[h[0]](k, timestamp) for h, k in zip(kept, raw_kps, strict=True)]
        moved = [j for j, (k, fk) in enumerate(zip(raw_kps, filtered, strict=True)) if fk is not k]
        motion = {}  # hand j -> (rotation, raw centroid, filtered centroid)
        if moved:
            raw = np.stack([raw_kps[j] for j in moved])
            new = np.stack([filtered[j] for j in moved])
            mr, mk = raw.mean(1), new.mean(1)
            turns = kabsch_rotations(raw - mr[:, None], new - mk[:, None])
            motion = {j: (turns[m], mr[m], mk[m]) for m, j in enumerate(moved)}
        hands = []
        for j, (side, mine, row, pre, views, r, f, verts, conf) in enumerate(kept):
            turn = np.eye(3)
            if j in motion:
                turn, mr, mk = motion[j]
                verts = (verts - mr) @ turn.T + mk
            hand = HandResult(
                side=side,
                keypoints=filtered[j],
                vertices=verts,
                confidence=conf,
                pose=out[pre + "pose"][row],  # HandResult keeps read-only copies
                shape=out[pre + "shape"][row],
                global_rotation=turn @ r @ out[pre + "rotation"][row],
                views=views,
                stereo=pre == "pair_",
                from_detection=any(crops[m].from_detection for m in mine),
                from_detector=any(crops[m].from_detector for m in mine),
                mono_scale=f,
            )
            self._last[side] = hand
            hands.append(hand)
        return self._drop_ghost(hands)

    def _hold(self, held: set[str], hands: list[HandResult]) -> list[HandResult]:
        """The frame's hands with the held ones (``_occluded``) added, in side order: each its
        last result, flagged ``occluded``; one whose wrist lies within ``GHOST_DISTANCE_M`` of
        this frame's other hand is that hand seen twice, and is lost instead."""
        if not held:
            return hands
        out = list(hands)
        for side in held:
            last = self._last.get(side)
            if last is None:
                continue
            if any(
                np.linalg.norm(h.keypoints[0] - last.keypoints[0]) < GHOST_DISTANCE_M for h in hands
            ):
                self._lose(side)
                continue
            hand = replace(last, occluded=True, from_detection=False, from_detector=False)
            self._last[side] = hand
            out.append(hand)
        return sorted(out, key=lambda h: SIDES.index(h.side))

    def _drop_ghost(self, hands: list[HandResult]) -> list[HandResult]:
        """A right and a left hand with wrists closer than ``GHOST_DISTANCE_M`` are one hand the
        detector saw as both sides (in two cameras, or one box each side): the less confident
        one goes, unless neither came from the detector this frame."""
        if len(hands) != 2 or not any(h.from_detector for h in hands):
            return hands
        a, b = hands
        if np.linalg.norm(a.keypoints[0] - b.keypoints[0]) >= GHOST_DISTANCE_M:
            return hands
        ghost = a if a.confidence.mean() < b.confidence.mean() else b
        self._lose(ghost.side)
        return [h for h in hands if h is not ghost]

    @staticmethod
    def _pair_scales(out, pair: np.ndarray, p: int, stereo_ab: np.ndarray) -> tuple[float, ...]:
        """Pair ``p`` = crops (a, b): each view's scale about its camera centre from its mono
        keypoints onto the stereo ones (``scale_about_origin``). Virtual frames a and b have
        the camera centres as origins, so the stereo keypoints (view a's frame) in view b's
        frame are ``R_ab x + t_ab`` (the pair's stereo vector)."""
        a, b = int(pair[0]), int(pair[1])
        pk = out["pair_keypoints"][p]
        r_ab, t_ab = stereo_ab[:9].reshape(3, 3), stereo_ab[9:12]
        return (
            scale_about_origin(out["keypoints"][a], pk),
            scale_about_origin(out["keypoints"][b], pk @ r_ab.T + t_ab),
        )

    def _scale_disagrees(self, side: str, scales) -> bool:
        """Whether a view's scale (``_pair_scales``) lies more than ``stereo_scale_gate`` (log)
        off the side's mono scale now (``mono_scale``; 1 before it is known)."""
        gate = self.options.stereo_scale_gate
        if gate is None or not scales:
            return False
        ref = math.log(self.mono_scale(side) or 1.0)
        return any(not s > 0 or abs(math.log(s) - ref) > gate for s in scales)

    def _timings(
        self,
        level: int,
        pre: float,
        inf: float,
        post: float,
        total: float,
        detector: float = 0.0,
        crops: int = 0,
    ) -> FrameTimings:
        p50, p99 = self.budget.percentiles()
        return FrameTimings(
            pre,
            inf,
            post,
            total,
            p50,
            p99,
            self.options.budget.budget_ms,
            level,
            detector,
            crops,
        )
