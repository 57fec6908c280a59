"""Rig files: direg3d JSON, Kalibr camchains and OpenCV FileStorage, with clear errors."""

import json
import math

import numpy as np
import pytest
import yaml

from direg3d.geometry import Rig, default_rig, load_opencv_camera, save_opencv_camera
from direg3d.geometry.rig import RigCamera


def assert_rigs_equal(a: Rig, b: Rig, atol=1e-12):
    assert a.names == b.names
    for ca, cb in zip(a, b, strict=True):
        assert ca.camera == cb.camera
        np.testing.assert_allclose(ca.T_rig_cam, cb.T_rig_cam, atol=atol)


def test_default_rig_covers_about_180_degrees():
    rig = default_rig()
    assert rig.names == ("left", "right")
    yaw = []
    for cam in rig:
        c = cam.camera
        assert (c.width, c.height) == (640, 480)
        edge = [0.0, c.cy] if cam.name == "left" else [c.width - 1.0, c.cy]
        ray, ok = c.unproject(np.array([edge]))
        ray_rig = cam.T_rig_cam[:3, :3] @ ray[0]
        yaw.append(math.degrees(math.atan2(ray_rig[0], ray_rig[2])))
        # pitched down: the optical axis points below the horizon (+y is down)
        assert (cam.T_rig_cam[:3, :3] @ [0, 0, 1])[1] > 0.2
    assert 170 <= yaw[1] - yaw[0] <= 200


def test_json_round_trip(tmp_path):
    rig = default_rig()
    rig.save(tmp_path / "rig.json")
    assert_rigs_equal(Rig.load(tmp_path / "rig.json"), rig)


def test_kalibr_import(fixtures_dir):
    rig = Rig.from_kalibr(fixtures_dir / "kalibr-camchain-stereo-fisheye.yaml", ("left", "right"))
    left, right = rig["left"], rig["right"]
    assert left.camera.fx == 239.61 and left.camera.k == (0.0213, -0.0047, 0.0009, -0.0002)
    assert (right.camera.width, right.camera.height) == (640, 480)
    np.testing.assert_array_equal(left.T_rig_cam, np.eye(4))
    t_c1_c0 = right.T_cam_rig
    rounded = np.array([[0.8661, -0.0102, -0.4998], [0.0089, 0.9999, -0.0051], [0.4998, 0, 0.8661]])
    np.testing.assert_allclose(t_c1_c0[:3, :3], rounded, atol=2e-3)  # re-orthonormalised
    np.testing.assert_allclose(t_c1_c0[:3, :3] @ t_c1_c0[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t_c1_c0[:3, 3], [0.0893, -0.0004, -0.0241])


def test_read_takes_either_kind_of_rig_file(tmp_path, fixtures_dir):
    kalibr = Rig.read(fixtures_dir / "kalibr-camchain-stereo-fisheye.yaml")
    assert_rigs_equal(kalibr, Rig.from_kalibr(fixtures_dir / "kalibr-camchain-stereo-fisheye.yaml"))
    default_rig().save(tmp_path / "rig.json")
    assert Rig.read(tmp_path / "rig.json").names == default_rig().names
    with pytest.raises(ValueError, match="nope.yaml"):
        Rig.read(tmp_path / "nope.yaml")


def test_subset_keeps_the_named_cameras_in_order():
    rig = default_rig()
    sub = rig.subset(["right"])
    assert sub.names == ("right",) and sub["right"] is rig["right"]
    assert rig.subset(("right", "left")).names == ("right", "left")
    with pytest.raises(KeyError, match="nope"):
        rig.subset(("nope",))
    with pytest.raises(ValueError, match="distinct"):
        rig.subset(("left", "left"))


def test_kalibr_round_trip(tmp_path, fixtures_dir):
    rig = Rig.from_kalibr(fixtures_dir / "kalibr-camchain-stereo-fisheye.yaml")
    rig.to_kalibr(tmp_path / "out.yaml")
    assert_rigs_equal(Rig.from_kalibr(tmp_path / "out.yaml"), rig, atol=1e-12)
    default_rig().to_kalibr(tmp_path / "d.yaml")
    back = Rig.from_kalibr(tmp_path / "d.yaml", ("left", "right"), default_rig()["left"].T_rig_cam)
    assert_rigs_equal(back, default_rig(), atol=1e-12)


def test_opencv_import_and_round_trip(tmp_path, fixtures_dir):
    cam = load_opencv_camera(fixtures_dir / "opencv-fisheye-calibration.yml")
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (239.61, 239.83, 321.27, 242.05)
    assert cam.k == (0.0213, -0.0047, 0.0009, -0.0002)
    save_opencv_camera(cam, tmp_path / "c.yml")
    assert load_opencv_camera(tmp_path / "c.yml") == cam
    rig = Rig.from_opencv({"left": (tmp_path / "c.yml", np.eye(4))})
    assert rig["left"].camera == cam


def _kalibr(fixtures_dir):
    return yaml.safe_load((fixtures_dir / "kalibr-camchain-stereo-fisheye.yaml").read_text())


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["cam0"].pop("intrinsics"), r"missing key 'cam0.intrinsics'"),
        (lambda d: d["cam1"].__setitem__("intrinsics", [1, 2, "x", 4]), r"'cam1.intrinsics'.*'x'"),
        (lambda d: d["cam0"].__setitem__("distortion_model", "radtan"), r"radtan"),
        (lambda d: d["cam0"].__setitem__("intrinsics", [-5, 240, 320, 240]), r"cam0.*fx"),
        (
            lambda d: d["cam1"].__setitem__(
                "T_cn_cnm1", [[1, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
            ),
            r"T_cn_cnm1.*expected a rotation matrix",
        ),
        (lambda d: d["cam1"].__setitem__("T_cn_cnm1", [[1, 0], [0, 1]]), r"T_cn_cnm1.*4x4"),
    ],
)
def test_kalibr_malformed(tmp_path, fixtures_dir, edit, match):
    data = _kalibr(fixtures_dir)
    edit(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ValueError, match=match) as info:
        Rig.from_kalibr(path)
    assert str(path) in str(info.value)


