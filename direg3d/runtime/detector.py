"""The built-in hand detector at run time: frames of a rig in, ``Detection`` boxes out.

One ``session.run`` per frame for all cameras: each frame is shrunk onto its upright canvas
(``detector/frames.py``; the quarter turns come from the rig, fixed per camera), the canvases go
through the network as one batch, each canvas' maps are decoded to candidates
(``detector/decode.py``) mapped back to raw pixels, candidates of two cameras that are one hand
share their evidence (``detector/stereo.py``), and each camera keeps at most one box per side;
with a hand verifier, each candidate is looked at again at full resolution before the views are
fused (``detector/verify.py``), and with a side check, a candidate that may be a new hand is run
through the hand model as a right and as a left hand (``runtime/side_check.py``).
NumPy, OpenCV and onnxruntime only.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import onnxruntime as ort

from direg3d.contract import DetectorContract, detector_format_problem
from direg3d.detector.frames import canvas_affine, fill_canvas, invert_affine, quarter_turns
from direg3d.detector.stereo import StereoOptions, decode_views
from direg3d.detector.verify import HandVerifier, VerifierOptions
from direg3d.geometry import Rig
from direg3d.runtime.results import Detection
from direg3d.runtime.session import open_session
from direg3d.runtime.side_check import HandSideCheck


def refine_candidates(
    verifier: HandVerifier | None,
    side_check: HandSideCheck | None,
    images: Sequence[np.ndarray],
    turns: Sequence[int],
    cameras: Sequence,
    rotations: np.ndarray,
    cands,
    known: Sequence[Sequence[np.ndarray]] | None = None,
):
    """A frame's candidates per view through the verifier, then the side check (either may be
    None), as the runtime and the evaluation both decode: view v is ``images[v]`` turned
    ``turns[v]``, seen by ``cameras[v]`` with R_rig_cam ``rotations[v]``; ``known[v]``: boxes of
    tracked hands the side check leaves alone."""
    if verifier is not None:
        cands = verifier.refine(images, turns, cands)
    if side_check is not None:
        cands = side_check.refine(images, cameras, rotations, cands, known)
    return cands


def _default_detector() -> Path:
    from direg3d.assets import shipped_detector

    return shipped_detector()


def _default_verifier() -> Path | None:
    from direg3d.assets import shipped_verifier

    return shipped_verifier()


def _default_side_weights() -> Path | None:
    from direg3d.assets import shipped_side_check

    return shipped_side_check()


@dataclass(frozen=True)
class DetectorOptions:
    """How ``HandTracker`` uses the built-in detector.

    mode: "auto" runs it on frames that ``track`` gets without detections (``detections=None``),
    "always" also beside passed detections (which take precedence for their camera and side),
    "off" never. While a side is not tracked the detector runs every frame; while both are, every
    ``interval`` frames (0: not then). Its boxes take precedence over the boxes predicted from
    the last frame's hands, so 1 (every frame) keeps re-anchoring the tracks: with the shipped
    hand model, tracks left to detection-free tracking drift (``docs/ARCHITECTURE.md``).
    threshold: the least score (0-1) that makes a detection (None: the model's own, chosen on
    its held-out frames at export). unconfirmed_frames: a tracked hand that neither the detector
    nor a passed detection has boxed in this many consecutive frames in which the detector ran
    is dropped (a drifting track, or one born on a forearm; 0: never). stereo: how candidates
    of two cameras that are one hand confirm each other (``detector/stereo.py``; None: each
    camera alone). model_path: the detector ONNX file (default: the shipped int8 build).
    verifier_path: the hand verifier ONNX file that looks at each candidate again at full
    resolution (``detector/verify.py``; default: the shipped int8 build, None where none is
    shipped; None: no verifier); its own threshold then replaces the detector's unless
    ``threshold`` is set. verifier: how its verdict and the detector's combine (None: the
    file's own, chosen on held-out frames at export). verify_tracks: where the detector ran but
    did not box a tracked hand, the verifier looks at its predicted box, and a hand of its side
    there is that hand's detection (``HandTracker._verified_tracks``): fewer missed hand-frames,
    more hand-frames on the wrong hand (off by default; ``docs/experiments.md``).
    side_check: a candidate that may start a track (not over a tracked hand's predicted box) is
    run through the hand model as a right and as a left hand, and its side logit moved by what
    that says (``runtime/side_check.py``; only at shed level 0, and with a model that has the
    2D head). side_check_path: its weights (default: the shipped ones, fitted for the shipped
    hand model; None: no side check). one_hand_each: while one hand is tracked, a detector box
    of its side that lies off it is the other hand (a user has one of each;
    ``HandTracker._one_hand_each``). hold_occluded: a tracked hand that the detector did not
    box, whose predicted box lies under the other side's detector box in every camera it
    looked at (one hand over the other: its crop would show the other hand), is held at its
    last result for at most this many frames in a row (``HandResult.occluded``) instead of
    being re-estimated from that crop; 0: never (``HandTracker._occluded``).
    """

    mode: str = "auto"
    interval: int = 1
    threshold: float | None = None
    unconfirmed_frames: int = 5
    stereo: StereoOptions | None = field(default_factory=StereoOptions)
    model_path: Path = field(default_factory=_default_detector)
    verifier_path: Path | None = field(default_factory=_default_verifier)
    verifier: VerifierOptions | None = None
    verify_tracks: bool = False
    side_check: bool = True
    one_hand_each: bool = True
    hold_occluded: int = 10
    side_check_path: Path | None = field(default_factory=_default_side_weights)

    def __post_init__(self) -> None:
        if self.mode not in ("auto", "always", "off"):
            raise ValueError(
                f"detector.mode: expected 'auto', 'always' or 'off', got {self.mode!r}"
            )
        if (
            isinstance(self.interval, bool)
            or not isinstance(self.interval, int)
            or self.interval < 0
        ):
            raise ValueError(
                f"detector.interval: expected a whole number of frames >= 0, got {self.interval!r}"
            )
        u = self.unconfirmed_frames
        if isinstance(u, bool) or not isinstance(u, int) or u < 0:
            raise ValueError(
                f"detector.unconfirmed_frames: expected a whole number of frames >= 0, got {u!r}"
            )
        h = self.hold_occluded
        if isinstance(h, bool) or not isinstance(h, int) or h < 0:
            raise ValueError(
                f"detector.hold_occluded: expected a whole number of frames >= 0, got {h!r}"
            )
        if self.threshold is not None and not 0.0 < self.threshold < 1.0:
            raise ValueError(f"detector.threshold: expected in (0, 1), got {self.threshold!r}")
        if self.stereo is not None and not isinstance(self.stereo, StereoOptions):
            raise ValueError(
                f"detector.stereo: expected a StereoOptions or None, got {type(self.stereo).__name__}"
            )
        if self.verifier is not None and not isinstance(self.verifier, VerifierOptions):
            raise ValueError(
                "detector.verifier: expected a VerifierOptions or None, got "
                f"{type(self.verifier).__name__}"
            )


def detector_session(
    path: Path, threads: int = 2, session: ort.InferenceSession | None = None
) -> tuple[ort.InferenceSession, DetectorContract]:
    """The onnxruntime session of a detector file (the runtime's session settings) and its
    contract, checked against the graph; a foreign or broken file raises ``ValueError``."""
    source = f"detector model_path {path}"
    if session is None:
        session = open_session(path, threads, source)
    meta = session.get_modelmeta().custom_metadata_map
    why = detector_format_problem(meta.get("format_version"))
    if why:
        raise ValueError(f"{source}: not a direg3d hand detector of this version ({why})")
    contract = DetectorContract.from_json(meta.get("contract", ""), source)
    contract.check_session(session, source)
    return session, contract


def model_threshold(session: ort.InferenceSession) -> float:
    """The detector's own operating threshold, chosen on its held-out frames at export
    (``detector/export.py``) and carried in its metadata (0.5 where a file has none)."""
    return float(session.get_modelmeta().custom_metadata_map.get("threshold", 0.5))


class HandDetector:
    """Detects each camera's hands in the rig's frames (``detect``), one batched pass.

    ``stereo``: cross-view confirmation (None: each camera alone); ``session``: an onnxruntime
    session to use instead of loading ``path`` (tests); ``verifier``: the hand verifier that
    refines the candidates (None: none); with it, ``threshold`` None is the verifier's own.
    """

    def __init__(
        self,
        path: str | Path,
        rig: Rig,
        threads: int = 2,
        threshold: float | None = None,
        session: ort.InferenceSession | None = None,
        stereo: StereoOptions | None = None,
        verifier: HandVerifier | None = None,
        side_check: HandSideCheck | None = None,
    ) -> None:
        self.path = Path(path)
        self.session, self.contract = detector_session(self.path, threads, session)
        meta = self.session.get_modelmeta().custom_metadata_map
        self.quantization = json.loads(meta.get("quantization", "null"))
        self.verifier = verifier
        self.side_check = side_check
        if threshold is None and verifier is not None and verifier.threshold is not None:
            threshold = verifier.threshold
        self.threshold = model_threshold(self.session) if threshold is None else threshold
        self.rig = rig
        self.stereo = stereo
        # decoded down to the floor of what may still become a detection: the verifier may
        # lift a candidate over the threshold, cross-view confirmation may too
        floors = [s.options.floor for s in (verifier, side_check) if s is not None]
        if verifier is not None and stereo is not None:
            floors.append(stereo.floor)
        self._floor = min(self.threshold, *floors) if floors else None
        self._cameras = [rc.camera for rc in rig]
        self._t_rig_cam = [rc.T_rig_cam for rc in rig]
        self._rotations = rig.rotations
        size = self.contract.canvas_size
        self._turns = [quarter_turns(rc.T_rig_cam) for rc in rig]
        self._to_raw = np.stack(
            [
                invert_affine(canvas_affine(rc.camera.width, rc.camera.height, t, size))
                for rc, t in zip(rig, self._turns, strict=True)
            ]
        )  # (K, 2, 3) canvas -> raw pixels, fixed per camera
        self._batch = np.zeros((len(rig), 1, size, size), np.uint8)

    def detect(
        self,
        images: Sequence[np.ndarray | None],
        cameras: Sequence[int] | None = None,
        known: Mapping[int, Sequence[np.ndarray]] | None = None,
        check_sides: bool = True,
    ):
        """Detections in the frames of the rig's cameras (``images`` in rig order; None: no
        frame). ``cameras``: the camera indices to look at (default: every camera with a frame).
        ``known``: boxes (raw px) by camera index of hands whose side is known (tracked), which
        the side check leaves alone; ``check_sides``: whether the side check (where there is
        one) runs this time.

        Returns
        -------
        (list[Detection], np.ndarray)
            The detections (score >= threshold, at most one per camera and side, boxes in raw
            pixels) and the (N, 5, G, G) maps of the canvases run (for inspection).
        """
        ks = [
            k for k in (range(len(images)) if cameras is None else cameras) if images[k] is not None
        ]
        if not ks:
            return [], np.zeros((0, self.contract.map_channels, 0, 0), np.float32)
        for i, k in enumerate(ks):
            fill_canvas(images[k], self._turns[k], self.contract.canvas_size, self._batch[i, 0])
        maps = self.session.run(None, {"frames": self._batch[: len(ks)]})[0]
        refine = propose = None
        check = self.side_check if check_sides else None
        views = [images[k] for k in ks]
        turns = [self._turns[k] for k in ks]
        if self.verifier is not None or check is not None:
            known = known or {}
            refine = partial(
                refine_candidates,
                self.verifier,
                check,
                views,
                turns,
                [self._cameras[k] for k in ks],
                self._rotations[ks],
                known=[known.get(k, ()) for k in ks],
            )
        if self.verifier is not None:
            propose = partial(self.verifier.propose, views, turns)
        scores, boxes = decode_views(
            maps,
            self._to_raw[ks],
            [self._cameras[k] for k in ks],
            [self._t_rig_cam[k] for k in ks],
            self.threshold,
            self.stereo,
            self.contract,
            self._floor,
            refine=refine,
            propose=propose,
        )
        out = []
        for i, k in enumerate(ks):
            for s, side in enumerate(self.contract.sides):
                if scores[i, s] <= 0:
                    continue
                box = tuple(map(float, boxes[i, s]))
                out.append(Detection(self.rig.names[k], side, box, float(scores[i, s])))
        return out, maps

    @property
    def turns(self) -> list[int]:
        """Each camera's quarter turns (``frames.quarter_turns``), in rig order."""
        return list(self._turns)

    def warm_up(self, runs: int = 10) -> None:
        for _ in range(runs):
            self.session.run(None, {"frames": self._batch})
            if self.verifier is not None:
                size = self.verifier.contract.patch_size
                self.verifier.verdicts(np.zeros((4, size, size), np.uint8))
