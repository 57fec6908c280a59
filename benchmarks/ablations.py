"""Ablation table: checkpoints trained for the same steps on the same data, on the same test sets.

    python benchmarks/ablations.py --test DATA --ood DATA \
        --run full=runs/main/step_001000.pt --run no_metadata=runs/abl_nometa/last.pt ...

A run named ``NAME+zero_meta`` evaluates its checkpoint with the metadata input set to zero
(how much a model trained with metadata relies on it).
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
    p.add_argument(
        "--update", action="store_true", help="keep the rows already in --json, replace by name"
    )
    a = p.parse_args()
    test = SynthDataset(a.test)
    ood = SynthDataset(a.ood) if a.ood else None
    table = json.loads(a.json.read_text()) if a.update and a.json and a.json.is_file() else {}
    for item in a.run:
        name, path = item.split("=", 1)
        pred = TorchPredictor.load(Path(path), zero_metadata=name.endswith("+zero_meta"))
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
