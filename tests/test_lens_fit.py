"""Other lens models fitted by the runtime's Kannala-Brandt lens (geometry/lens_fit.py), and the
Kalibr importer that uses them; OpenCV is the reference for the pinhole model."""

import cv2
import numpy as np
import pytest
import yaml

from direg3d.geometry import Rig, default_rig
from direg3d.geometry.lens_fit import (
    double_sphere_project,
    double_sphere_unproject,
    fit_kannala_brandt,
    pinhole_unproject,
)

# a double sphere fisheye of about 235 degrees over a 640x480 image (Basalt-like values)
DS = dict(fx=180.0, fy=181.0, cx=321.0, cy=239.0, xi=-0.2, alpha=0.6)


def _pixels(n=500, seed=0, w=640, h=480):
    return np.random.default_rng(seed).random((n, 2)) * [w - 1, h - 1]


def test_double_sphere_round_trip_and_its_pinhole_case_against_opencv():
    px = _pixels()
    rays, ok = double_sphere_unproject(px, **DS)
    assert ok.all()
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    back, ok = double_sphere_project(rays * 0.7, **DS)  # any depth along the ray
    assert ok.all()
    np.testing.assert_allclose(back, px, atol=1e-9)
    # xi = 0, alpha = 0: the pinhole camera
    pts = np.random.default_rng(1).normal(0, 0.3, (50, 3)) + [0, 0, 1]
    pin, ok = double_sphere_project(pts, 300.0, 310.0, 320.0, 240.0, 0.0, 0.0)
    k = np.array([[300.0, 0, 320.0], [0, 310.0, 240.0], [0, 0, 1]])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, np.zeros(4))
    assert ok.all()
    np.testing.assert_allclose(pin, ref.reshape(-1, 2), atol=1e-9)


def test_pinhole_unproject_inverts_opencvs_projection():
    k = np.array([[400.0, 0, 318.0], [0, 401.0, 243.0], [0, 0, 1]])
    d = np.array([-0.12, 0.03, 0.0008, -0.0005, -0.002])
    px = _pixels()
    rays, ok = pinhole_unproject(px, k, d)
    assert ok.all()
    back, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k, d)
    np.testing.assert_allclose(back.reshape(-1, 2), px, atol=0.05)


def test_fit_recovers_a_kannala_brandt_lens_exactly():
    cam = default_rig()["left"].camera
    fit = fit_kannala_brandt(cam.unproject, cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    assert fit.max_px < 1e-6 and fit.uncovered == 0
    np.testing.assert_allclose(fit.camera.k, cam.k, atol=1e-9)
    assert fit.camera.fx == pytest.approx(cam.fx) and fit.camera.cx == pytest.approx(cam.cx)


def test_fit_follows_a_double_sphere_fisheye_over_the_whole_image():
    d = DS

    def source(px):
        return double_sphere_unproject(px, d["fx"], d["fy"], d["cx"], d["cy"], d["xi"], d["alpha"])

    fit = fit_kannala_brandt(source, 640, 480, d["fx"], d["fy"], d["cx"], d["cy"])
    assert fit.samples == 81 * 61 and fit.uncovered == 0 and fit.max_px < 0.05
    assert np.degrees(fit.camera.max_theta) > 110  # the corners see past 90 degrees
    corners = np.array([[-0.5, -0.5], [639.49, -0.5], [-0.5, 479.49], [639.49, 479.49]])
    assert fit.camera.unproject(corners)[1].all()  # the fitted lens reaches the image's corners
    # off the fit's grid: the fitted camera, and OpenCV's fisheye model with its coefficients
    # (which takes rays in front of the camera only: theta < 90 degrees)
    px = _pixels(seed=3)
    rays, _ = source(px)
    fitted, ok = fit.camera.project(rays)
    assert ok.all() and np.abs(fitted - px).max() < 0.05
    c, front = fit.camera, rays[:, 2] > 0.05
    k = np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1]])
    ref, _ = cv2.fisheye.projectPoints(rays[front, None], np.zeros(3), np.zeros(3), k, c.k)
    np.testing.assert_allclose(ref.reshape(-1, 2), px[front], atol=0.05)


