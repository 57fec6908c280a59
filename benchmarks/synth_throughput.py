"""Benchmark: ``direg3d-synth`` throughput (stereo frames per second) and bytes per frame.

Goal (issue 4): at least 40 stereo frames/s with 2 workers on the 2-core development machine.

    python benchmarks/synth_throughput.py [--frames 1200] [--workers 2] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from direg3d.synth.cli import SynthCommand, run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1200)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        # warm numba's cache so compilation is not timed
        run(SynthCommand(out=Path(tmp) / "warm", frames=2, workers=1, frames_per_shard=2))
        card = run(
            SynthCommand(
                out=Path(tmp) / "d",
                frames=a.frames,
                seed=123,
                workers=a.workers,
                frames_per_shard=100,
            )
        )
    result = {
        "benchmark": "synth_throughput",
        "frames": card["frames"],
        "workers": a.workers,
        "frames_per_s": card["frames_per_s"],
        "bytes_per_frame": card["bytes_per_frame"],
        "crops": card["crops"],
        "stereo_pairs": card["stereo_pairs"],
        "goal_frames_per_s": 40,
    }
    print(json.dumps(result, indent=1))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
