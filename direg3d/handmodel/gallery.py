"""``python -m direg3d.handmodel.gallery``: a PNG grid of the hand in sampled poses and shapes.

Rows: 12 poses (the named archetypes first, then random samples); columns: three shapes (the
smallest, the mean and the largest hand of +/- 2 SD in every factor), each seen from the palm
and from the side. Drawn with a painter's algorithm (faces sorted far to near, Lambert shading),
enough for a person to judge the hand by eye.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from direg3d.handmodel.kinematics import angles_to_pose, rodrigues
from direg3d.handmodel.model import HandModel
from direg3d.handmodel.sampler import ARCHETYPES, PoseSampler
from direg3d.handmodel.skeleton import BONES


@dataclass(frozen=True)
class GalleryConfig:
    out: Path = Path("out/hand_gallery.png")
    seed: int = 0
    tile: int = 200


def render_mesh(
    vertices: np.ndarray, faces: np.ndarray, keypoints: np.ndarray, size: int, view: np.ndarray
) -> np.ndarray:
    """Orthographic view (rotation ``view`` applied to the hand frame), BGR uint8 (size, size)."""
    v = vertices @ view.T
    k = keypoints @ view.T
    centre = 0.5 * (v.min(0) + v.max(0))
    scale = 0.85 * size / 0.24  # 24 cm fills the tile
    to_px = lambda p: (p[:, :2] - centre[:2]) * scale + size / 2  # noqa: E731
    tri = v[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
    facing = normal[:, 2] < 0  # camera looks along +z
    light = np.clip(-normal[:, 2], 0, 1) * 0.75 + 0.2
    order = np.argsort(-tri[:, :, 2].mean(1))
    img = np.full((size, size, 3), 30, np.uint8)
    px = to_px(v)
    for f in order:
        if not facing[f]:
            continue
        c = int(255 * light[f])
        pts = np.round(px[faces[f]] * 16).astype(np.int32)
        cv2.fillPoly(img, [pts], (int(c * 0.78), int(c * 0.85), c), cv2.LINE_AA, shift=4)
    kp = to_px(k)
    for b in BONES:
        a, c = kp[b.parent], kp[b.child]
        cv2.line(
            img, tuple(np.round(a).astype(int)), tuple(np.round(c).astype(int)), (0, 200, 0), 1
        )
    return img


def run(config: GalleryConfig) -> Path:
    model = HandModel.default()
    sampler = PoseSampler(model, config.seed)
    names = list(ARCHETYPES)[:8]
    poses = [angles_to_pose(np.radians(ARCHETYPES[n])[None], model.frames)[0] for n in names]
    poses += list(sampler.sample_poses(12 - len(poses)))
    labels = names + [f"sample {i}" for i in range(12 - len(names))]
    shapes = [
        np.full(model.num_shape, -2.0),
        np.zeros(model.num_shape),
        np.full(model.num_shape, 2.0),
    ]
    # views: looking at the palm (hand +z toward the viewer), and from the thumb side
    palm_view = rodrigues(np.array([0.0, np.pi, 0.0])) @ rodrigues(np.array([0, 0, -np.pi / 2]))
    side_view = rodrigues(np.array([np.pi / 2, 0, 0])) @ rodrigues(np.array([0, 0, -np.pi / 2]))
    rows = []
    for pose, label in zip(poses, labels, strict=True):
        tiles = []
        for shape in shapes:
            verts, kps = model.forward(np.zeros(3), pose, shape, np.zeros(3))
            for view in (palm_view, side_view):
                tiles.append(render_mesh(verts, model.faces, kps, config.tile, view))
        row = np.concatenate(tiles, axis=1)
        cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
        rows.append(row)
    sheet = np.concatenate(rows, axis=0)
    header = np.full((24, sheet.shape[1], 3), 0, np.uint8)
    for i, text in enumerate(["shape -2 SD", "mean shape", "shape +2 SD"]):
        cv2.putText(header, text, (i * 2 * config.tile + 6, 17), 0, 0.5, (255, 255, 255), 1)
    config.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(config.out), np.concatenate([header, sheet], axis=0))
    return config.out


def main(argv: list[str] | None = None) -> None:
    d = GalleryConfig()
    parser = argparse.ArgumentParser(prog="direg3d-gallery", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=d.out)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--tile", type=int, default=d.tile)
    print(f"wrote {run(GalleryConfig(**vars(parser.parse_args(argv))))}")


if __name__ == "__main__":
    main()
