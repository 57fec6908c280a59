"""The detector's figures on a data set made with ``direg3d-synth --detector-frames``: the
stored canvases through the runtime's own session (``runtime/detector.py``), decoded as the
runtime decodes them; ``direg3d-eval --detector [PATH]`` writes them as the ``"detector"``
section. Each frame is decoded as the runtime decodes it, its views' candidates confirmed across
cameras with the frame's own stored rig (``detector/stereo.py``); the figures of each camera
alone stand beside them. Besides the pooled figures, recall by wrist distance, so that a miss
can be traced to far hands."""

from __future__ import annotations

from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from direg3d.detector.frames import dataset_canvases, invert_affine, quarter_turns
from direg3d.detector.metrics import detection_report, match
from direg3d.detector.stereo import StereoOptions, decode_views
from direg3d.detector.targets import image_labels
from direg3d.detector.verify import HandVerifier

if TYPE_CHECKING:
    from direg3d.runtime.side_check import HandSideCheck

#: wrist distance bins (m) of the recall table, as the hand model's eval
DISTANCE_BINS_M = (0.0, 0.2, 0.35, 0.5, 0.7, 1.0, 10.0)


#: candidates are decoded down to this score for the precision-recall curve
AP_FLOOR = 0.05


def frame_views(data, f: int) -> tuple[list[np.ndarray], list[int]]:
    """The raw images (h, w) uint8 of frame ``f``'s views (``direg3d-synth --store-frames``)
    and their quarter turns: what the hand verifier cuts its patches from."""
    if "frame_images" not in data.arrays:
        raise ValueError(
            f"data {data.root}: no raw frames, which the hand verifier needs; generate it with "
            "direg3d-synth --store-frames --detector-frames"
        )
    cams = np.asarray(data["frame_cameras"][f])
    frames = np.asarray(data["frame_images"][f])
    images = [frames[k, : int(c[9]), : int(c[8])] for k, c in enumerate(cams)]
    turns = [quarter_turns(t) for t in np.asarray(data["frame_T_rig_cam"][f])]
    return images, turns


def detector_maps(session, canvas, frames: int = 32) -> np.ndarray:
    """Maps (F x K, 5, G, G) of the detector ``session`` on a data set's canvases ``canvas``
    (F, K, S, S) uint8, indexable by frame (``frames.dataset_canvases``), ``frames`` frames a
    run."""
    size = canvas.shape[-1]
    return np.concatenate([
        session.run(None, {"frames": np.asarray(canvas[s : s + frames]).reshape(-1, 1, size, size)})[0]
        for s in range(0, canvas.shape[0], frames)
    ])  # fmt: skip


