"""``direg3d-synth --out DIR --frames N --seed S --workers W [--rig FILE ...] [--preview]``.

``direg3d-synth --out DIR --merge A --merge B`` makes one data set of several without copying:
DIR gets symbolic links to their shards and a card that sums theirs and lists them.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from direg3d.configfile import from_namespace
from direg3d.contract import check_canvas_size
from direg3d.detector.frames import DETECTOR_SIZE
from direg3d.geometry import Rig
from direg3d.synth.dataset import GENERATOR_VERSION, SynthConfig, generate_shard
from direg3d.synth.scene import RigDistribution, SceneOptions


@dataclass(frozen=True)
class SynthCommand:
    """Options of ``direg3d-synth``."""

    out: Path
    frames: int = 1000
    seed: int = 0
    workers: int = 2
    frames_per_shard: int = 200
    rigs: tuple[Path, ...] = field(default_factory=tuple)
    store_frames: bool = False
    detector_frames: bool = False
    detector_size: int = DETECTOR_SIZE  # the detector canvases' side (``--detector-frames``)
    verifier_patches: bool = False
    proposal_model: Path | None = None
    hands_p: tuple[float, float, float] = SceneOptions().hand_count_p
    baseline_mm: tuple[float, float] | None = None
    preview: bool = False

    def __post_init__(self) -> None:
        for name in ("frames", "workers", "frames_per_shard"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a whole number >= 1, got {value!r}")
        check_canvas_size(self.detector_size, "detector_size")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: expected a whole number >= 0, got {self.seed!r}")
        if Path(self.out).exists() and not Path(self.out).is_dir():
            raise ValueError(f"out: {self.out} is a file, expected a folder")
        p = tuple(self.hands_p)
        if len(p) != 3 or min(p) < 0 or abs(sum(p) - 1) > 1e-6:
            raise ValueError(
                f"hands_p: expected P(0, 1, 2 hands), three numbers >= 0 summing to 1, got {p!r}"
            )
        if self.baseline_mm is not None:
            b = tuple(self.baseline_mm)
            if len(b) != 2 or not 10 <= b[0] <= b[1] <= 400:
                raise ValueError(
                    f"baseline_mm: expected LOW,HIGH with 10 <= LOW <= HIGH <= 400 mm, got {b!r}"
                )
        for rig in self.rigs:
            if not Path(rig).is_file():
                raise ValueError(f"rig: no such file {rig}")


def _probabilities(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers P0,P1,P2, got {text!r}") from None


def _range(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers LOW,HIGH, got {text!r}") from None


def _work(args) -> dict:
    out, shard, config = args
    return generate_shard(out, shard, config)


def run(cmd: SynthCommand) -> dict:
    rigs = tuple(Rig.read(p) for p in cmd.rigs)
    rig_distribution = RigDistribution()
    if cmd.baseline_mm is not None:
        rig_distribution = replace(
            rig_distribution, baseline_m=tuple(float(b) / 1000 for b in cmd.baseline_mm)
        )
    config = SynthConfig(
        rig_distribution=rig_distribution,
        frames_per_shard=cmd.frames_per_shard,
        seed=cmd.seed,
        store_frames=cmd.store_frames,
        store_detector_frames=cmd.detector_frames,
        detector_size=cmd.detector_size,
        verifier_patches=cmd.verifier_patches,
        proposal_model=None if cmd.proposal_model is None else str(cmd.proposal_model),
        scene=replace(SceneOptions(), hand_count_p=tuple(cmd.hands_p)),
        rigs=rigs,
    )
    n_shards = math.ceil(cmd.frames / cmd.frames_per_shard)
    last = cmd.frames - (n_shards - 1) * cmd.frames_per_shard
    jobs = []
    for s in range(n_shards):
        cfg = config if s < n_shards - 1 else replace(config, frames_per_shard=last)
        jobs.append((cmd.out, s, cfg))
    cmd.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stats = []
    with tqdm(total=cmd.frames, unit="frame", desc="direg3d-synth") as bar:
        if cmd.workers <= 1:
            for job in jobs:
                stats.append(_work(job))
                bar.update(stats[-1]["frames"])
        else:
            with ProcessPoolExecutor(cmd.workers) as pool:
                for st in pool.map(_work, jobs):
                    stats.append(st)
                    bar.update(st["frames"])
    wall = time.perf_counter() - t0
    card = _card(cmd, config, stats, wall)
    (cmd.out / "card.json").write_text(json.dumps(card, indent=1))
    if cmd.preview:
        from direg3d.synth.preview import write_preview

        card["preview"] = str(write_preview(cmd.out))
        (cmd.out / "card.json").write_text(json.dumps(card, indent=1))
    return card


def _card(cmd: SynthCommand, config: SynthConfig, stats: list[dict], wall: float) -> dict:
    total = {
        k: sum(s[k] for s in stats)
        for k in ("frames", "hands", "left_hands", "crops", "stereo_pairs")
    }
    total["patches"] = sum(s.get("patches", 0) for s in stats)
    hist = {
        k: np.sum([s[k] for s in stats], axis=0).tolist()
        for k in ("wrist_depth_hist", "visible_share_hist")
    }
    size = sum(f.stat().st_size for f in cmd.out.glob("shard_*/*.npy"))
    return {
        "generator_version": GENERATOR_VERSION,
        "seed": cmd.seed,
        "shards": len(stats),
        "frames_per_shard": cmd.frames_per_shard,
        "baseline_mm": None
        if cmd.rigs
        else [round(b * 1000, 3) for b in config.rig_distribution.baseline_m],
        **total,
        "wrist_depth_hist": {
            "bins_m": np.linspace(0.1, 0.8, 11).round(3).tolist(),
            "counts": hist["wrist_depth_hist"],
        },
        "visible_share_hist": {
            "bins": np.linspace(0, 1, 11).round(2).tolist(),
            "counts": hist["visible_share_hist"],
        },
        "rig_distribution": "fixed rigs: " + ", ".join(str(p) for p in cmd.rigs)
        if cmd.rigs
        else config.rig_distribution.to_dict(),
        "detector": asdict(config.detector),
        "detector_canvas": config.detector_size if config.store_detector_frames else None,
        "verifier_patches": {"proposal_model": config.proposal_model or "shipped"}
        if config.verifier_patches
        else None,
        "scene": asdict(config.scene),
        "wall_s": round(wall, 2),
        "frames_per_s": round(total["frames"] / wall, 2),
        "workers": cmd.workers,
        "bytes": size,
        "bytes_per_frame": int(size / max(total["frames"], 1)),
    }


def merge(out: Path, sources: list[Path]) -> dict:
    """Link the shards of ``sources`` (direg3d-synth data sets) into ``out``; returns the card.

    Shards keep their order (source by source); ``SynthDataset`` re-bases the frame, hand and
    crop indices of each shard, so the union reads like one data set.
    """
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"out: expected an empty or new folder, got {out} with files in it")
    roots = [Path(src).resolve() for src in sources]
    for src in roots:  # every source checked before anything is linked
        if not (src / "card.json").is_file():
            raise ValueError(f"merge: expected a direg3d-synth data set, {src} has no card.json")
    cards = [{"path": str(src), **json.loads((src / "card.json").read_text())} for src in roots]
    out.mkdir(parents=True, exist_ok=True)
    for i, src in enumerate(roots):
        for shard in sorted(src.glob("shard_*")):
            (out / f"shard_m{i:02d}_{shard.name[len('shard_') :]}").symlink_to(shard)
    keys = ("frames", "hands", "left_hands", "crops", "stereo_pairs", "bytes")
    merged = {
        "generator_version": GENERATOR_VERSION,
        "merged_from": [
            {
                k: c.get(k)
                for k in (
                    "path",
                    "seed",
                    "frames",
                    "frames_per_shard",
                    "baseline_mm",
                    "crops",
                    "stereo_pairs",
                )
            }
            for c in cards
        ],
        "seed": [c.get("seed") for c in cards],
        "shards": sum(int(c.get("shards", 0)) for c in cards),
        **{k: sum(int(c.get(k, 0)) for c in cards) for k in keys},
    }
    (out / "card.json").write_text(json.dumps(merged, indent=1))
    return merged


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="direg3d-synth", description="Synthetic HMD stereo data.")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--frames-per-shard", type=int, default=200)
    parser.add_argument("--rig", type=Path, action="append", default=[], help="rig file(s) to use")
    parser.add_argument("--store-frames", action="store_true", help="also store the raw frames")
    parser.add_argument(
        "--detector-frames",
        action="store_true",
        help="also store each frame as the hand detector sees it (direg3d-train-detector's data)",
    )
    parser.add_argument(
        "--detector-size",
        type=int,
        default=DETECTOR_SIZE,
        help=f"the detector canvases' side in pixels, a multiple of 32 (default {DETECTOR_SIZE})",
    )
    parser.add_argument(
        "--verifier-patches",
        action="store_true",
        help="also store the hand verifier's patches (direg3d-train-verifier's data)",
    )
    parser.add_argument(
        "--proposal-model",
        type=Path,
        default=None,
        help="detector ONNX file whose candidates become patches (default: the shipped one)",
    )
    parser.add_argument(
        "--hands-p",
        type=_probabilities,
        default=SceneOptions().hand_count_p,
        help="P(0, 1, 2 hands in a frame), e.g. 1,0,0 for empty frames",
    )
    parser.add_argument(
        "--baseline-mm",
        type=_range,
        default=None,
        help="draw each frame's stereo baseline from U(LOW,HIGH) mm, e.g. 45,130 "
        "(default: the rig distribution's 60,120)",
    )
    parser.add_argument("--preview", action="store_true", help="write preview.png")
    parser.add_argument(
        "--merge",
        type=Path,
        action="append",
        default=[],
        help="link this data set's shards into --out instead of generating (repeat for several)",
    )
    a = parser.parse_args(argv)
    if a.merge:
        try:
            card = merge(a.out, a.merge)
        except ValueError as exc:
            raise SystemExit(f"direg3d-synth: {exc}") from None
        print(json.dumps({k: card[k] for k in ("frames", "hands", "crops", "stereo_pairs")}))
        return
    try:
        card = run(from_namespace(SynthCommand, a, rigs=tuple(a.rig)))
    except ValueError as exc:
        raise SystemExit(f"direg3d-synth: {exc}") from None
    print(
        json.dumps(
            {
                k: card[k]
                for k in (
                    "frames",
                    "hands",
                    "crops",
                    "stereo_pairs",
                    "frames_per_s",
                    "bytes_per_frame",
                )
            }
        )
    )


if __name__ == "__main__":
    main()
