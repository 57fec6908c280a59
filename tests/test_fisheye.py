"""FisheyeCamera against OpenCV's cv2.fisheye on many random lenses up to the edge of the FOV."""

import math

import cv2
import numpy as np
import pytest

from direg3d.geometry import FisheyeCamera, default_rig, monotonic_theta_limit


def random_camera(rng: np.random.Generator) -> FisheyeCamera:
    k = (
        rng.uniform(-0.05, 0.08),
        rng.uniform(-0.03, 0.02),
        rng.uniform(-0.01, 0.01),
        rng.uniform(-0.003, 0.003),
    )
    f = rng.uniform(150, 450)
    return FisheyeCamera(
        f * rng.uniform(0.98, 1.02), f, rng.uniform(280, 360), rng.uniform(200, 280), k, 640, 480
    )


def random_points(rng: np.random.Generator, n: int, max_theta: float) -> np.ndarray:
    """Points in front of the camera with angles up to ``max_theta`` (incl. the axis and edge)."""
    theta = rng.uniform(0, max_theta, n)
    theta[:3] = [0.0, 1e-7, max_theta * (1 - 1e-9)]
    phi = rng.uniform(-math.pi, math.pi, n)
    depth = rng.uniform(0.05, 3.0, n)
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    return rays * depth[:, None]


def test_project_matches_opencv(rng):
    worst = 0.0
    for _ in range(60):
        cam = random_camera(rng)
        # OpenCV's atan(r) model is only defined in front of the camera: test up to 89.9 deg.
        pts = random_points(rng, 3000, min(cam.valid_theta, math.radians(89.9)))
        ours, valid = cam.project(pts)
        ref, _ = cv2.fisheye.projectPoints(
            pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.distortion
        )
        assert valid.all()
        worst = max(worst, np.abs(ours - ref.reshape(-1, 2)).max())
    print(f"max |ours - cv2.fisheye.projectPoints| = {worst:.3g} px")
    assert worst <= 1e-6


def test_unproject_matches_opencv_and_round_trips(rng):
    worst_cv, worst_rt = 0.0, 0.0
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for _ in range(60):
        cam = random_camera(rng)
        pts = random_points(rng, 3000, min(cam.valid_theta, math.radians(89.0)))
        true_rays = pts / np.linalg.norm(pts, axis=1, keepdims=True)
        pix, _ = cam.project(pts)
        rays, valid = cam.unproject(pix)
        assert valid.all()
        angle = np.arccos(np.clip(np.sum(rays * true_rays, axis=1), -1, 1))
        # arccos loses precision near 1: use the cross product's norm for small angles
        angle = np.arcsin(np.clip(np.linalg.norm(np.cross(rays, true_rays), axis=1), 0, 1))
        worst_rt = max(worst_rt, angle.max())
        ref = cv2.fisheye.undistortPoints(
            pix.reshape(-1, 1, 2), cam.K, cam.distortion, criteria=criteria
        ).reshape(-1, 2)
        ref_rays = np.concatenate([ref, np.ones((len(ref), 1))], 1)
        ref_rays /= np.linalg.norm(ref_rays, axis=1, keepdims=True)
        cv_angle = np.arcsin(np.clip(np.linalg.norm(np.cross(rays, ref_rays), axis=1), 0, 1))
        # OpenCV clamps theta_d to pi / 2 in undistortPoints: compare where it does not.
        theta_d = np.hypot((pix[:, 0] - cam.cx) / cam.fx, (pix[:, 1] - cam.cy) / cam.fy)
        inside = theta_d < math.pi / 2
        assert inside.mean() > 0.6
        worst_cv = max(worst_cv, cv_angle[inside].max())
    print(f"round trip max {worst_rt:.3g} rad; vs cv2.fisheye.undistortPoints {worst_cv:.3g} rad")
    assert worst_rt <= 1e-9
    assert worst_cv <= 1e-9


def test_unit_rays_and_norm(rng):
    cam = default_rig()["left"].camera
    pix = rng.uniform([0, 0], [640, 480], (1000, 2))
    rays, valid = cam.unproject(pix)
    np.testing.assert_allclose(np.linalg.norm(rays[valid], axis=1), 1.0, atol=1e-12)


