"""Fusion of regressed 3D keypoints with 2D keypoints' rays (geometry/ray_fusion.py)."""

import cv2
import numpy as np
import pytest

from direg3d.geometry import (
    camera_to_crop_pixels,
    camera_to_virtual,
    default_rig,
    metadata_vectors,
    square_boxes,
    stereo_extrinsics,
    stereo_vectors,
    virtual_camera_rotations,
)
from direg3d.geometry.ray_fusion import (
    RayFusionSettings,
    RayView,
    crop_rays,
    fuse_crops,
    fuse_frame,
    fuse_keypoints,
    fuse_pairs,
    pixel_sigma_to_angle,
    ray_views,
)


def _views(rng, hands=3):
    """Hands in front of the default rig, seen by both cameras: per camera boxes, R_vc, raw
    metadata, crop pixels and virtual-frame keypoints; and the pairs' stereo vectors."""
    rig = default_rig()
    hand = rng.normal([0.0, 0.15, 0.42], [0.02, 0.02, 0.03], (hands, 1, 3)) + rng.normal(
        0, 0.03, (hands, 21, 3)
    )
    out = []
    for rc in (rig["left"], rig["right"]):
        pc = rc.rig_to_camera(hand.reshape(-1, 3)).reshape(hands, 21, 3)
        pix, valid = rc.camera.project(pc)
        assert valid.all()
        boxes = square_boxes(np.concatenate([pix.min(1), pix.max(1)], axis=1), 1.3)
        rot = virtual_camera_rotations(rc.camera, boxes)
        meta = metadata_vectors(rc.camera, boxes)
        px, _ = camera_to_crop_pixels(rc.camera, boxes, pc)
        out.append({"rc": rc, "rot": rot, "meta": meta, "px": px, "kv": camera_to_virtual(rot, pc)})
    a, b = out
    r_ab, t_ab = stereo_extrinsics(a["rot"], a["rc"].T_rig_cam, b["rot"], b["rc"].T_rig_cam)
    return a, b, stereo_vectors(r_ab, t_ab)


def test_crop_rays_point_at_the_keypoints_and_match_opencv(rng):
    a, _, _ = _views(rng)
    rays = crop_rays(a["px"], a["meta"])
    unit = a["kv"] / np.linalg.norm(a["kv"], axis=-1, keepdims=True)
    np.testing.assert_allclose(rays, unit, atol=1e-9)
    # OpenCV's fisheye undistortion of the same crop pixels gives the same camera-frame rays
    cam = a["rc"].camera
    for n in range(len(rays)):
        k_crop = a["meta"][n, 15:24].reshape(3, 3)
        und = cv2.fisheye.undistortPoints(
            a["px"][n][None].astype(np.float64), k_crop, cam.distortion.reshape(4, 1)
        )[0]
        ray_cv = np.concatenate([und, np.ones((21, 1))], axis=1)
        ray_cv /= np.linalg.norm(ray_cv, axis=1, keepdims=True)
        np.testing.assert_allclose(ray_cv @ a["rot"][n].T, rays[n], atol=1e-7)
    with pytest.raises(ValueError, match="metadata"):
        crop_rays(a["px"], a["meta"][:1])


def test_crop_rays_of_crops_through_two_lenses(rng):
    a, _, _ = _views(rng, hands=2)
    meta = np.concatenate([a["meta"], a["meta"]])
    other = np.array([0.02, -0.01, 0.004, -0.001])
    meta[2:, 24:28] = other  # the second lens: the same pixels mean other rays
    rays = crop_rays(np.concatenate([a["px"], a["px"]]), meta)
    np.testing.assert_allclose(rays[:2], crop_rays(a["px"], a["meta"]), atol=1e-12)
    np.testing.assert_allclose(rays[2:], crop_rays(a["px"], meta[2:]), atol=1e-12)
    assert np.abs(rays[2:] - rays[:2]).max() > 1e-4


def test_one_view_moves_keypoints_onto_their_rays_and_keeps_depth(rng):
    truth = rng.normal([0.0, 0.0, 0.5], 0.04, (21, 3))
    rays = truth / np.linalg.norm(truth, axis=1, keepdims=True)
    pred = truth + rng.normal(0, 0.01, truth.shape)
    sharp = fuse_keypoints(pred, 0.01, [RayView(np.zeros(3), rays, np.full(21, 1e-6))])
    # on the ray (distance from it ~ 1e-6 rad x 0.5 m), at the prediction's depth along it
    off = sharp - (sharp * rays).sum(1, keepdims=True) * rays
    assert np.linalg.norm(off, axis=1).max() < 1e-5
    np.testing.assert_allclose((sharp * rays).sum(1), (pred * rays).sum(1), atol=1e-5)
    # a ray far less certain than the prediction leaves it where it was; inf ignores it
    loose = fuse_keypoints(pred, 0.01, [RayView(np.zeros(3), rays, np.full(21, 10.0))])
    np.testing.assert_allclose(loose, pred, atol=1e-5)
    same = fuse_keypoints(pred, 0.01, [RayView(np.zeros(3), rays, np.full(21, np.inf))])
    np.testing.assert_allclose(same, pred, atol=1e-12)
    np.testing.assert_allclose(fuse_keypoints(pred, 0.01, []), pred, atol=1e-12)
    with pytest.raises(ValueError, match="sigma_3d"):
        fuse_keypoints(pred, -1.0, [])
    with pytest.raises(ValueError, match=r"views\[0\].rays"):
        fuse_keypoints(pred, 0.01, [RayView(np.zeros(3), rays[:5], np.ones(21))])


