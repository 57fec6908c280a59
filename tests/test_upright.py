"""Upright virtual cameras: crops, metadata and the rig -> virtual rotation do not depend on how
a camera is rolled about its optical axis (prepare_views with rig rotations)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from direg3d.geometry import FisheyeCamera, Rig, RigCamera, default_rig
from direg3d.geometry.transforms import make_transform, rotation_x, rotation_y
from direg3d.geometry.views import prepare_views, warp_crops
from direg3d.geometry.virtual_camera import rotations_to_optical_axis


def _rig(fx: float = 240.0, fy: float = 240.0) -> Rig:
    cam = FisheyeCamera(fx, fy, 331.0, 236.0, (0.02, -0.004, 0.0008, -0.0002), 640, 480)
    t = make_transform(rotation_y(0.2) @ rotation_x(-0.35), np.array([0.03, 0.0, 0.0]))
    return Rig((RigCamera("cam", cam, t),))


def _views(rig: Rig, point_rig: np.ndarray, side: float, mirror: bool):
    rc = rig.cameras[0]
    pix, valid = rc.camera.project(rc.rig_to_camera(point_rig[None]))
    assert valid.all()
    box = np.concatenate([pix[0] - side / 2, pix[0] + side / 2])[None]
    return prepare_views([rc.camera], [0], box, [mirror], rig_rotations=rig.rotations)


@pytest.mark.parametrize("mirror", [False, True])
@pytest.mark.parametrize("fy", [240.0, 236.0])
def test_roll_invariance(mirror, fy):
    base = _rig(fy=fy)
    point = np.array([0.1, 0.15, 0.4])
    m = np.diag([-1.0, 1.0, 1.0]) if mirror else np.eye(3)  # left hands: the mirrored world

    def rig_to_virtual(v, rig):
        return v.rotations[0] @ (m @ rig.rotations[0] @ m).T

    ref = _views(base, point, 90.0, mirror)
    r_ref = rig_to_virtual(ref, base)
    for roll in (37.0, 90.0, 180.0, 270.0):
        rig = base.rolled(roll)
        v = _views(rig, point, 90.0, mirror)
        np.testing.assert_allclose(rig_to_virtual(v, rig), r_ref, atol=1e-9)
        np.testing.assert_allclose(v.metadata, ref.metadata, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(v.boxes, ref.boxes, atol=1e-6)


def test_virtual_camera_is_the_rig_turned_onto_the_ray():
    rig = _rig()
    point = np.array([-0.05, 0.2, 0.35])
    v = _views(rig, point, 80.0, False)
    rc = rig.cameras[0]
    ray = rc.rig_to_camera(point[None])[0]
    ray /= np.linalg.norm(ray)
    np.testing.assert_allclose(v.rotations[0] @ ray, [0, 0, 1], atol=1e-9)
    # rig -> virtual is the smallest rotation of the rig's frame onto the ray: no roll
    ray_rig = rig.rotations[0] @ ray
    np.testing.assert_allclose(
        v.rotations[0] @ rig.rotations[0].T, rotations_to_optical_axis(ray_rig[None])[0], atol=1e-9
    )
    y_rig = rig.rotations[0] @ v.rotations[0].T @ np.array([0.0, 1.0, 0.0])
    assert y_rig @ np.array([0.0, 1.0, 0.0]) > 0.8  # the crop's down is the headset's down


@pytest.mark.parametrize("mirror", [False, True])
def test_crop_is_the_rolled_cameras_image(mirror):
    """A point's crop pixel by the affine equals its projection through the crop's camera (K'
    and R_vc from the metadata), as the 2D labels and the projection loss assume."""
    rig = _rig(fy=236.0).rolled(90.0)
    rc = rig.cameras[0]
    rng = np.random.default_rng(0)
    centre = np.array([0.08, 0.18, 0.42])
    v = _views(rig, centre, 120.0, mirror)
    pts_cam = rc.rig_to_camera(centre + rng.normal(0, 0.03, (20, 3)))
    raw, ok = rc.camera.project(pts_cam)
    assert ok.all()
    by_affine = raw @ v.affines[0][:, :2].T + v.affines[0][:, 2]
    m = v.metadata[0]
    kp = m[15:24].reshape(3, 3)
    crop_cam = rc.camera.with_intrinsics(kp[0, 0], kp[1, 1], kp[0, 2], kp[1, 2], 128, 128)
    p = pts_cam * (np.array([-1.0, 1.0, 1.0]) if mirror else 1.0)
    p_virtual = p @ v.rotations[0].T
    p_rolled = p_virtual @ m[6:15].reshape(3, 3)  # R_vc^T
    by_camera, _ = crop_cam.project(p_rolled)
    np.testing.assert_allclose(by_affine, by_camera, atol=1e-6)


def test_rolled_crops_look_alike():
    """The same scene through a camera rolled 90 degrees gives the same crop (the image turned
    back), up to resampling."""
    rig = default_rig()
    rc = rig.cameras[0]
    rolled = rig.rolled(90.0)
    rr = rolled.cameras[0]

    # a textured plane patch at 0.4 m, rendered by sampling a pattern at each pixel's ray
    def render(camera: FisheyeCamera, t_rig_cam: np.ndarray) -> np.ndarray:
        v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
        rays, valid = camera.unproject(np.stack([u.ravel(), v.ravel()], 1))
        rays = rays @ t_rig_cam[:3, :3].T
        dirs = np.where(valid[:, None], rays, 0.0)
        az = np.arctan2(dirs[:, 0], dirs[:, 2])
        el = np.arctan2(dirs[:, 1], np.hypot(dirs[:, 0], dirs[:, 2]))
        img = 128 + 100 * np.sin(40 * az) * np.cos(25 * el + 3 * az)
        return np.where(valid, img, 0).reshape(camera.height, camera.width).astype(np.uint8)

    point = np.array([-0.1, 0.12, 0.45])
    crops = []
    for r in (rc, rr):
        img = render(r.camera, r.T_rig_cam)
        pix, _ = r.camera.project(r.rig_to_camera(point[None]))
        box = np.concatenate([pix[0] - 60, pix[0] + 60])[None]
        v = prepare_views([r.camera], [0], box, [False], rig_rotations=Rig((r,)).rotations)
        crops.append(warp_crops([img], [0], v.affines, np.empty((1, 128, 128), np.uint8))[0])
    diff = cv2.absdiff(crops[0], crops[1])
    assert np.median(diff) < 12 and np.mean(diff) < 20, (np.median(diff), np.mean(diff))