def decode_dataset(
    maps: np.ndarray,
    data,
    stereo: StereoOptions | None,
    floor: float = AP_FLOOR,
    verifier: HandVerifier | None = None,
    side_check: HandSideCheck | None = None,
    affine: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Maps (F x K, 5, G, G) of every canvas of a ``SynthDataset`` (frame-major) -> (scores
    (F x K, 2), boxes (F x K, 2, 4) raw pixels), decoded frame by frame as the runtime does
    (``stereo.decode_views``, with each frame's stored cameras and T_rig_cam, and ``verifier``'s
    refinement, then ``side_check``'s, on the frame's raw images where given), every candidate
    down to ``floor`` kept (threshold them after). ``affine`` (F, K, 2, 3): raw -> canvas of the
    canvases the maps are of (None: the stored ones', ``frames.dataset_canvases``)."""
    if affine is None:
        affine = np.asarray(data["frame_detector_affine"])  # (F, K, 2, 3)
    f_n, k_n = affine.shape[:2]
    t_rig_cam = np.asarray(data["frame_T_rig_cam"])
    maps = np.asarray(maps).reshape(f_n, k_n, *maps.shape[1:])
    scores = np.zeros((f_n, k_n, 2))
    boxes = np.full((f_n, k_n, 2, 4), np.nan)
    for f in range(f_n):
        views = [data.camera(f, k) for k in range(k_n)]
        cams = views if stereo is not None else [None] * k_n
        to_raw = np.stack([invert_affine(affine[f, k]) for k in range(k_n)])
        refine = propose = None
        if verifier is not None or side_check is not None:
            from direg3d.runtime.detector import refine_candidates

            images, turns = frame_views(data, f)
            refine = partial(
                refine_candidates,
                verifier,
                side_check,
                images,
                turns,
                views,
                t_rig_cam[f, :, :3, :3],
            )
            if verifier is not None:
                propose = partial(verifier.propose, images, turns)
        scores[f], boxes[f] = decode_views(
            maps[f], to_raw, cams, t_rig_cam[f], floor, stereo, refine=refine, propose=propose
        )
    return scores.reshape(-1, 2), boxes.reshape(-1, 2, 4)


def evaluate_detector(
    path: Path,
    data,
    threads: int = 2,
    threshold: float | None = None,
    picture: Path | None = None,
    stereo: StereoOptions | None = None,
    verifier: HandVerifier | None = None,
    side_check: HandSideCheck | None = None,
) -> dict:
    """The detection figures (``detector/metrics.py``) of the detector file ``path`` on the
    ``SynthDataset`` ``data``, at ``threshold`` (None: the model's own), decoded with
    ``stereo`` (None: the runtime's default ``StereoOptions()``), and under ``each_camera_alone``
    the same without cross-view confirmation; ``picture``: also a PNG of the first frames with
    hands (``detector/picture.py``); ``verifier``: the hand verifier's refinement too (the
    data set then needs its raw frames), at its own threshold unless ``threshold`` is given;
    ``side_check``: the hand model's side evidence after it (``runtime/side_check.py``), with
    the figures without it under ``without_side_check``."""
    from direg3d.runtime.detector import detector_session, model_threshold

    session, contract = detector_session(Path(path), threads)
    meta = session.get_modelmeta().custom_metadata_map
    if threshold is None:
        threshold = model_threshold(session)
        if verifier is not None and verifier.threshold is not None:
            threshold = verifier.threshold
    labels = image_labels(data)
    size = contract.canvas_size
    canvas, frame_affine = dataset_canvases(data, size)
    maps = detector_maps(session, canvas)
    affine = frame_affine.reshape(-1, 2, 3)
    stereo = stereo or StereoOptions()
    decode = partial(decode_dataset, maps, data, affine=frame_affine)
    scores, boxes = decode(stereo, verifier=verifier, side_check=side_check)
    rep = {"model": str(path), **detection_report(scores, boxes, labels, threshold)}
    if verifier is not None:
        rep["verifier"] = {"model": str(verifier.path), "options": asdict(verifier.options)}
    rep["build"] = "fp32" if meta.get("quantization", "null") == "null" else "int8"
    rep["stereo"] = asdict(stereo)
    keep = ("recall_iou50", "precision_iou50", "ap50", "side_accuracy")
    keep = keep + ("false_hands_per_1000_empty_frames",)
    if side_check is not None:
        rep["side_check"] = {
            "model": str(side_check.model.path),
            "options": asdict(side_check.options),
            "weights": asdict(side_check.weights),
        }
        plain = detection_report(*decode(stereo, verifier=verifier), labels, threshold)
        rep["without_side_check"] = {k: plain[k] for k in keep}
    alone = detection_report(
        *decode(None, verifier=verifier, side_check=side_check),
        labels,
        threshold,
    )
    rep["each_camera_alone"] = {k: alone[k] for k in keep}
    # recall by wrist distance: a labelled hand is found when a detection above the threshold
    # matched it (either side)
    outcome, matched = match(scores, boxes, labels)
    found = np.zeros(labels.side.shape, bool)
    rows, slots = np.nonzero((outcome >= 1) & (scores >= threshold))
    found[rows, matched[rows, slots]] = True
    k_n = canvas.shape[1]
    hf, hs = np.asarray(data["hand_frame"]), np.asarray(data["hand_side"])
    wrist = np.linalg.norm(np.asarray(data["hand_keypoints_rig"])[:, 0], axis=1)
    dist = np.full(labels.side.shape, np.nan)
    for k in range(k_n):
        dist[hf * k_n + k, hs] = wrist
    table = []
    for lo, hi in zip(DISTANCE_BINS_M[:-1], DISTANCE_BINS_M[1:], strict=True):
        req = labels.required & (dist >= lo) & (dist < hi)
        n = int(req.sum())
        hit = int((req & found).sum())
        table.append({"low": lo, "high": hi, "count": n, "recall": hit / n if n else None})
    rep["recall_by_distance_m"] = table
    if picture is not None:
        from direg3d.detector.picture import draw_detections

        shown = np.flatnonzero((labels.side >= 0).any(1))[:24]
        flat = canvas[: int(labels.frame[shown[-1]]) + 1] if len(shown) else canvas[:1]
        flat = np.asarray(flat).reshape(-1, size, size)
        keep = scores * (scores >= threshold)
        draw_detections(
            flat[shown], affine[shown], labels.take(shown), keep[shown], boxes[shown], picture
        )
        rep["picture"] = str(picture)
    return rep
