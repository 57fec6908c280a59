"""Z-buffered triangle rasterization in fisheye image space (numba).

Why numba: a frame has two hands of ~1600 triangles each, most covering a few pixels; a
bounding-box loop per triangle is the fastest way to fill them, and numba runs that loop at C
speed on the CPU with nothing to install beyond a wheel. OpenGL through OSMesa/EGL would need
system libraries CI does not have, and vectorised NumPy spends its time on per-triangle
overheads.

Why no subdivision: vertices are projected with the exact fisheye model and triangles are
filled with straight edges in the image. The hand's triangles are small (edges of 3-8 mm, a
few pixels at 0.2-0.7 m), so the bending of an edge's true fisheye image over its length is far
below a pixel; ``edge_bend_px`` measures it (see docs/ARCHITECTURE.md for the figures).

Depth is the distance from the camera centre (a z-buffer on z would break past 90 degrees),
interpolated linearly in the image.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def rasterize(pixels, depth, valid, faces, face_offset, zbuf, face_buf, bary_buf):
    """Rasterize triangles into the buffers (in place).

    Parameters
    ----------
    pixels : (V, 2) float64 image coordinates of the vertices (OpenCV pixel centres)
    depth : (V,) float64 distance of each vertex from the camera centre, metres
    valid : (V,) bool vertex projects validly
    faces : (F, 3) int64
    face_offset : int added to face indices written to ``face_buf``
    zbuf : (H, W) float32, init +inf; face_buf : (H, W) int32, init -1;
    bary_buf : (H, W, 2) float32 barycentric weights of vertices 1 and 2
    """
    h, w = zbuf.shape
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        if not (valid[i0] and valid[i1] and valid[i2]):
            continue
        x0, y0 = pixels[i0, 0], pixels[i0, 1]
        x1, y1 = pixels[i1, 0], pixels[i1, 1]
        x2, y2 = pixels[i2, 0], pixels[i2, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12:
            continue
        xmin = max(int(np.ceil(min(x0, x1, x2))), 0)
        xmax = min(int(np.floor(max(x0, x1, x2))), w - 1)
        ymin = max(int(np.ceil(min(y0, y1, y2))), 0)
        ymax = min(int(np.floor(max(y0, y1, y2))), h - 1)
        if xmin > xmax or ymin > ymax:
            continue
        inv = 1.0 / area
        d0, d1, d2 = depth[i0], depth[i1], depth[i2]
        for y in range(ymin, ymax + 1):
            for x in range(xmin, xmax + 1):
                b1 = ((x - x0) * (y2 - y0) - (x2 - x0) * (y - y0)) * inv
                b2 = ((x1 - x0) * (y - y0) - (x - x0) * (y1 - y0)) * inv
                b0 = 1.0 - b1 - b2
                if b0 < 0.0 or b1 < 0.0 or b2 < 0.0:
                    continue
                z = b0 * d0 + b1 * d1 + b2 * d2
                if z < zbuf[y, x]:
                    zbuf[y, x] = z
                    face_buf[y, x] = f + face_offset
                    bary_buf[y, x, 0] = b1
                    bary_buf[y, x, 1] = b2


@njit(cache=True, nogil=True)
def vertex_normals(vertices, faces):
    """Area-weighted vertex normals (V, 3), unit length."""
    out = np.zeros_like(vertices)
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        e1 = vertices[b] - vertices[a]
        e2 = vertices[c] - vertices[a]
        n = np.cross(e1, e2)
        out[a] += n
        out[b] += n
        out[c] += n
    for v in range(out.shape[0]):
        norm = np.sqrt(out[v, 0] ** 2 + out[v, 1] ** 2 + out[v, 2] ** 2)
        if norm > 0:
            out[v] /= norm
    return out


def edge_bend_px(camera, vertices: np.ndarray, faces: np.ndarray) -> float:
    """Largest distance (px) between an edge's true fisheye midpoint and its straight midpoint."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]
    pa, va = camera.project(a)
    pb, vb = camera.project(b)
    pm, vm = camera.project(0.5 * (a + b))
    ok = va & vb & vm
    if not ok.any():
        return 0.0
    return float(np.linalg.norm(pm[ok] - 0.5 * (pa[ok] + pb[ok]), axis=1).max())
