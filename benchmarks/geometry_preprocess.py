"""Benchmark: crops and metadata for 4 boxes (2 hands x 2 cameras) from two 640x480 frames.

Goal (issue 2): under 0.3 ms in all on the 2-core development machine. Run:

    python benchmarks/geometry_preprocess.py [--repeats N] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from direg3d.geometry import (
    crop_images,
    default_rig,
    metadata_vectors,
    mirror_boxes,
    square_boxes,
    virtual_camera_rotations,
)
from direg3d.geometry.views import prepare_views, warp_crops


def preprocess_fused(rig, frames, boxes_per_camera, out_crops, out_meta):
    """The runtime's path: one vectorised pass over all 4 boxes, then 4 warpAffine calls."""
    cams = [rig[n].camera for n in rig.names]
    images = [frames[n] for n in rig.names]
    idx = np.array([0, 0, 1, 1])
    boxes = np.concatenate([boxes_per_camera[n] for n in rig.names])
    mirror = np.array([False, True, False, True])
    views = prepare_views(cams, idx, boxes, mirror, rig_rotations=rig.rotations)
    out_meta[:4] = views.metadata
    warp_crops(images, idx, views.affines, out_crops)


def preprocess_reference(rig, frames, boxes_per_camera, out_crops, out_meta):
    """The per-function API, camera by camera; box 1 per camera is a left hand (mirrored)."""
    row = 0
    for name, boxes in boxes_per_camera.items():
        cam = rig[name].camera
        sq = square_boxes(boxes)
        mirror = np.array([False, True])
        sq = np.where(mirror[:, None], mirror_boxes(sq, cam.cx), sq)
        n = sq.shape[0]
        rot = virtual_camera_rotations(cam, sq)
        out_meta[row : row + n] = metadata_vectors(cam, sq, rot)
        crop_images(frames[name], sq, cam.cx, mirror, out=out_crops[row : row + n])
        row += n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    rig = default_rig()
    rng = np.random.default_rng(0)
    frames = {n: rng.integers(0, 255, (480, 640), dtype=np.uint8) for n in rig.names}
    boxes = {
        "left": np.array([[300.0, 220.0, 420.0, 330.0], [120.0, 200.0, 260.0, 350.0]]),
        "right": np.array([[380.0, 210.0, 500.0, 330.0], [200.0, 190.0, 330.0, 340.0]]),
    }
    crops = np.zeros((4, 128, 128), np.uint8)
    meta = np.zeros((4, 28), np.float32)
    timings = {}
    for name, fn in (("fused", preprocess_fused), ("reference", preprocess_reference)):
        for _ in range(100):
            fn(rig, frames, boxes, crops, meta)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn(rig, frames, boxes, crops, meta)
            times.append((time.perf_counter() - t0) * 1e3)
        t = np.array(times)
        timings[name] = {
            "p50": float(np.percentile(t, 50)),
            "p90": float(np.percentile(t, 90)),
            "p99": float(np.percentile(t, 99)),
            "max": float(t.max()),
        }
    result = {
        "benchmark": "geometry_preprocess",
        "boxes": 4,
        "repeats": args.repeats,
        "ms": timings["fused"],
        "reference_ms": timings["reference"],
        "goal_ms": 0.3,
        "machine": platform.processor() or platform.machine(),
    }
    print(json.dumps(result, indent=1))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
