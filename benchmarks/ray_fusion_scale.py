"""Choose the ray fusion's pixel scale and the keypoint blend on held-out frames (not the test set).

    python benchmarks/ray_fusion_scale.py --model runs/stageN/last.pt --data VAL --val-fraction 1 \
        --json benchmarks/results/ray_fusion_scale.json

A 2D keypoint's pixel scale is ``spread_scale`` x the 2D head's heatmap spread
(``RayFusionSettings``); the 3D keypoints it refines are ``(1 - w) head + w layer``, the blend
of the keypoint head and the hand layer (``NetworkConfig.keypoints_param_weight``). The network
(a torch checkpoint) runs once on the validation frames (those ``direg3d-train --data TRAIN
--seed SEED`` held out, or all of a fresh set with ``--val-fraction 1``); each candidate pair
(w, scale) then blends and fuses the same outputs. The report lists mono and stereo MKPE,
root-relative MPJPE and PA-MPJPE per pair, and the pair with the lowest sum of the mono and
stereo MKPE: ``RayFusionSettings.spread_scale``'s default records the scale, the shipped
checkpoint's network config the weight (``KEYPOINTS_PARAM_WEIGHT=w tools/release.sh``).

``--oracle-sigmas 1 2 3`` also fuses the 3D heads with the true 2D keypoints plus Gaussian
noise of that many pixels per axis (any model, with or without a 2D head): how precise a 2D
head must be for the fusion to reach a given 3D error.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from direg3d.geometry.ray_fusion import RayFusionSettings
from direg3d.reports import report_or_exit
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
PARAM_WEIGHTS = (0.0, 0.25, 0.5, 0.75, 1.0)


@dataclass(frozen=True)
class ScaleConfig:
    model: Path
    data: Path
    seed: int = 7
    val_fraction: float = 0.03
    scales: tuple[float, ...] = SCALES
    param_weights: tuple[float, ...] = PARAM_WEIGHTS
    oracle_sigmas: tuple[float, ...] = ()
    json: Path | None = None


def _summary(data, crops, kv) -> dict:
    s = summarise(prediction_to_rig(data, crops, kv), truth_rig(data, crops))
    return {k: s[k] for k in ("mkpe_mm", "mpjpe_root_relative_mm", "pa_mpjpe_mm")}


def blend(extras: dict, w: float) -> tuple[np.ndarray, np.ndarray]:
    """Mono and pair keypoints ``(1 - w) head + w layer`` from a torch predictor's extras."""
    return tuple(
        (1.0 - w) * extras[f"{p}keypoints_head"] + w * extras[f"{p}keypoints_param"]
        for p in ("", "pair_")
    )


def choose(cfg: ScaleConfig) -> dict:
    if Path(cfg.model).suffix != ".pt":
        raise ValueError(f"model: expected a torch checkpoint (.pt), got {cfg.model}")
    for w in cfg.param_weights:
        if not 0.0 <= w <= 1.0:
            raise ValueError(f"param_weights: expected values in [0, 1], got {w}")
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
    report["grid"] = {}
    grid = [(w, s) for w in cfg.param_weights for s in cfg.scales]
    for w, scale in tqdm(grid, desc="weights x spread scales"):
        bk, bp = blend(extras, w)
        m, p = fuse_predictions(
            data, crops, bk, rows, bp, extras, RayFusionSettings(spread_scale=scale)
        )
        report["grid"].setdefault(str(w), {})[str(scale)] = {
            "mono": _summary(data, crops, m),
            "stereo": _summary(data, first, p),
        }

    def total(ws: tuple[float, float]) -> float:
        r = report["grid"][str(ws[0])][str(ws[1])]
        return r["mono"]["mkpe_mm"] + r["stereo"]["mkpe_mm"]

    best = min(grid, key=total)
    report["best_keypoints_param_weight"], report["best_spread_scale"] = map(float, best)
    return report


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--val-fraction", type=float, default=0.03)
    p.add_argument("--scales", type=float, nargs="+", default=list(SCALES))
    p.add_argument("--param-weights", type=float, nargs="+", default=list(PARAM_WEIGHTS))
    p.add_argument("--oracle-sigmas", type=float, nargs="*", default=[])
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    cfg = ScaleConfig(
        a.model,
        a.data,
        a.seed,
        a.val_fraction,
        tuple(a.scales),
        tuple(a.param_weights),
        tuple(a.oracle_sigmas),
        a.json,
    )
    report_or_exit("ray_fusion_scale", lambda: choose(cfg), cfg.json)


if __name__ == "__main__":
    main()