def test_two_views_triangulate_as_opencv_does(rng):
    a, b, stereo = _views(rng)
    # the prediction is off by centimetres and trusted little: the rays decide
    pred = a["kv"] + rng.normal(0, 0.02, a["kv"].shape)
    meta = np.concatenate([a["meta"], b["meta"]])
    px = np.concatenate([a["px"], b["px"]])
    n = len(pred)
    pairs = np.stack([np.arange(n), np.arange(n, 2 * n)], 1)
    loose_prior = np.full((n, 21), 2 * np.log(1.0))  # sigma_3d = 1 m
    tight_rays = RayFusionSettings(spread_scale=1e-2, min_sigma_px=1e-2, border_px=0.0)
    spread = np.ones((2 * n, 21))
    views = ray_views(px, spread, meta, tight_rays)
    got = fuse_pairs(pred, loose_prior, pairs, stereo, views)
    np.testing.assert_allclose(got, a["kv"], atol=2e-5)
    # OpenCV's DLT on the same (undistorted) rays, in view a's virtual frame
    r_ab, t_ab = stereo[:, :9].reshape(-1, 3, 3), stereo[:, 9:]
    for j in range(n):
        ra = crop_rays(a["px"][j : j + 1], a["meta"][j : j + 1])[0]
        rb = crop_rays(b["px"][j : j + 1], b["meta"][j : j + 1])[0]
        pa = np.hstack([np.eye(3), np.zeros((3, 1))])
        pb = np.hstack([r_ab[j], t_ab[j][:, None]])
        h = cv2.triangulatePoints(pa, pb, (ra[:, :2] / ra[:, 2:]).T, (rb[:, :2] / rb[:, 2:]).T)
        np.testing.assert_allclose((h[:3] / h[3]).T, got[j], atol=2e-5)
    # one view only (mono): the depth along each ray stays the prediction's
    mono = fuse_crops(pred, loose_prior, ray_views(a["px"], spread[:n], a["meta"], tight_rays))
    rays = crop_rays(a["px"], a["meta"])
    np.testing.assert_allclose((mono * rays).sum(-1), (pred * rays).sum(-1), atol=1e-5)
    off = mono - (mono * rays).sum(-1, keepdims=True) * rays
    assert np.linalg.norm(off, axis=-1).max() < 1e-5
    # one frame's crops and pairs at once give the same; disabled: the 3D heads as they are
    outputs = {
        "keypoints": np.concatenate([pred, pred]),
        "logvar": np.concatenate([loose_prior] * 2),
    }
    outputs.update(pair_keypoints=pred, pair_logvar=loose_prior, keypoints_2d=px)
    outputs["keypoints_2d_spread"] = spread
    frame_mono, frame_pairs = fuse_frame(outputs, meta, pairs, stereo, tight_rays)
    np.testing.assert_allclose(frame_pairs, got, atol=1e-12)
    # (the crops and the pairs go through one batched solve; each crop as fuse_crops has it)
    views_all = ray_views(px, spread, meta, tight_rays)
    np.testing.assert_allclose(
        frame_mono, fuse_crops(outputs["keypoints"], outputs["logvar"], views_all), atol=1e-12
    )
    np.testing.assert_allclose(frame_mono[:n], mono, atol=1e-12)
    off_settings = RayFusionSettings(enabled=False)
    np.testing.assert_array_equal(fuse_frame(outputs, meta, pairs, stereo, off_settings)[1], pred)


def test_keypoints_at_the_crop_border_are_not_used(rng):
    a, _, _ = _views(rng, hands=1)
    pred = a["kv"] + rng.normal(0, 0.01, a["kv"].shape)
    px = a["px"].copy()
    px[0, :5] = [1.0, 64.0]  # where the 2D head puts a keypoint outside the crop
    views = ray_views(px, np.ones((1, 21)), a["meta"], RayFusionSettings())
    got = fuse_crops(pred, np.zeros((1, 21)), views)
    np.testing.assert_allclose(got[0, :5], pred[0, :5], atol=1e-12)
    assert np.abs(got[0, 5:] - pred[0, 5:]).max() > 1e-4


def test_settings_and_sigma_conversion():
    with pytest.raises(ValueError, match="spread_scale"):
        RayFusionSettings(spread_scale=0.0)
    with pytest.raises(ValueError, match="min_sigma_px"):
        RayFusionSettings(min_sigma_px=float("nan"))
    with pytest.raises(ValueError, match="border_px"):
        RayFusionSettings(border_px=70.0)
    meta = np.zeros((2, 28))
    meta[:, 15] = [200.0, 400.0]
    np.testing.assert_allclose(
        pixel_sigma_to_angle(np.ones((2, 3)), meta), [[0.005] * 3, [0.0025] * 3]
    )
