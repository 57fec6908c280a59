"""``direg3d-demo``: the README's main job.

Until the tracker exists it shows the geometry every later stage is built on: a hand-sized point
set in front of the default rig, projected into both fisheye views, each view's square box and
the virtual camera's axes drawn on the image, and the crops with their metadata.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from direg3d.geometry import (
    boxes_from_points,
    crop_images,
    default_rig,
    metadata_vectors,
    square_boxes,
    virtual_camera_rotations,
)


@dataclass(frozen=True)
class DemoConfig:
    """Options of ``direg3d-demo``."""

    out: Path = Path("out/demo")
    seed: int = 0


def hand_point_cloud(rng: np.random.Generator) -> np.ndarray:
    """A rough right hand, 21 points, rig frame, metres: wrist 0.35 m ahead, 0.15 m down."""
    wrist = np.array([0.05, 0.15, 0.35])
    pts = [wrist]
    for finger, (spread, length) in enumerate(
        [(-0.6, 0.11), (-0.2, 0.17), (0.0, 0.18), (0.2, 0.17), (0.4, 0.15)]
    ):
        direction = np.array([np.sin(spread), -0.4, np.cos(spread)])
        direction /= np.linalg.norm(direction)
        base = 0.45 if finger else 0.25
        for t in np.linspace(base, 1.0, 4):
            pts.append(wrist + direction * length * t + rng.normal(0, 0.002, 3))
    return np.array(pts)


def draw_view(image, camera, box, rotation, pixels, valid):
    """BGR image with the points, the square box and the virtual camera's x/y/z axes."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    for p, ok in zip(pixels, valid, strict=True):
        if ok:
            cv2.circle(out, (int(round(p[0])), int(round(p[1]))), 3, (0, 255, 255), -1)
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    cv2.rectangle(out, (x0, y0), (x1, y1), (0, 255, 0), 1)
    centre = 0.5 * (box[:2] + box[2:])
    # axes of the virtual camera (rows of R_vc are its axes in camera coordinates), 5 cm long
    ray = rotation[2]
    origin = ray * 0.3
    for axis, colour in zip(rotation, [(0, 0, 255), (0, 255, 0), (255, 0, 0)], strict=True):
        tip, ok = camera.project((origin + 0.05 * axis)[None])
        start, _ = camera.project(origin[None])
        if ok[0]:
            a = tuple(int(round(v)) for v in start[0])
            b = tuple(int(round(v)) for v in tip[0])
            cv2.arrowedLine(out, a, b, colour, 2, tipLength=0.2)
    cv2.drawMarker(out, tuple(int(round(v)) for v in centre), (255, 0, 255), cv2.MARKER_CROSS, 12)
    return out


def run(config: DemoConfig) -> dict:
    rng = np.random.default_rng(config.seed)
    rig = default_rig()
    hand = hand_point_cloud(rng)
    panels, crops, report = [], [], {}
    for cam in rig:
        # a synthetic frame: vignetted noise, so the crop has something to show
        v, u = np.mgrid[0 : cam.camera.height, 0 : cam.camera.width]
        r = np.hypot(u - cam.camera.cx, v - cam.camera.cy) / 400.0
        frame = np.clip(60 * (1 - r**2) + rng.normal(0, 8, r.shape), 0, 255).astype(np.uint8)
        pixels, valid = cam.camera.project(cam.rig_to_camera(hand))
        for p, ok in zip(pixels, valid, strict=True):
            if ok:
                cv2.circle(frame, (int(round(p[0])), int(round(p[1]))), 6, 220, -1)
        box = square_boxes(boxes_from_points(pixels[None], valid[None]), 1.3)
        rot = virtual_camera_rotations(cam.camera, box)
        meta = metadata_vectors(cam.camera, box, rot)[0]
        panels.append(draw_view(frame, cam.camera, box[0], rot[0], pixels, valid))
        crop = crop_images(frame, box, cam.camera.cx)[0]
        crops.append(cv2.cvtColor(cv2.resize(crop, (240, 240)), cv2.COLOR_GRAY2BGR))
        report[cam.name] = {
            "box": box[0].round(2).tolist(),
            "centre_distance_px": round(float(meta[0]), 2),
            "scale": round(float(meta[5]), 4),
            "virtual_camera_angle_deg": round(float(np.degrees(np.arccos(rot[0, 2, 2]))), 2),
        }
    top = np.concatenate(panels, axis=1)
    bottom = np.zeros((240, top.shape[1], 3), np.uint8)
    bottom[:, :240] = crops[0]
    bottom[:, 640 : 640 + 240] = crops[1]
    sheet = np.concatenate([top, bottom], axis=0)
    config.out.mkdir(parents=True, exist_ok=True)
    path = config.out / "geometry.png"
    cv2.imwrite(str(path), sheet)
    report["picture"] = str(path)
    return report


def main(argv: list[str] | None = None) -> None:
    defaults = DemoConfig()
    parser = argparse.ArgumentParser(prog="direg3d-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=defaults.out)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    config = DemoConfig(**vars(parser.parse_args(argv)))
    print(json.dumps({"config": {k: str(v) for k, v in asdict(config).items()}}, indent=1))
    print(json.dumps(run(config), indent=1))


if __name__ == "__main__":
    main()
