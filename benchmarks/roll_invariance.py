"""Does accuracy depend on how the cameras are mounted? The same held-out scenes rendered
through the default rig with both cameras rolled by 0, 90, 180 and 270 degrees about their
optical axes, and through a real Quest-3-like rig (1280x1024, 64 mm baseline, cameras rolled
about 90 degrees and canted down), each tracked by the model; MKPE per rig, mono and stereo.

    python benchmarks/roll_invariance.py --model direg3d/assets/direg3d_default.pt \
        --frames 600 --json benchmarks/results/roll_invariance.json

The scenes (hands, poses, lights) come from one seed and are the same for every rig (a fixed
rig leaves the random stream of the scene unchanged); what each camera sees of them differs,
so each row counts its own crops. ``ratio_to_roll0`` compares each row with the upright rig,
``quest_to_default`` the real rig with it.

``--quest-variants`` adds two rows that say where the Quest-3-like rig's difference comes from:
the same rig with its baseline widened to the default rig's (``quest3_like_default_baseline``),
and with its cameras yawed outward as far as the default rig's (``quest3_like_default_yaw``).
"""

from __future__ import annotations

import argparse
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from direg3d.geometry import Rig, default_rig
from direg3d.geometry.rig import RigCamera
from direg3d.reports import report_or_exit
from direg3d.synth.cli import SynthCommand, run
from direg3d.synth.dataset import SynthDataset
from direg3d.train.evaluate import evaluate, load_predictor

ROLLS_DEG = (0.0, 90.0, 180.0, 270.0)
QUEST_RIG = Path(__file__).resolve().parent.parent / "tests/fixtures/quest3-like-rig-1280x1024.json"


@dataclass(frozen=True)
class RollConfig:
    """What to measure: ``model`` (checkpoint or ONNX) on ``frames`` frames of ``seed`` per
    rig; the data sets go to ``keep`` (else a temporary folder)."""

    model: Path
    frames: int = 600
    seed: int = 4242
    quest_rig: Path = QUEST_RIG
    workers: int = 2
    keep: Path | None = None
    quest_variants: bool = False


def _baseline(rig: Rig) -> float:
    a, b = list(rig)[:2]
    return float(np.linalg.norm(a.T_rig_cam[:3, 3] - b.T_rig_cam[:3, 3]))


def _yaw(t_rig_cam: np.ndarray) -> float:
    """The camera's optical axis' angle about the rig's y axis (radians, + toward rig +x)."""
    z = t_rig_cam[:3, 2]
    return math.atan2(z[0], z[2])


def with_baseline(rig: Rig, baseline_m: float) -> Rig:
    """``rig`` with its camera centres moved along their offsets from the rig origin so that
    the first two are ``baseline_m`` apart."""
    scale = baseline_m / _baseline(rig)
    cams = []
    for rc in rig:
        t = rc.T_rig_cam.copy()
        t[:3, 3] *= scale
        cams.append(RigCamera(rc.name, rc.camera, t))
    return Rig(tuple(cams), f"{rig.name}-baseline{baseline_m * 1000:.0f}mm")


def with_yaws(rig: Rig, yaws: tuple[float, ...]) -> Rig:
    """``rig`` with each camera turned about the rig's y axis to the yaw (radians) given."""
    cams = []
    for rc, yaw in zip(rig, yaws, strict=True):
        a = yaw - _yaw(rc.T_rig_cam)
        turn = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        t = rc.T_rig_cam.copy()
        t[:3, :3] = turn @ t[:3, :3]
        cams.append(RigCamera(rc.name, rc.camera, t))
    return Rig(tuple(cams), f"{rig.name}-yawed")


def _row(report: dict) -> dict:
    out = {}
    for head in ("mono", "stereo"):
        if head in report:
            r = report[head]
            out[head] = {k: r[k] for k in ("mkpe_mm", "auc_0_50", "count") if k in r}
    return out


def measure(cfg: RollConfig) -> dict:
    if cfg.frames <= 0:
        raise ValueError(f"frames: expected > 0, got {cfg.frames}")
    rigs = {f"default_roll{int(r)}": default_rig().rolled(r) for r in ROLLS_DEG}
    rigs["quest3_like"] = Rig.load(cfg.quest_rig)
    if cfg.quest_variants:
        ref = default_rig()
        rigs["quest3_like_default_baseline"] = with_baseline(rigs["quest3_like"], _baseline(ref))
        rigs["quest3_like_default_yaw"] = with_yaws(
            rigs["quest3_like"], tuple(_yaw(rc.T_rig_cam) for rc in ref)
        )
    predict = load_predictor(cfg.model)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = cfg.keep or Path(tmp)
        for name, rig in rigs.items():
            rig_file = Path(root) / f"{name}.json"
            rig_file.parent.mkdir(parents=True, exist_ok=True)
            rig.save(rig_file)
            out = Path(root) / name
            if not (out / "card.json").is_file():
                run(SynthCommand(out, cfg.frames, cfg.seed, cfg.workers, 150, (rig_file,)))
            rows[name] = _row(evaluate(predict, SynthDataset(out)))
    base = rows["default_roll0"]
    for row in rows.values():
        for head in row:
            row[head]["ratio_to_roll0"] = round(row[head]["mkpe_mm"] / base[head]["mkpe_mm"], 4)
    for name in rows:
        if name.startswith("quest3_like"):
            for head in rows[name]:
                rows[name][head]["quest_to_default"] = rows[name][head].pop("ratio_to_roll0")
    return {
        "benchmark": "roll_invariance",
        "model": str(cfg.model),
        "frames": cfg.frames,
        "seed": cfg.seed,
        "rigs": rows,
        "goal": "roll 90/180/270 within 10 % of roll 0; quest3_like within 15 % of default",
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--frames", type=int, default=RollConfig.frames)
    p.add_argument("--seed", type=int, default=RollConfig.seed)
    p.add_argument("--quest-rig", type=Path, default=QUEST_RIG)
    p.add_argument("--workers", type=int, default=RollConfig.workers)
    p.add_argument("--keep", type=Path, default=None, help="keep the data sets in this folder")
    p.add_argument(
        "--quest-variants",
        action="store_true",
        help="also the Quest-3-like rig with the default rig's baseline, and with its yaw",
    )
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    cfg = RollConfig(a.model, a.frames, a.seed, a.quest_rig, a.workers, a.keep, a.quest_variants)
    report_or_exit("roll_invariance", lambda: measure(cfg), a.json)


if __name__ == "__main__":
    main()
