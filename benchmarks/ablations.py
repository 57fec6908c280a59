"""Ablation table: checkpoints trained for the same steps on the same data, on the same test sets.

    python benchmarks/ablations.py --test DATA --ood DATA \
        --run full=runs/main/step_001000.pt --run no_metadata=runs/abl_nometa/last.pt ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from direg3d.synth.dataset import SynthDataset
from direg3d.train.checkpoint import TorchPredictor
from direg3d.train.evaluate import evaluate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--test", type=Path, required=True)
    p.add_argument("--ood", type=Path, default=None)
    p.add_argument("--run", action="append", required=True, help="name=checkpoint")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args()
    test = SynthDataset(a.test)
    ood = SynthDataset(a.ood) if a.ood else None
    table = {}
    for item in a.run:
        name, path = item.split("=", 1)
        pred = TorchPredictor.load(Path(path))
        rep = evaluate(pred, test)
        row = {
            "checkpoint": path,
            "mono": rep["mono"]["mkpe_mm"],
            "stereo": rep.get("stereo", {}).get("mkpe_mm", float("nan")),
        }
        if ood is not None:
            o = evaluate(pred, ood)
            row["ood_mono"] = o["mono"]["mkpe_mm"]
            row["ood_stereo"] = o.get("stereo", {}).get("mkpe_mm", float("nan"))
        table[name] = row
        print(name, json.dumps(row))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
