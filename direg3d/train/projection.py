"""Torch twin of ``FisheyeCamera.project`` (Kannala-Brandt, OpenCV's cv2.fisheye), batched over
crops so each crop uses its own K' and k1..k4, as the 2D and stereo reprojection losses need."""

from __future__ import annotations

import torch


def project_fisheye(
    points: torch.Tensor, intrinsics: torch.Tensor, k: torch.Tensor
) -> torch.Tensor:
    """Camera-frame points (N, P, 3) -> pixels (N, P, 2).

    intrinsics: (N, 3, 3) K (or a crop's K'); k: (N, 4). theta = atan2(rho, z) as in
    ``direg3d.geometry.fisheye``; the 1e-12 keeps the gradient finite on the optical axis.
    """
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    rho = torch.sqrt(x * x + y * y + 1e-12)
    theta = torch.atan2(rho, z)
    t2 = theta * theta
    k1, k2, k3, k4 = (k[:, i : i + 1] for i in range(4))
    theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    scale = theta_d / rho
    fx, fy = intrinsics[:, 0:1, 0], intrinsics[:, 1:2, 1]
    cx, cy = intrinsics[:, 0:1, 2], intrinsics[:, 1:2, 2]
    return torch.stack([fx * scale * x + cx, fy * scale * y + cy], dim=-1)


def virtual_to_crop_pixels(points_virtual: torch.Tensor, meta_raw: torch.Tensor) -> torch.Tensor:
    """Points (N, P, 3) in each crop's virtual camera -> crop pixels (N, P, 2), using the raw
    28-D metadata (R_vc at [6:15], K' at [15:24], k at [24:28])."""
    r_vc = meta_raw[:, 6:15].reshape(-1, 3, 3)
    cam = points_virtual @ r_vc  # R_vc^T p_v, row vectors
    return project_fisheye(cam, meta_raw[:, 15:24].reshape(-1, 3, 3), meta_raw[:, 24:28])
