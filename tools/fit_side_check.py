"""Fit the side check's weights (``runtime/side_check.py``) on held-out detector frames.

    python tools/fit_side_check.py --data VAL --weights direg3d/assets/side_check.json \
        --test TEST --json benchmarks/results/side_check.json

``VAL`` and ``TEST``: ``direg3d-synth --store-frames --detector-frames`` sets of seeds never
trained on (the detector's held-out and test sets). Each frame is decoded as the runtime
decodes it, through the shipped detector and verifier; every candidate the side check would
look at is run through the hand model (``--model``, default the shipped int8 build) as a right
and as a left hand, and the candidates that match a labelled hand (IoU 0.5) give a logistic
regression of that hand's side on the candidate's own side logit and the features'
differences. The weights are written with the sha256 of the shipped hand model builds; with
``--test``, the detector's figures on ``TEST`` with and without the side check
(``direg3d-eval --detector``'s section) go to ``--json``. Choose on ``VAL``, report on ``TEST``.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from direg3d.assets import (
    DEFAULT_FP32,
    DEFAULT_INT8,
    DEFAULT_INT8_VNNI,
    shipped_detector,
    shipped_verifier,
)
from direg3d.detector.decode import box_iou, logit
from direg3d.detector.evaluate import evaluate_detector, frame_views
from direg3d.detector.frames import dataset_canvases, invert_affine
from direg3d.detector.stereo import raw_candidates
from direg3d.detector.targets import image_labels
from direg3d.detector.verify import HandVerifier
from direg3d.reports import emit_report
from direg3d.runtime.detector import detector_session
from direg3d.runtime.session import ModelSession
from direg3d.runtime.side_check import (
    LOGIT_CLIP,
    SIDE_FEATURES,
    HandSideCheck,
    SideCheckWeights,
    file_sha256,
)
from direg3d.synth.dataset import SynthDataset


@dataclass(frozen=True)
class FitConfig:
    """data: held-out frames to fit on; weights: where the fitted weights go; model: the hand
    model ONNX file; test: frames to report on (None: none); json: the report; l2: the
    regression's ridge on standardised features."""

    data: Path
    weights: Path
    model: Path = DEFAULT_INT8
    test: Path | None = None
    json: Path | None = None
    l2: float = 1e-3


def collect(check: HandSideCheck, data: SynthDataset) -> tuple[np.ndarray, np.ndarray]:
    """(X (M, 1 + 5): the candidate's side logit, features as right - as left; y (M,): 1 for a
    left hand) of the candidates the side check looks at that match a labelled hand."""
    det, contract = detector_session(shipped_detector(), 2)
    verifier = HandVerifier(shipped_verifier())
    floor = min(verifier.threshold, verifier.options.floor, check.options.floor)
    labels = image_labels(data)
    size = contract.canvas_size
    canvas, aff = dataset_canvases(data, size)
    f_n, k_n = aff.shape[:2]
    t_rig_cam = np.asarray(data["frame_T_rig_cam"])
    xs, ys = [], []
    for f in tqdm(range(f_n), desc="side features", unit="frame"):
        frames = np.asarray(canvas[f]).reshape(-1, 1, size, size)
        maps = det.run(None, {"frames": frames})[0]
        to_raw = np.stack([invert_affine(aff[f, k]) for k in range(k_n)])
        images, turns = frame_views(data, f)
        cands = verifier.refine(images, turns, raw_candidates(maps, to_raw, floor, contract))
        which = check.selected(cands)
        if not which:
            continue
        view = np.array([v for v, _ in which])
        boxes = np.stack([cands[v].box[i] for v, i in which])
        cams = [data.camera(f, k) for k in range(k_n)]
        feats = check.features(images, cams, t_rig_cam[f][:, :3, :3], view, boxes)
        for (v, i), box, ft in zip(which, boxes, feats, strict=True):
            row = f * k_n + v
            ious = [
                box_iou(box, labels.boxes_raw[row, g]) if labels.side[row, g] >= 0 else 0.0
                for g in range(2)
            ]
            g = int(np.argmax(ious))
            if ious[g] < 0.5:
                continue
            xs.append([logit(cands[v].p_left[i], LOGIT_CLIP), *(ft[0] - ft[1])])
            ys.append(float(labels.side[row, g]))
    return np.array(xs).reshape(-1, 1 + len(SIDE_FEATURES)), np.array(ys)


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float, steps: int = 5000) -> np.ndarray:
    """Weights (D + 1,) of a ridge logistic regression (gradient descent on standardised
    columns, mapped back; the last entry is the bias)."""
    mu, sd = x.mean(0), x.std(0) + 1e-9
    z = np.column_stack([(x - mu) / sd, np.ones(len(x))])
    w = np.zeros(z.shape[1])
    for _ in range(steps):
        p = 1.0 / (1.0 + np.exp(-z @ w))
        w -= 0.5 * (z.T @ (p - y) / len(y) + l2 * np.r_[w[:-1], 0.0])
    scale = w[:-1] / sd
    return np.r_[scale, w[-1] - (scale * mu).sum()]


def accuracy(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> float:
    return float(np.mean(((x @ w[:-1] + w[-1]) > 0) == (y > 0.5)))


def run(cfg: FitConfig) -> dict:
    data = SynthDataset(cfg.data)
    model = ModelSession(cfg.model, 2)
    placeholder = SideCheckWeights(1.0, (0.0,) * len(SIDE_FEATURES), 0.0)
    x, y = collect(HandSideCheck(model, placeholder), data)
    if len(y) < 50:
        raise ValueError(f"data {cfg.data}: only {len(y)} matched candidates to fit on")
    half = np.arange(len(y)) % 2 == 0
    cv = np.mean(
        [
            accuracy(x[b], y[b], fit_logistic(x[a], y[a], cfg.l2))
            for a, b in ((half, ~half), (~half, half))
        ]
    )
    w = fit_logistic(x, y, cfg.l2)
    models = tuple(
        file_sha256(p) for p in (DEFAULT_INT8, DEFAULT_INT8_VNNI, DEFAULT_FP32) if p.exists()
    )
    if cfg.model not in (DEFAULT_INT8, DEFAULT_INT8_VNNI, DEFAULT_FP32):
        models = (file_sha256(cfg.model),)
    own = float(np.mean((x[:, 0] > 0) == (y > 0.5)))
    weights = SideCheckWeights(
        float(w[0]),
        tuple(float(v) for v in w[1:-1]),
        float(w[-1]),
        models,
        f"{cfg.data.name}: {len(y)} matched candidates, side {own:.3f} by their own logit, "
        f"{cv:.3f} with the hand model (two-fold)",
    )
    weights.save(cfg.weights)
    report = {
        "data": str(cfg.data),
        "model": str(cfg.model),
        "matched_candidates": int(len(y)),
        "candidate_side_accuracy": {"own": own, "with_hand_model_two_fold": float(cv)},
        "weights": asdict(weights),
    }
    if cfg.test is not None:
        check = HandSideCheck(model, weights)
        report["test"] = evaluate_detector(
            shipped_detector(),
            SynthDataset(cfg.test),
            verifier=HandVerifier(shipped_verifier()),
            side_check=check,
        )
    return report


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--model", type=Path, default=DEFAULT_INT8)
    p.add_argument("--test", type=Path)
    p.add_argument("--json", type=Path)
    p.add_argument("--l2", type=float, default=1e-3)
    a = p.parse_args(argv)
    emit_report(run(FitConfig(a.data, a.weights, a.model, a.test, a.json, a.l2)), a.json)


if __name__ == "__main__":
    main()