def test_beyond_90_degrees_without_opencv(rng):
    # A wide lens whose valid angle exceeds 90 degrees: our atan2 model keeps working there.
    cam = FisheyeCamera(200, 200, 320, 240, (0.01, 0.0, 0.0, 0.0), 640, 480, math.radians(110))
    assert cam.valid_theta == pytest.approx(math.radians(110))
    pts = random_points(rng, 2000, math.radians(109.9))
    pix, valid = cam.project(pts)
    assert valid.all()
    rays, ok = cam.unproject(pix)
    assert ok.all()
    np.testing.assert_allclose(rays, pts / np.linalg.norm(pts, axis=1, keepdims=True), atol=1e-10)


def test_validity_mask():
    cam = default_rig()["left"].camera
    pts = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [1.0, 0, 0.01], [0, 0, 0]])
    _, valid = cam.project(pts)
    assert valid.tolist() == [True, False, False, True, False]
    # pixels beyond theta_d(valid_theta) have no ray
    rays, valid = cam.unproject(np.array([[cam.cx + 1000, cam.cy], [cam.cx, cam.cy]]))
    assert valid.tolist() == [False, True]
    assert np.isnan(rays[0]).all()


@pytest.mark.parametrize(
    "k", [(0.0, 0.0, 0.0, 0.0), (-0.3, 0.0, 0.0, 0.0), (0.05, -0.01, 0.0, 0.0)]
)
def test_in_lens_agrees_with_unproject(rng, k):
    cam = FisheyeCamera(200, 210, 320, 240, k, 640, 480)
    pix = rng.uniform(-1500, 2000, (4000, 2))
    in_lens = cam.in_lens(pix)
    assert in_lens.any() and not in_lens.all()
    np.testing.assert_array_equal(in_lens, cam.unproject(pix)[1])
    assert cam.in_lens(np.array([cam.cx, cam.cy])) and cam.in_lens(pix).shape == (4000,)


def test_monotonic_limit_caps_valid_angle():
    k = (-0.3, 0.0, 0.0, 0.0)  # slope 1 - 0.9 theta^2 falls to 0.1 at 1 rad
    assert monotonic_theta_limit(k) == pytest.approx(1.0, abs=1e-3)
    cam = FisheyeCamera(200, 200, 320, 240, k, 640, 480)
    assert cam.valid_theta < math.radians(58)


def test_monotonic_limit_is_the_first_sample_below_the_least_slope():
    # the in-place evaluation gives exactly the definition: the sample before the first of
    # 20,001 angles in [0, pi] where d theta_d / d theta < MIN_SLOPE (pi where there is none)
    from direg3d.geometry.fisheye import MIN_SLOPE

    theta = np.linspace(0.0, math.pi, 20001)
    t2 = theta * theta
    rng = np.random.default_rng(3)
    capped = 0
    for _ in range(300):
        k = rng.normal(0, [0.05, 0.02, 0.005, 0.001]) * rng.choice([0.1, 1.0, 5.0, 20.0])
        slope = 1.0 + t2 * (3.0 * k[0] + t2 * (5.0 * k[1] + t2 * (7.0 * k[2] + t2 * 9.0 * k[3])))
        bad = np.flatnonzero(slope < MIN_SLOPE)
        want = math.pi if bad.size == 0 else float(theta[max(bad[0] - 1, 0)])
        assert monotonic_theta_limit(k) == want
        capped += bad.size > 0
    assert 50 < capped < 250  # both kinds of lens were drawn


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"fx": -1.0}, "fx"),
        ({"fy": float("nan")}, "fy"),
        ({"k": (0.1, 0.2)}, "k"),
        ({"width": 0}, "width"),
        ({"height": 10.5}, "height"),
    ],
)
def test_bad_camera_parameters(kwargs, match):
    base = {"fx": 200.0, "fy": 200.0, "cx": 320.0, "cy": 240.0, "k": (0, 0, 0, 0)}
    with pytest.raises(ValueError, match=match):
        FisheyeCamera(**{**base, **kwargs})


def test_bad_point_shape():
    cam = default_rig()["left"].camera
    with pytest.raises(ValueError, match=r"points: expected shape \(\.\.\., 3\), got \(4, 2\)"):
        cam.project(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="pixels"):
        cam.unproject(np.zeros((4, 3)))
