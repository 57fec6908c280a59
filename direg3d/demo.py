"""``direg3d-demo``: the README's main job.

Renders a synthetic stereo sequence of two moving hands with the default rig (or ``--rig FILE``,
your headset's), tracks it with ``HandTracker`` from the frames alone (the shipped int8 model and
the built-in hand detector, which runs where the tracker has no hand: detection-free tracking
does the rest), prints MKPE,
missed hand-frames, the detector's figures and latency, and writes a PNG strip of both views
with predicted (red) and true (green) skeletons and the detector's boxes (magenta).
``--boxes simulated`` passes boxes simulated from the true masks instead (a detector that
misses 30 % of them), for comparison; ``--json F`` writes the summary to F.

A hand-frame is missed when at least one camera sees the hand (as much as the detector must
find, ``detector/targets.py``) and the tracker gives no result for its side; a tracked
hand-frame is on the other hand when its keypoints lie nearer the other side's true hand than
its own (a side swapped, or both tracks on one hand): its error counts in MKPE as it is.

One sequence's MKPE swings by several millimetres with its two hands' sizes and poses; with
``--sequences N`` the demo tracks N sequences (seeds ``seed`` .. ``seed + N - 1``, a fresh
tracker for each) and prints the MKPE over all of them beside each sequence's own. The
picture always shows the first sequence.

With ``--mono-from F`` the second camera's frames are withheld from the fraction F of each
sequence on (a camera that drops out, or hands that leave its view), so the hands are tracked
mono from then on; the tracker's mono scale, learnt from the stereo frames before
(``runtime/scale.py``), is what keeps their depth, and ``--no-mono-scale`` turns it off to show
what it is worth.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from direg3d.configfile import from_namespace
from direg3d.geometry import Rig, default_rig


@dataclass(frozen=True)
class DemoConfig:
    """Options of ``direg3d-demo``."""

    out: Path = Path("out/demo")
    frames: int = 60
    seed: int = 3
    model: Path | None = None
    fps: float = 30.0
    strip: int = 4
    sequences: int = 1
    mono_from: float = 1.0  # fraction of each sequence after which camera 2 is withheld
    mono_scale: bool = True  # the tracker's online mono scale calibration
    boxes: str = "detector"  # "detector": the built-in detector; "simulated": from the masks
    detector: Path | None = None  # detector ONNX (default: the shipped int8 build)
    detector_threshold: float | None = None  # None: the detector's own (in its metadata)
    unconfirmed_frames: int | None = None  # None: DetectorOptions' default
    hold_occluded: int | None = None  # None: DetectorOptions' default
    detector_stereo: bool = True  # the detector's cross-view confirmation (detector/stereo.py)
    #: the hand verifier ONNX ("shipped": the shipped int8 build where one ships; "none": none)
    verifier: str = "shipped"
    verify_tracks: bool = False  # DetectorOptions.verify_tracks
    side_check: bool = True  # DetectorOptions.side_check
    rig: Path | None = None  # the rig rendered and tracked (JSON or Kalibr camchain; default rig)
    json: Path | None = None  # also write the summary here

    def __post_init__(self) -> None:
        if not 0 <= self.mono_from <= 1:
            raise ValueError(f"mono_from: expected a fraction in [0, 1], got {self.mono_from}")
        if self.frames < 2:
            raise ValueError(f"frames: expected >= 2, got {self.frames}")
        if self.sequences < 1:
            raise ValueError(f"sequences: expected >= 1, got {self.sequences}")
        if self.detector_threshold is not None and not 0 < self.detector_threshold < 1:
            raise ValueError(
                f"detector_threshold: expected in (0, 1), got {self.detector_threshold!r}"
            )
        if self.unconfirmed_frames is not None and self.unconfirmed_frames < 0:
            raise ValueError(
                f"unconfirmed_frames: expected a whole number >= 0, got {self.unconfirmed_frames}"
            )
        if self.hold_occluded is not None and self.hold_occluded < 0:
            raise ValueError(
                f"hold_occluded: expected a whole number >= 0, got {self.hold_occluded}"
            )
        if self.verifier not in ("shipped", "none") and not Path(self.verifier).is_file():
            raise ValueError(
                f"verifier: expected 'shipped', 'none' or a file, got {self.verifier!r}"
            )
        if self.boxes not in ("detector", "simulated"):
            raise ValueError(f"boxes: expected 'detector' or 'simulated', got {self.boxes!r}")


def _track_sequence(config: DemoConfig, tracker, model, seed: int, picture: bool) -> dict:
    """Render and track one sequence; per-hand-frame errors (mm), timings and picture rows."""
    from direg3d.detector.metrics import detections_to_arrays
    from direg3d.detector.targets import labels_from_views
    from direg3d.handmodel import BONES
    from direg3d.runtime import Detection
    from direg3d.synth.scene import DetectorSimulation
    from direg3d.synth.sequence import render_sequence

    rng = np.random.default_rng(seed)
    rig = tracker.options.rig
    # a detector that misses 30 % of the time: detection-free tracking fills those frames
    detector = DetectorSimulation(miss_p=0.3, truncate_p=0.0)
    out = {"mono": [], "stereo": [], "latency": [], "pre_post": [], "lost": 0, "tracking": 0}
    out["shed"] = 0  # frames the latency budget shed work on
    out["other_hand"] = 0
    out["held"] = []  # errors of the hand-frames held under the other hand (mm)
    out.update(visible=0, from_detector=0, labels=[], scores=[], boxes=[], detector_ms=[])
    shots = []
    keep = set(np.linspace(0, config.frames - 1, config.strip).round().astype(int))
    withheld = rig.names[1] if len(rig) > 1 else None
    mono_start = int(round(config.mono_from * config.frames))
    # one scene (lights, skins, background, forearms) while the hands move
    for f, (hands, views) in enumerate(render_sequence(rig, model, rng, seed, config.frames)):
        frames = {rc.name: v.image for rc, v in zip(rig, views, strict=True)}
        dets = []
        for rc, view in zip(rig, views, strict=True):
            for h, hand in enumerate(hands):
                box = detector.detect(rng, view.hand_id == h)
                if box is not None:
                    dets.append(Detection(rc.name, hand.side, tuple(box), 0.9))
        if f >= mono_start and withheld is not None:
            frames.pop(withheld)
            dets = [d for d in dets if d.camera != withheld]
        cams = [rc.camera for rc in rig]
        labels = labels_from_views(views, [h.side for h in hands], cams)
        given = [k for k, rc in enumerate(rig) if rc.name in frames]
        res = tracker.track(frames, dets if config.boxes == "simulated" else None, f / config.fps)
        seen = {h.side for h in hands if labels.required[given, int(h.side == "left")].any()}
        tracked = {h.side for h in res.hands}
        out["visible"] += len(seen)
        out["lost"] += len(seen - tracked)
        out["from_detector"] += sum(h.from_detector for h in res.hands)
        if res.detector_ran:
            scores, boxes = detections_to_arrays(res.detections, list(rig.names))
            ran = [rig.index(name) for name in res.detector_cameras]
            out["labels"].append(labels.take(ran))
            out["scores"].append(scores[ran])
            out["boxes"].append(boxes[ran])
            out["detector_ms"].append(res.timings.detector_ms)
        out["latency"].append(res.timings.total_ms)
        out["shed"] += res.timings.shed_level > 0
        out["pre_post"].append(res.timings.preprocess_ms + res.timings.postprocess_ms)
        out["tracking"] += sum(not h.from_detection for h in res.hands)
        for hr in res.hands:
            gt = next(h for h in hands if h.side == hr.side).keypoints
            e = 1000 * np.linalg.norm(hr.keypoints - gt, axis=1).mean()
            out["stereo" if hr.stereo else "mono"].append(float(e))
            if hr.occluded:
                out["held"].append(float(e))
            other = next(h for h in hands if h.side != hr.side).keypoints
            out["other_hand"] += int(1000 * np.linalg.norm(hr.keypoints - other, axis=1).mean() < e)
        if picture and f in keep:
            panels = []
            for rc, view in zip(rig, views, strict=True):
                img = cv2.cvtColor(view.image, cv2.COLOR_GRAY2BGR)
                for hand in hands:
                    _draw(img, rc, hand.keypoints, (60, 220, 60), BONES)
                for hr in res.hands:
                    _draw(img, rc, hr.keypoints, (40, 40, 255), BONES)
                for d in res.detections:
                    if d.camera == rc.name:
                        x0, y0, x1, y1 = np.round(d.box).astype(int)
                        cv2.rectangle(img, (x0, y0), (x1, y1), (255, 0, 255), 1)
                        label = f"{d.side[0].upper()} {d.score:.2f}"
                        cv2.putText(img, label, (x0, y0 - 3), 0, 0.45, (255, 0, 255), 1)
                cv2.putText(img, f"frame {f} {rc.name}", (8, 22), 0, 0.6, (255, 255, 255), 1)
                panels.append(img)
            shots.append(np.concatenate(panels, axis=1))
    out["shots"] = shots
    return out


def _detector_figures(runs: list[dict]) -> dict | None:
    """The detector's figures over every frame it ran on (``detector/metrics.py``)."""
    from direg3d.detector.metrics import detection_report
    from direg3d.detector.targets import concat_labels

    parts = [lab for r in runs for lab in r["labels"]]
    if not parts:
        return None
    labels = concat_labels(parts)
    scores = np.concatenate([s for r in runs for s in r["scores"]])
    boxes = np.concatenate([b for r in runs for b in r["boxes"]])
    rep = detection_report(scores, boxes, labels, 0.0)
    ms = [m for r in runs for m in r["detector_ms"]]
    keep = ("recall_iou50", "precision_iou50", "side_accuracy", "required_hands", "false_hands")
    out = {k: rep[k] for k in keep}
    out["frames_run"] = len(parts)
    out["detector_ms_p50"] = round(float(np.median(ms)), 3)
    return out


