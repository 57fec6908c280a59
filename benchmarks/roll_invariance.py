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
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import dataclass
from pathlib import Path

from direg3d.geometry import Rig, default_rig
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
    for head in rows["quest3_like"]:
        rows["quest3_like"][head]["quest_to_default"] = rows["quest3_like"][head].pop(
            "ratio_to_roll0"
        )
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
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    cfg = RollConfig(a.model, a.frames, a.seed, a.quest_rig, a.workers, a.keep)
    report_or_exit("roll_invariance", lambda: measure(cfg), a.json)


if __name__ == "__main__":
    main()