def _camchain(tmp_path, cam0: dict) -> str:
    cam1 = dict(cam0, T_cn_cnm1=[[1, 0, 0, -0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump({"cam0": cam0, "cam1": cam1}))
    return path


def test_kalibr_double_sphere_and_radtan_cameras_are_fitted(tmp_path):
    ds = {
        "camera_model": "ds", "distortion_model": "none", "distortion_coeffs": [],
        "intrinsics": [DS["xi"], DS["alpha"], DS["fx"], DS["fy"], DS["cx"], DS["cy"]],
        "resolution": [640, 480],
    }  # fmt: skip
    rig = Rig.read(_camchain(tmp_path, ds))
    cam = rig["cam0"].camera
    px = _pixels(seed=4)
    rays, _ = double_sphere_unproject(px, **DS)
    fitted, ok = cam.project(rays)
    assert ok.all() and np.abs(fitted - px).max() < 0.05
    assert np.linalg.norm(rig["cam1"].T_rig_cam[:3, 3]) == pytest.approx(0.1)
    radtan = {
        "camera_model": "pinhole", "distortion_model": "radtan",
        "distortion_coeffs": [-0.05, 0.004, 0.0, 0.0], "intrinsics": [420.0, 420.0, 320.0, 240.0],
        "resolution": [640, 480],
    }  # fmt: skip
    cam = Rig.from_kalibr(_camchain(tmp_path, radtan))["cam0"].camera
    k = np.array([[420.0, 0, 320.0], [0, 420.0, 240.0], [0, 0, 1]])
    rays, _ = pinhole_unproject(px, k, np.array(radtan["distortion_coeffs"]))
    fitted, ok = cam.project(rays)
    assert ok.all() and np.abs(fitted - px).max() < 0.5


def test_kalibr_lens_the_fit_cannot_follow_is_refused(tmp_path):
    skewed = {
        "camera_model": "pinhole", "distortion_model": "radtan",
        "distortion_coeffs": [-0.25, 0.07, 0.004, -0.003], "intrinsics": [260.0, 260.0, 320, 240],
        "resolution": [640, 480],
    }  # fmt: skip
    with pytest.raises(ValueError, match=r"cam0.camera_model.*px off at worst.*max_fit_error_px"):
        Rig.from_kalibr(_camchain(tmp_path, skewed))
    # a looser tolerance is the caller's choice
    assert Rig.from_kalibr(_camchain(tmp_path, skewed), max_fit_error_px=50.0)["cam0"]
    with pytest.raises(ValueError, match="expected pinhole \\+ equidistant, ds \\+ none"):
        Rig.from_kalibr(_camchain(tmp_path, dict(skewed, camera_model="omni")))


def _opencv_file(path, k, d, fisheye_flag=None):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", k)
    fs.write("distortion_coefficients", np.asarray(d, np.float64).reshape(-1, 1))
    if fisheye_flag is not None:
        fs.write("fisheye_model", fisheye_flag)
    fs.release()
    return path


def test_opencv_pinhole_files_are_fitted_and_four_coefficients_stay_fisheye(tmp_path):
    from direg3d.geometry import load_opencv_camera

    k = np.array([[420.0, 0, 320.0], [0, 421.0, 240.0], [0, 0, 1]])
    rational = [-0.05, 0.004, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0]
    cam = load_opencv_camera(_opencv_file(tmp_path / "r.yml", k, rational))
    px = _pixels(seed=5)
    rays, _ = pinhole_unproject(px, k, np.array(rational))
    fitted, ok = cam.project(rays)
    assert ok.all() and np.abs(fitted - px).max() < 0.5
    flagged = load_opencv_camera(_opencv_file(tmp_path / "p.yml", k, rational[:4], 0))
    assert flagged.k != tuple(rational[:4])  # fitted, not read as fisheye coefficients
    fisheye = load_opencv_camera(_opencv_file(tmp_path / "f.yml", k, [0.02, -0.004, 0.0, 0.0]))
    assert fisheye.k == (0.02, -0.004, 0.0, 0.0) and fisheye.fx == 420.0
    skewed = [-0.25, 0.07, 0.004, -0.003, 0.0]
    with pytest.raises(ValueError, match="distortion_coefficients.*px off at worst"):
        wide = np.array([[260.0, 0, 320.0], [0, 260.0, 240.0], [0, 0, 1]])
        load_opencv_camera(_opencv_file(tmp_path / "s.yml", wide, skewed))
