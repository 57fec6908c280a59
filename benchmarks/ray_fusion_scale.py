"""Choose the ray fusion's pixel scale on held-out training frames (not the test set).

    python benchmarks/ray_fusion_scale.py --model runs/stageN/last.pt --data TRAIN --seed 7 \
        --json benchmarks/results/ray_fusion_scale.json

A 2D keypoint's pixel scale is ``spread_scale`` x the 2D head's heatmap spread
(``RayFusionSettings``). The network runs once on the validation frames that
``direg3d-train --data TRAIN --seed SEED`` held out; each candidate scale then fuses the same
outputs. The report lists mono and stereo MKPE and root-relative MPJPE per scale, and the scale
with the lowest sum of the mono and stereo MKPE, which ``RayFusionSettings.spread_scale``'s
default records.

``--oracle-sigmas 1 2 3`` also fuses the 3D heads with the true 2D keypoints plus Gaussian
noise of that many pixels per axis (any model, with or without a 2D head): how precise a 2D
head must be for the fusion to reach a given 3D error.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from direg3d.geometry.ray_fusion import RayFusionSettings
from direg3d.synth.dataset import SynthDataset
from direg3d.train.evaluate import (
    fuse_predictions,
    keypoints_2d_report,
    load_predictor,
    prediction_to_rig,
    run_predictor,
    truth_rig,
)
from direg3d.train.loop import split_validation
from direg3d.train.metrics import summarise

SCALES = (0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0, 5.6)


@dataclass(frozen=True)
class ScaleConfig:
    model: Path
    data: Path
    seed: int = 7
    val_fraction: float = 0.03
    scales: tuple[float, ...] = SCALES
    oracle_sigmas: tuple[float, ...] = ()
    json: Path | None = None


def _summary(data, crops, kv) -> dict:
    s = summarise(prediction_to_rig(data, crops, kv), truth_rig(data, crops))
    return {k: s[k] for k in ("mkpe_mm", "mpjpe_root_relative_mm", "pa_mpjpe_mm")}


def choose(cfg: ScaleConfig) -> dict:
    data = SynthDataset(cfg.data)
    _, val = split_validation(data, cfg.val_fraction, cfg.seed)
    crops, kv, rows, pkv, extras = run_predictor(load_predictor(cfg.model), data, val, 64, True)
    has_2d = "keypoints_2d" in extras
    if not has_2d and not cfg.oracle_sigmas:
        raise ValueError(f"model: {cfg.model} has no 2D head (NetworkConfig.keypoints_2d)")
    first = np.asarray(data["pair_crops"])[rows, 0]
    report: dict = {
        "model": str(cfg.model),
        "data": str(cfg.data),
        "seed": cfg.seed,
        "val_crops": int(len(crops)),
        "val_pairs": int(len(rows)),
        "regressed": {"mono": _summary(data, crops, kv), "stereo": _summary(data, first, pkv)},
    }
    if cfg.oracle_sigmas:
        report["oracle"] = {}
        rng = np.random.default_rng(cfg.seed)
        truth = np.asarray(data["crop_keypoints_2d"])[crops].astype(np.float64)
        for sigma in cfg.oracle_sigmas:
            noisy = {
                **extras,
                "keypoints_2d": truth + rng.normal(0.0, sigma, truth.shape),
                "keypoints_2d_spread": np.full(truth.shape[:2], sigma),
            }
            settings = RayFusionSettings(spread_scale=1.0)  # the scale is the noise itself
            m, p = fuse_predictions(data, crops, kv, rows, pkv, noisy, settings)
            report["oracle"][str(sigma)] = {
                "mono": _summary(data, crops, m),
                "stereo": _summary(data, first, p),
            }
    if not has_2d:
        return report
    report["keypoints_2d"] = keypoints_2d_report(data, crops, extras["keypoints_2d"])
    report["scales"] = {}
    for scale in tqdm(cfg.scales, desc="spread scales"):
        settings = RayFusionSettings(spread_scale=scale)
        m, p = fuse_predictions(data, crops, kv, rows, pkv, extras, settings)
        report["scales"][str(scale)] = {
            "mono": _summary(data, crops, m),
            "stereo": _summary(data, first, p),
        }
    report["best_spread_scale"] = float(
        min(
            cfg.scales,
            key=lambda s: sum(report["scales"][str(s)][h]["mkpe_mm"] for h in ("mono", "stereo")),
        )
    )
    return report


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--val-fraction", type=float, default=0.03)
    p.add_argument("--scales", type=float, nargs="+", default=list(SCALES))
    p.add_argument("--oracle-sigmas", type=float, nargs="*", default=[])
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    cfg = ScaleConfig(
        a.model, a.data, a.seed, a.val_fraction, tuple(a.scales), tuple(a.oracle_sigmas), a.json
    )
    try:
        report = choose(cfg)
    except ValueError as exc:
        raise SystemExit(f"ray_fusion_scale: {exc}") from None
    text = json.dumps(report, indent=1)
    if cfg.json:
        cfg.json.parent.mkdir(parents=True, exist_ok=True)
        cfg.json.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
