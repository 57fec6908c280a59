"""Compare checkpoints on the validation frames of a training data set (the release decision).

    python tools/val_compare.py --data TRAIN --seed 7 \
        --model previous=PREV.pt --model candidate=runs/stageN/last.pt --json OUT.json

The frames are the ones ``direg3d-train --data TRAIN --seed SEED --val-fraction F`` held out
(the same random draw), so a candidate trained on TRAIN never saw them; a previous model that
never read TRAIN did not either. The candidate is worth shipping when it is better on both
heads: the script exits 0 then, 3 otherwise (1 stays a crash's), so a release script can
wait on it. The test set stays for reporting and is not used to choose.

A candidate trained with another ``--seed`` drew other validation frames and trained on most of
the previous model's: compare them on a fresh set instead, made with a seed no stage used, all
of it held out (``--data FRESH --val-fraction 1.0``), as stage 14's release did with
``direg3d-synth --frames 2000 --seed 4141 --frames-per-shard 250``.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from direg3d.reports import emit_report
from direg3d.synth.dataset import SynthDataset
from direg3d.train.evaluate import evaluate, load_predictor
from direg3d.train.loop import split_validation

KEYS = ("mkpe_mm", "auc_0_50", "mpjpe_root_relative_mm")


@dataclass(frozen=True)
class CompareConfig:
    """What to compare.

    Attributes
    ----------
    data : Path
        The ``direg3d-synth`` data set the candidate was trained on.
    models : tuple[tuple[str, Path], ...]
        (name, checkpoint) pairs; the first is the baseline, the last the candidate.
    seed, val_fraction : int, float
        The training run's ``--seed`` and ``--val-fraction``.
    json : Path | None
        Where to write the report.
    """

    data: Path
    models: tuple[tuple[str, Path], ...]
    seed: int = 7
    val_fraction: float = 0.03
    json: Path | None = None

    def __post_init__(self) -> None:
        if len(self.models) < 2:
            raise ValueError(f"model: expected at least 2 NAME=PATH, got {len(self.models)}")


def compare(cfg: CompareConfig) -> dict:
    """Eval of each model on the validation frames; ``ship`` when the last beats the first."""
    data = SynthDataset(cfg.data)
    _, val = split_validation(data, cfg.val_fraction, cfg.seed)
    report: dict = {"data": str(cfg.data), "seed": cfg.seed, "val_crops": int(len(val))}
    for name, path in cfg.models:
        rep = evaluate(load_predictor(path), data, val)
        report[name] = {
            "model": str(path),
            **{h: {k: rep[h][k] for k in KEYS} for h in ("mono", "stereo") if h in rep},
        }
    base, cand = report[cfg.models[0][0]], report[cfg.models[-1][0]]
    report["ship"] = all(cand[h]["mkpe_mm"] < base[h]["mkpe_mm"] for h in ("mono", "stereo"))
    return report


def _model(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=PATH, got {text!r}")
    return name, Path(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--model", type=_model, action="append", required=True, help="NAME=PATH")
    p.add_argument("--seed", type=int, default=CompareConfig.seed)
    p.add_argument("--val-fraction", type=float, default=CompareConfig.val_fraction)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    cfg = CompareConfig(a.data, tuple(a.model), a.seed, a.val_fraction, a.json)
    report = compare(cfg)
    emit_report(report, cfg.json)
    return 0 if report["ship"] else 3


if __name__ == "__main__":
    sys.exit(main())