def _mean(errors: list[float]) -> float | None:
    return round(float(np.mean(errors)), 2) if errors else None


def run(config: DemoConfig) -> dict:
    """Track ``config.sequences`` sequences; the summary that ``direg3d-demo`` prints.

    Returns
    -------
    dict
        ``mkpe_mm``, ``mkpe_mono_mm``, ``mkpe_stereo_mm`` (mm, rig frame, mean over every tracked
        hand-frame of every sequence; None where no hand-frame of that kind), hand-frame counts
        (visible, missed, on the other hand: module docstring),
        4-crop frame latency percentiles (ms, the first 5 frames of each sequence left out as
        warm-up), ``per_sequence`` (seed and MKPE of each) and the picture's path.
    """
    from direg3d.handmodel import HandModel
    from direg3d.runtime import HandTracker, HandTrackerOptions, MonoScaleSettings

    rig = default_rig() if config.rig is None else Rig.read(config.rig)
    model = HandModel.default()
    from direg3d.runtime.detector import DetectorOptions

    detector = DetectorOptions(mode="auto" if config.boxes == "detector" else "off")
    if config.detector is not None:
        detector = replace(detector, model_path=config.detector)
    if config.detector_threshold is not None:
        detector = replace(detector, threshold=config.detector_threshold)
    if config.unconfirmed_frames is not None:
        detector = replace(detector, unconfirmed_frames=config.unconfirmed_frames)
    if config.hold_occluded is not None:
        detector = replace(detector, hold_occluded=config.hold_occluded)
    if not config.detector_stereo:
        detector = replace(detector, stereo=None)
    if config.verify_tracks:
        detector = replace(detector, verify_tracks=True)
    if not config.side_check:
        detector = replace(detector, side_check=False)
    if config.verifier != "shipped":
        detector = replace(
            detector, verifier_path=None if config.verifier == "none" else Path(config.verifier)
        )
    opts = HandTrackerOptions(
        rig=rig, mono_scale=MonoScaleSettings(enabled=config.mono_scale), detector=detector
    )
    if config.model is not None:
        opts = replace(opts, model_path=config.model)
    runs = []
    with warnings.catch_warnings():
        # the summary counts the frames shed (frames_shed): the tracker's warning of its first
        # shed would otherwise come once per sequence, and at the default 60 frames it comes
        # on the last frame, before a shed that no frame then runs at
        warnings.filterwarnings("ignore", "latency budget", RuntimeWarning)
        for s in range(config.sequences):
            # a fresh tracker per sequence (tracks, filters and latency budget): sequence k of N
            # gives what a run of its own with seed + k gives
            with HandTracker.create(opts) as tracker:
                runs.append(_track_sequence(config, tracker, model, config.seed + s, s == 0))
    config.out.mkdir(parents=True, exist_ok=True)
    path = config.out / "demo.png"
    strip = np.concatenate(runs[0]["shots"], axis=0)
    cv2.imwrite(
        str(path),
        cv2.resize(strip, (strip.shape[1] // 2, strip.shape[0] // 2), interpolation=cv2.INTER_AREA),
    )
    lat = np.concatenate([r["latency"][5:] or r["latency"] for r in runs])
    mono = [e for r in runs for e in r["mono"]]
    stereo = [e for r in runs for e in r["stereo"]]
    summary = {
        "frames": config.frames,
        "sequences": config.sequences,
        "rig": rig.name,
        "model": str(tracker.options.model_path),
        "mono_from": config.mono_from,
        "mono_scale": config.mono_scale,
        "hands_tracked": len(mono) + len(stereo),
        "hands_tracked_mono": len(mono),
        "boxes": config.boxes,
        "detector_stereo": config.boxes == "detector" and config.detector_stereo,
        "verifier": None
        if tracker.detector is None or tracker.detector.verifier is None
        else str(tracker.detector.verifier.path),
        "verify_tracks": config.verify_tracks,
        "side_check": tracker.detector is not None and tracker.detector.side_check is not None,
        "hand_frames_visible": sum(r["visible"] for r in runs),
        "hand_frames_missed": sum(r["lost"] for r in runs),
        "hand_frames_missed_share": round(
            sum(r["lost"] for r in runs) / max(1, sum(r["visible"] for r in runs)), 4
        ),
        "hand_frames_on_other_hand": sum(r["other_hand"] for r in runs),
        "hand_frames_held_occluded": sum(len(r["held"]) for r in runs),
        "mkpe_held_occluded_mm": _mean([e for r in runs for e in r["held"]]),
        "hand_frames_from_detector": sum(r["from_detector"] for r in runs),
        "hand_frames_from_tracking_only": sum(r["tracking"] for r in runs),
        "mkpe_mm": _mean(mono + stereo),
        "mkpe_mono_mm": _mean(mono),
        "mkpe_stereo_mm": _mean(stereo),
        "latency_ms": {
            "p50": round(float(np.median(lat)), 2),
            "p99": round(float(np.percentile(lat, 99)), 2),
        },
        "latency_budget_ms": tracker.options.budget.budget_ms,
        "frames_shed": sum(r["shed"] for r in runs),
        "pre_plus_post_ms_p50": round(
            float(np.median([p for r in runs for p in r["pre_post"]])), 3
        ),
        "picture": str(path),
        "detector": _detector_figures(runs) if config.boxes == "detector" else None,
    }
    if config.sequences > 1:
        summary["per_sequence"] = [
            {
                "seed": config.seed + s,
                "mkpe_mm": _mean(r["mono"] + r["stereo"]),
                "mkpe_mono_mm": _mean(r["mono"]),
            }
            for s, r in enumerate(runs)
        ]
    if config.json is not None:
        config.json.parent.mkdir(parents=True, exist_ok=True)
        config.json.write_text(json.dumps(summary, indent=1))
    return summary


def _draw(img, rc, kps_rig, colour, bones) -> None:
    pix, valid = rc.camera.project(rc.rig_to_camera(kps_rig))
    for b in bones:
        if valid[b.parent] and valid[b.child]:
            a = tuple(np.round(pix[b.parent]).astype(int))
            c = tuple(np.round(pix[b.child]).astype(int))
            cv2.line(img, a, c, colour, 2, cv2.LINE_AA)


def main(argv: list[str] | None = None) -> None:
    d = DemoConfig()
    p = argparse.ArgumentParser(prog="direg3d-demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=d.out)
    p.add_argument("--frames", type=int, default=d.frames)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument(
        "--model", type=Path, default=None, help="ONNX model (default: the shipped int8 build)"
    )
    p.add_argument(
        "--sequences",
        type=int,
        default=d.sequences,
        help="sequences to track (seeds seed, seed+1, ...); MKPE is over all of them",
    )
    p.add_argument(
        "--mono-from",
        type=float,
        default=d.mono_from,
        help="withhold the second camera from this fraction of each sequence on (mono tracking)",
    )
    p.add_argument(
        "--no-mono-scale",
        action="store_true",
        help="turn off the tracker's mono scale learnt from stereo frames",
    )
    p.add_argument(
        "--boxes",
        choices=("detector", "simulated"),
        default=d.boxes,
        help="hand boxes from the built-in detector (default) or simulated from the true masks",
    )
    p.add_argument(
        "--detector", type=Path, default=None, help="detector ONNX (default: the shipped int8)"
    )
    p.add_argument(
        "--detector-threshold",
        type=float,
        default=None,
        help="the detector's score threshold (default: the one in the detector file)",
    )
    p.add_argument(
        "--unconfirmed-frames",
        type=int,
        default=None,
        help="drop a track the detector has not boxed for this many runs (default: the "
        "tracker's, DetectorOptions.unconfirmed_frames; 0: never)",
    )
    p.add_argument(
        "--hold-occluded",
        type=int,
        default=None,
        help="hold a tracked hand under the other one at its last result for at most this "
        "many frames (default: the tracker's, DetectorOptions.hold_occluded; 0: never)",
    )
    p.add_argument(
        "--no-detector-stereo",
        action="store_true",
        help="the detector looks at each camera alone (no cross-view confirmation)",
    )
    p.add_argument(
        "--verifier",
        default=d.verifier,
        help="the hand verifier: 'shipped' (default, where one ships), 'none', or its ONNX file",
    )
    p.add_argument(
        "--verify-tracks",
        action="store_true",
        help="the verifier looks at the predicted boxes of tracked hands the detector did not "
        "box (DetectorOptions.verify_tracks)",
    )
    p.add_argument(
        "--no-side-check",
        action="store_true",
        help="a new hand's side from the detector alone, without the hand model's side check "
        "(DetectorOptions.side_check)",
    )
    p.add_argument(
        "--rig",
        type=Path,
        default=None,
        help="render and track through this rig (direg3d JSON or Kalibr camchain; default: the "
        "default rig)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the summary to this file")
    a = p.parse_args(argv)
    try:
        cfg = from_namespace(
            DemoConfig,
            a,
            mono_scale=not a.no_mono_scale,
            detector_stereo=not a.no_detector_stereo,
            verify_tracks=a.verify_tracks,
            side_check=not a.no_side_check,
        )
    except ValueError as exc:  # the config names the option; the CLI adds the dashes
        name, _, why = str(exc).partition(":")
        p.error(f"--{name.replace('_', '-')}:{why}")
    try:
        summary = run(cfg)
    except ValueError as exc:  # a missing or unreadable model names itself
        raise SystemExit(f"direg3d-demo: {exc}") from None
    print(json.dumps(summary, indent=1))
    if summary["frames_shed"]:
        print(
            f"direg3d-demo: the latency budget ({summary['latency_budget_ms']:g} ms) shed work on "
            f"{summary['frames_shed']} of {summary['frames'] * summary['sequences']} frames "
            "(runtime/budget.py says what); the figures above include them",
            file=sys.stderr,
        )


if __name__ == "__main__":
    main()