def test_kalibr_not_yaml(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("cam0: [unclosed\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        Rig.from_kalibr(path)


def test_opencv_malformed(tmp_path, fixtures_dir):
    text = (fixtures_dir / "opencv-fisheye-calibration.yml").read_text()
    missing = tmp_path / "missing.yml"
    missing.write_text(text.replace("distortion_coefficients", "dist_coeffs"))
    with pytest.raises(ValueError, match=r"missing.yml: missing key 'distortion_coefficients'"):
        load_opencv_camera(missing)
    short = tmp_path / "short.yml"
    short.write_text(text.replace("rows: 4", "rows: 2").replace(", 9.e-04, -2.e-04", ""))
    with pytest.raises(ValueError, match=r"short.yml: key 'distortion_coefficients'"):
        load_opencv_camera(short)
    garbled = tmp_path / "garbled.yml"
    garbled.write_text(text.replace("-2.e-04 ]", "-2.e-04,, ]"))
    with pytest.raises(ValueError, match="garbled.yml: not a readable OpenCV FileStorage"):
        load_opencv_camera(garbled)
    with pytest.raises(ValueError, match="no such calibration file"):
        load_opencv_camera(tmp_path / "nope.yml")


def test_json_malformed(tmp_path):
    data = default_rig().to_dict()
    data["cameras"][1]["fx"] = "fast"
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(data))
    with pytest.raises(
        ValueError, match=r"rig.json: key 'cameras\[1\].fx': expected a number, got 'fast'"
    ):
        Rig.load(path)
    data = default_rig().to_dict()
    data["cameras"][0]["T_rig_cam"][0][0] = 3.0
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"cameras\[0\].T_rig_cam.*rotation"):
        Rig.load(path)
    path.write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        Rig.load(path)


def test_rig_lookup_errors():
    rig = default_rig()
    with pytest.raises(KeyError, match="'middle' is not in the rig"):
        rig["middle"]
    with pytest.raises(ValueError, match="unique names"):
        Rig((rig["left"], rig["left"]))
    with pytest.raises(ValueError, match="T_rig_cam"):
        RigCamera("x", rig["left"].camera, np.eye(3))
