"""Backgrounds for synthetic HMD frames: procedural textures, gradients, clutter, and the sample
images that scikit-image ships (bundled with the package, nothing is downloaded).

Each generator returns a float32 image in [0, 1] of the requested size; the renderer then dims
it (the background is far from the headset's IR emitter).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

#: scikit-image sample images that ship inside the wheel (no pooch download).
SKIMAGE_IMAGES = (
    "camera",
    "astronaut",
    "coins",
    "moon",
    "text",
    "page",
    "horse",
    "grass",
    "gravel",
    "brick",
    "rocket",
    "coffee",
    "chelsea",
    "clock",
    "hubble_deep_field",
    "immunohistochemistry",
    "retina",
    "cell",
)
KINDS = ("noise", "gradient", "clutter", "photo")


@lru_cache(maxsize=1)
def _photos() -> tuple[np.ndarray, ...]:
    """The sample images as float32 grayscale, loaded once per process."""
    import skimage.data

    out = []
    for name in SKIMAGE_IMAGES:
        img = np.asarray(getattr(skimage.data, name)())
        if img.ndim == 3:
            img = cv2.cvtColor(img[..., :3].astype(np.uint8), cv2.COLOR_RGB2GRAY)
        img = img.astype(np.float32)
        img = (img - img.min()) / max(float(img.max() - img.min()), 1e-6)
        out.append(img)
    return tuple(out)


def noise_texture(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """Multi-octave value noise (smooth blobs to fine grain)."""
    out = np.zeros((height, width), np.float32)
    amp, total = 1.0, 0.0
    for cells in (4, 12, 40, 120):
        small = rng.random((max(2, cells * height // width), cells)).astype(np.float32)
        out += amp * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= rng.uniform(0.35, 0.7)
    out /= total
    return np.clip((out - out.min()) / max(float(np.ptp(out)), 1e-6), 0, 1)


def gradient(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A linear or radial gradient with a little texture."""
    u = np.arange(width, dtype=np.float32)[None, :]  # broadcast: no full-frame grids
    v = np.arange(height, dtype=np.float32)[:, None]
    if rng.random() < 0.5:
        ang = rng.uniform(0, 2 * np.pi)
        g = np.float32(np.cos(ang) / width) * u + np.float32(np.sin(ang) / height) * v
    else:
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        g = np.hypot(u - np.float32(cx), v - np.float32(cy)) / np.float32(max(width, height))
    g = (g - g.min()) / max(float(np.ptp(g)), 1e-6)
    return np.clip(0.85 * g + 0.15 * noise_texture(rng, width, height), 0, 1)


def clutter(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """Desk-like clutter: rectangles, discs and lines of random brightness over a texture."""
    img = 0.5 * noise_texture(rng, width, height)
    for _ in range(rng.integers(5, 25)):
        colour = float(rng.uniform(0, 1))
        kind = rng.integers(0, 3)
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        size = int(rng.integers(10, max(11, width // 3)))
        if kind == 0:
            cv2.rectangle(
                img, (x, y), (x + size, y + int(size * rng.uniform(0.3, 1.5))), colour, -1
            )
        elif kind == 1:
            cv2.circle(img, (x, y), size // 2, colour, -1, cv2.LINE_AA)
        else:
            x2, y2 = int(rng.integers(0, width)), int(rng.integers(0, height))
            cv2.line(img, (x, y), (x2, y2), colour, int(rng.integers(1, 6)), cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.5, 2.5)))


def photo(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random crop of a scikit-image sample, scaled, rotated and flipped."""
    photos = _photos()
    img = photos[rng.integers(0, len(photos))]
    scale = rng.uniform(0.8, 2.5) * max(width / img.shape[1], height / img.shape[0])
    centre = (img.shape[1] / 2, img.shape[0] / 2)
    m = cv2.getRotationMatrix2D(centre, float(rng.uniform(-30, 30)), scale)
    m[:, 2] += (width / 2 - centre[0], height / 2 - centre[1])
    m[:, 2] += rng.normal(0, 0.15, 2) * (width, height)
    out = cv2.warpAffine(img, m, (width, height), borderMode=cv2.BORDER_REFLECT)
    if rng.random() < 0.5:
        out = out[:, ::-1]
    return np.ascontiguousarray(out)


_GENERATORS = {"noise": noise_texture, "gradient": gradient, "clutter": clutter, "photo": photo}


def sample_background(
    rng: np.random.Generator, width: int, height: int, kind: str | None = None
) -> tuple[np.ndarray, str]:
    """(image (height, width) float32 in [0, 1], kind)."""
    kind = kind or KINDS[rng.choice(len(KINDS), p=[0.25, 0.15, 0.25, 0.35])]
    return _GENERATORS[kind](rng, width, height).astype(np.float32), kind
