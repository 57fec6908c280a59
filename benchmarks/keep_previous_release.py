"""Keep the figures of the default model a release replaces, under that model's stage name.

    python benchmarks/keep_previous_release.py --name stage7_s4 \
        --description "stage-7 default model (resnet10_w16_s4, commit 8e853bb)"

Before ``scripts/release_default_model.sh`` overwrites ``eval_test.json``, ``eval_test_int8.json``,
``eval_test_int8_vnni.json``, ``error_breakdown.json`` and ``eval_train_frames.json`` in ``benchmarks/results/``, this copies each to ``<stem>_<name>.json``
and renames the ablation rows ``shipped`` and ``shipped+zero_meta`` to ``<name>`` and
``<name>+zero_meta`` (their checkpoint described as ``--description``), so the model card keeps
the earlier release's rows beside the new one's.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

RESULTS = Path("benchmarks/results")
KEPT = (
    "eval_test",
    "eval_test_int8",
    "eval_test_int8_vnni",
    "error_breakdown",
    "eval_train_frames",
)


@dataclass(frozen=True)
class KeepConfig:
    """What to keep.

    Attributes
    ----------
    name : str
        Row and file suffix of the replaced model, ``stage<N>_<backbone short name>``.
    description : str
        Its checkpoint in words, for the ablation rows.
    results : Path
        The results folder.
    """

    name: str
    description: str
    results: Path = RESULTS

    def __post_init__(self) -> None:
        if not re.fullmatch(r"stage\d+_\w+", self.name):
            raise ValueError(f"name: expected stage<N>_<backbone>, got {self.name!r}")


def keep(cfg: KeepConfig) -> list[str]:
    """Copy and rename as the module docstring says; returns what was done, one line each.

    Raises
    ------
    ValueError
        When the figures were kept under this name already, or there is no ``shipped`` row.
    """
    done = []
    abl_path = cfg.results / "ablations.json"
    rows = json.loads(abl_path.read_text())
    if cfg.name in rows:
        raise ValueError(f"name: ablation row {cfg.name!r} exists already in {abl_path}")
    if "shipped" not in rows:
        raise ValueError(f"ablations: expected a 'shipped' row in {abl_path}, got {sorted(rows)}")
    for stem in KEPT:
        src, dst = cfg.results / f"{stem}.json", cfg.results / f"{stem}_{cfg.name}.json"
        if src.is_file():
            shutil.copyfile(src, dst)
            done.append(f"{src} -> {dst}")
    renamed = {}
    for key, row in rows.items():
        if key in ("shipped", "shipped+zero_meta"):
            key = cfg.name + key[len("shipped") :]
            row = {**row, "checkpoint": cfg.description}
            done.append(f"ablation row -> {key}")
        renamed[key] = row
    abl_path.write_text(json.dumps(renamed, indent=1))
    return done


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--name", required=True)
    p.add_argument("--description", required=True)
    p.add_argument("--results", type=Path, default=RESULTS)
    a = p.parse_args()
    for line in keep(KeepConfig(a.name, a.description, a.results)):
        print(line)


if __name__ == "__main__":
    main()
