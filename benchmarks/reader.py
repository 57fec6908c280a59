"""What the data set reader costs: opening a set, memory, and reading training batches.

    python benchmarks/reader.py --data /work/data/train_s789 --batches 200 \
        --json benchmarks/results/reader.json

Opens the set with ``SynthDataset`` (small arrays into RAM, crop images, meshes and frames
read on demand), then draws ``--batches`` training batches (64 crops, 16 pairs, as
``direg3d-train`` does) with ``Batcher.sample``, twice with the same seed: the first pass reads
what the page cache does not hold from disk, the second reads the same rows again (warm).
Reports wall time per batch, percentiles, and the process's peak resident memory. In training,
``Batcher.stream`` reads the next batch while the current one trains, so the loop waits only
for what reading takes beyond a step (about 280 ms on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from direg3d.synth.dataset import SynthDataset
from direg3d.train.data import Batcher, Normalizers


def _times(fn, n: int, desc: str) -> np.ndarray:
    out = np.empty(n)
    for i in tqdm(range(n), desc=desc, leave=False):
        t = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t
    return 1000 * out


def _stats(ms: np.ndarray) -> dict:
    return {
        "mean_ms": float(ms.mean()),
        "p50_ms": float(np.percentile(ms, 50)),
        "p90_ms": float(np.percentile(ms, 90)),
        "max_ms": float(ms.max()),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--batches", type=int, default=200)
    ap.add_argument("--crops", type=int, default=64)
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.batches < 1:
        ap.error(f"--batches: expected at least 1, got {args.batches}")

    t = time.perf_counter()
    data = SynthDataset(args.data)
    open_s = time.perf_counter() - t
    norm = Normalizers.fit(data)
    lazy = {n: data[n].nbytes for n in SynthDataset.LAZY_ARRAYS if n in data.arrays}
    in_ram = sum(a.nbytes for n, a in data.arrays.items() if n not in lazy)
    rss_open = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6

    passes = []
    for name in ("first pass", "second pass"):
        batcher = Batcher(data, norm, 0)  # the same seed: the same rows both times
        passes.append(
            _times(lambda b=batcher: b.sample(args.crops, args.pairs), args.batches, name)
        )
    report = {
        "data": str(args.data),
        "frames": int(data["frame_cameras"].shape[0]),
        "crops": data.num_crops,
        "shards": len(data["crop_image"].paths),
        "open_s": round(open_s, 2),
        "in_ram_gb": round(in_ram / 1e9, 3),
        "read_on_demand_gb": {n: round(b / 1e9, 3) for n, b in lazy.items()},
        "peak_rss_gb_after_open": round(rss_open, 3),
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 3),
        "batch": {"crops": args.crops, "pairs": args.pairs, "count": args.batches},
        "first_pass": _stats(passes[0]),
        "second_pass_same_rows": _stats(passes[1]),
    }
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return report


if __name__ == "__main__":
    main()
