"""Camera rigs: named fisheye cameras with their ``T_rig_cam`` (camera -> rig frame).

JSON schema (``format: direg3d-rig``, ``version: 1``)::

    {
      "format": "direg3d-rig", "version": 1, "name": "default-hmd",
      "cameras": [
        {"name": "left", "model": "kannala_brandt", "width": 640, "height": 480,
         "fx": 240.0, "fy": 240.0, "cx": 319.5, "cy": 239.5, "k": [k1, k2, k3, k4],
         "max_theta_deg": 90.0,
         "T_rig_cam": [[r00, r01, r02, tx], [r10, r11, r12, ty], [r20, r21, r22, tz], [0, 0, 0, 1]]}
      ]
    }

Translations are in metres. Importers: Kalibr camchains (``pinhole`` + ``equidistant``, and
double sphere or ``pinhole`` + ``radtan`` lenses fitted by a Kannala-Brandt one,
``geometry/lens_fit.py``) and OpenCV FileStorage files (``cv2.fisheye.calibrate``'s, and
pinhole ones fitted the same way). Errors name the file, the key and the bad value.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from direg3d.geometry._checks import check_rotation
from direg3d.geometry.fisheye import FisheyeCamera
from direg3d.geometry.lens_fit import MAX_FIT_ERROR_PX, fit_double_sphere, fit_pinhole
from direg3d.geometry.transforms import invert_transform, make_transform, rotation_x, rotation_y

RIG_FORMAT = "direg3d-rig"
RIG_VERSION = 1


@dataclass(frozen=True, eq=False)
class RigCamera:
    """One camera of a rig.

    Parameters
    ----------
    name : str
    camera : FisheyeCamera
    T_rig_cam : np.ndarray, shape (4, 4), float64
        Maps camera coordinates to rig coordinates (metres): p_rig = R p_cam + t.
    """

    name: str
    camera: FisheyeCamera
    T_rig_cam: np.ndarray  # noqa: N815 - DESIGN.md's frame naming

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name: expected a non-empty string, got {self.name!r}")
        t = np.asarray(self.T_rig_cam, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"T_rig_cam of camera {self.name!r}: expected (4, 4), got {t.shape}")
        if not np.isfinite(t).all() or np.abs(t[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise ValueError(
                f"T_rig_cam of camera {self.name!r}: expected a finite rigid transform with last "
                f"row [0, 0, 0, 1], got {t.tolist()}"
            )
        t = make_transform(check_rotation(t[:3, :3], f"T_rig_cam of {self.name!r}"), t[:3, 3])
        t.setflags(write=False)
        object.__setattr__(self, "T_rig_cam", t)

    @property
    def T_cam_rig(self) -> np.ndarray:  # noqa: N802
        """Rig -> camera transform, shape (4, 4)."""
        return invert_transform(self.T_rig_cam)

    def rig_to_camera(self, points: np.ndarray) -> np.ndarray:
        """Rig-frame points (..., 3) -> this camera's frame."""
        t = self.T_rig_cam
        return (np.asarray(points, dtype=np.float64) - t[:3, 3]) @ t[:3, :3]

    def camera_to_rig(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) -> rig frame."""
        t = self.T_rig_cam
        return np.asarray(points, dtype=np.float64) @ t[:3, :3].T + t[:3, 3]

    def to_dict(self) -> dict:
        return {"name": self.name, **self.camera.to_dict(), "T_rig_cam": self.T_rig_cam.tolist()}


@dataclass(frozen=True, eq=False)
class Rig:
    """Named cameras of one headset, in a fixed order (the order of the network's views)."""

    cameras: tuple[RigCamera, ...]
    name: str = "rig"

    def __post_init__(self) -> None:
        cams = tuple(self.cameras)
        if not cams:
            raise ValueError("cameras: expected at least one camera, got none")
        names = [c.name for c in cams]
        if len(set(names)) != len(names):
            raise ValueError(f"cameras: expected unique names, got {names}")
        object.__setattr__(self, "cameras", cams)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def __getitem__(self, name: str) -> RigCamera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"camera {name!r} is not in the rig (cameras: {list(self.names)})")

    def __contains__(self, name: object) -> bool:
        return name in self.names

    def __iter__(self) -> Iterator[RigCamera]:
        return iter(self.cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    def index(self, name: str) -> int:
        return self.names.index(self[name].name)

    @property
    def rotations(self) -> np.ndarray:
        """R_rig_cam of every camera, (K, 3, 3): what upright crops need (``prepare_views``)."""
        return np.stack([c.T_rig_cam[:3, :3] for c in self.cameras])

    def subset(self, names: tuple[str, ...] | list[str]) -> Rig:
        """The rig of the cameras ``names``, in that order, with their frames as they are (a
        headset with four tracking cameras gives the tracker the two that see the hands)."""
        names = tuple(names)
        if not names or len(set(names)) != len(names):
            raise ValueError(f"names: expected distinct camera names, got {names}")
        return Rig(tuple(self[n] for n in names), name=f"{self.name}-{'-'.join(names)}")

    def rolled(self, degrees: float) -> Rig:
        """The rig with every camera turned about its own optical axis by ``degrees`` (image
        content turns the other way); the camera centres and lenses stay."""
        from direg3d.geometry.transforms import rotation_z

        roll = rotation_z(np.radians(float(degrees)))
        cams = []
        for c in self.cameras:
            t = c.T_rig_cam.copy()
            t[:3, :3] = t[:3, :3] @ roll
            cams.append(RigCamera(c.name, c.camera, t))
        return Rig(tuple(cams), name=f"{self.name}-roll{float(degrees):g}")

    # ----------------------------------------------------------------- direg3d JSON
    def to_dict(self) -> dict:
        return {
            "format": RIG_FORMAT,
            "version": RIG_VERSION,
            "name": self.name,
            "cameras": [c.to_dict() for c in self.cameras],
        }

    def save(self, path: str | Path) -> None:
        """Write the rig as direg3d JSON (schema in this module's docstring)."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def from_dict(cls, data: Mapping, source: str = "<dict>") -> Rig:
        reader = _Reader(source)
        fmt = reader.get(data, "format", str)
        if fmt != RIG_FORMAT:
            reader.fail("format", fmt, f"expected {RIG_FORMAT!r}")
        version = reader.get(data, "version", int)
        if version != RIG_VERSION:
            reader.fail("version", version, f"expected {RIG_VERSION}")
        cams_data = reader.get(data, "cameras", list)
        cameras = []
        for i, cam in enumerate(cams_data):
            key = f"cameras[{i}]"
            if not isinstance(cam, Mapping):
                reader.fail(key, cam, "expected a mapping")
            model = reader.get(cam, "model", str, key)
            if model != "kannala_brandt":
                reader.fail(f"{key}.model", model, "expected 'kannala_brandt'")
            name = reader.get(cam, "name", str, key)
            fx, fy = reader.get(cam, "fx", float, key), reader.get(cam, "fy", float, key)
            cx, cy = reader.get(cam, "cx", float, key), reader.get(cam, "cy", float, key)
            k = tuple(reader.floats(cam, "k", 4, key))
            w, h = reader.get(cam, "width", int, key), reader.get(cam, "height", int, key)
            max_theta = math.radians(float(cam.get("max_theta_deg", 90.0)))
            with reader.context(key):
                camera = FisheyeCamera(fx, fy, cx, cy, k, w, h, max_theta)
            t = reader.matrix(cam, "T_rig_cam", (4, 4), key)
            with reader.context(f"{key}.T_rig_cam"):
                cameras.append(RigCamera(name, camera, t))
        return cls(tuple(cameras), name=str(data.get("name", "rig")))

    @classmethod
    def load(cls, path: str | Path) -> Rig:
        """Read direg3d JSON; a malformed file raises ``ValueError`` naming file, key and value."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise ValueError(f"{path}: cannot read the rig file: {exc.strerror}") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON: {exc}") from None
        if not isinstance(data, Mapping):
            raise ValueError(f"{path}: expected a JSON object at the top level")
        return cls.from_dict(data, str(path))

    @classmethod
    def read(cls, path: str | Path) -> Rig:
        """A rig file of either kind: a Kalibr camchain (``.yaml`` / ``.yml`` with ``cam0``,
        :meth:`from_kalibr`) or direg3d JSON (:meth:`load`); an unreadable one raises
        ``ValueError`` naming the file."""
        path = Path(path)
        try:
            if path.suffix in (".yaml", ".yml") and "cam0" in path.read_text():
                return cls.from_kalibr(path)
            return cls.load(path)
        except (OSError, UnicodeDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"rig {path}: cannot read it ({type(exc).__name__}: {exc})") from None

    # ----------------------------------------------------------------- Kalibr
    @classmethod
    def from_kalibr(
        cls,
        path: str | Path,
        names: tuple[str, ...] | None = None,
        T_rig_cam0=None,  # noqa: N803
        max_fit_error_px: float = MAX_FIT_ERROR_PX,
    ) -> Rig:
        """Import a Kalibr camchain: ``pinhole`` cameras with ``equidistant`` distortion (the
        runtime's lens model), or double sphere (``ds``, distortion ``none``) and ``pinhole``
        with ``radtan`` distortion, each fitted once by a Kannala-Brandt lens
        (``geometry/lens_fit.py``) and refused where the fit is off by more than
        ``max_fit_error_px`` anywhere on the image.

        Kalibr's ``T_cn_cnm1`` maps camera n-1 coordinates to camera n coordinates. The rig
        frame is cam0's frame unless ``T_rig_cam0`` (4, 4) is given. Nearly orthonormal
        rotations (rounded by hand) are re-orthonormalised; others are refused.
        """
        path = Path(path)
        reader = _Reader(str(path))
        try:
            data = yaml.safe_load(path.read_text())
        except OSError as exc:
            raise ValueError(f"{path}: cannot read the camchain: {exc.strerror}") from None
        except yaml.YAMLError as exc:
            raise ValueError(f"{path}: not valid YAML: {exc}") from None
        if not isinstance(data, Mapping):
            raise ValueError(f"{path}: expected a mapping of cam0, cam1, ...")
        keys = sorted((k for k in data if str(k).startswith("cam")), key=lambda k: int(k[3:]))
        if not keys or keys != [f"cam{i}" for i in range(len(keys))]:
            raise ValueError(f"{path}: expected keys cam0, cam1, ... got {list(data)}")
        names = tuple(names) if names is not None else tuple(keys)
        if len(names) != len(keys):
            raise ValueError(f"names: expected {len(keys)} names for {path}, got {names}")
        t_rig_prev = np.eye(4) if T_rig_cam0 is None else np.asarray(T_rig_cam0, float)
        cameras = []
        for i, key in enumerate(keys):
            cam = data[key]
            if not isinstance(cam, Mapping):
                reader.fail(key, cam, "expected a mapping")
            with reader.context(key):
                camera = _kalibr_camera(reader, cam, key, max_fit_error_px)
            if i == 0:
                t_rig_cam = t_rig_prev
            else:
                t_cn_cnm1 = reader.matrix(cam, "T_cn_cnm1", (4, 4), key)
                with reader.context(f"{key}.T_cn_cnm1"):
                    rot = check_rotation(t_cn_cnm1[:3, :3], "rotation")
                t_cn_cnm1 = make_transform(rot, t_cn_cnm1[:3, 3])
                t_rig_cam = t_rig_prev @ invert_transform(t_cn_cnm1)
            cameras.append(RigCamera(names[i], camera, t_rig_cam))
            t_rig_prev = cameras[-1].T_rig_cam
        return cls(tuple(cameras), name=path.stem)

    def to_kalibr(self, path: str | Path) -> None:
        """Write a Kalibr camchain; cam0 is the first camera, ``T_cn_cnm1`` chains the rest."""
        out: dict = {}
        prev = None
        for i, rc in enumerate(self.cameras):
            c = rc.camera
            entry: dict = {
                "camera_model": "pinhole",
                "distortion_coeffs": list(c.k),
                "distortion_model": "equidistant",
                "intrinsics": [c.fx, c.fy, c.cx, c.cy],
                "resolution": [c.width, c.height],
                "rostopic": f"/cam{i}/image_raw",
            }
            if prev is not None:
                entry["T_cn_cnm1"] = (rc.T_cam_rig @ prev.T_rig_cam).tolist()
            out[f"cam{i}"] = entry
            prev = rc
        Path(path).write_text(yaml.safe_dump(out, default_flow_style=None, sort_keys=True))

    # ----------------------------------------------------------------- OpenCV
    @classmethod
    def from_opencv(
        cls, cameras: Mapping[str, tuple[str | Path, np.ndarray]], name: str = "rig"
    ) -> Rig:
        """Rig from OpenCV calibration files (fisheye, or pinhole fitted: ``load_opencv_camera``):
        ``{name: (path, T_rig_cam)}``."""
        return cls(
            tuple(
                RigCamera(cam_name, load_opencv_camera(p), np.asarray(t, float))
                for cam_name, (p, t) in cameras.items()
            ),
            name=name,
        )


_KALIBR_LENSES = "pinhole + equidistant, ds + none, pinhole + radtan"


def _kalibr_camera(reader: _Reader, cam: Mapping, key: str, max_error_px: float) -> FisheyeCamera:
    """One Kalibr camera as a ``FisheyeCamera``: as it is, or fitted (``Rig.from_kalibr``)."""
    model = reader.get(cam, "camera_model", str, key)
    dist = reader.get(cam, "distortion_model", str, key)
    w, h = (int(v) for v in reader.floats(cam, "resolution", 2, key))
    if (model, dist) == ("pinhole", "equidistant"):
        fu, fv, pu, pv = reader.floats(cam, "intrinsics", 4, key)
        k = reader.floats(cam, "distortion_coeffs", 4, key)
        return FisheyeCamera(fu, fv, pu, pv, tuple(k), w, h)
    if (model, dist) == ("ds", "none"):
        xi, alpha, fu, fv, pu, pv = reader.floats(cam, "intrinsics", 6, key)
        fit = fit_double_sphere(fu, fv, pu, pv, xi, alpha, w, h)
    elif (model, dist) == ("pinhole", "radtan"):
        fu, fv, pu, pv = reader.floats(cam, "intrinsics", 4, key)
        d = reader.floats(cam, "distortion_coeffs", 4, key)
        fit = fit_pinhole(np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]]), d, w, h)
    else:
        reader.fail(f"{key}.camera_model", f"{model} + {dist}", f"expected {_KALIBR_LENSES}")
    why = fit.refusal(max_error_px)
    if why:
        reader.fail(f"{key}.camera_model", f"{model} + {dist}", why)
    return fit.camera


def load_opencv_camera(
    path: str | Path, max_fit_error_px: float = MAX_FIT_ERROR_PX
) -> FisheyeCamera:
    """Read ``camera_matrix``, ``distortion_coefficients``, ``image_width``/``image_height``
    from an OpenCV FileStorage file (YAML or XML).

    Four coefficients are a ``cv2.fisheye.calibrate`` lens (k1..k4), unless the file says
    ``fisheye_model: 0`` (as OpenCV's calibration sample writes); 5, 8, 12 or 14 are a pinhole
    lens (``cv2.calibrateCamera``: k1 k2 p1 p2 k3 ..., the rational model included), which is
    fitted by a Kannala-Brandt lens (``geometry/lens_fit.py``) and refused where the fit is
    more than ``max_fit_error_px`` off anywhere on the image."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such calibration file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        # OpenCV's parser reports malformed files as cv2.error or a wrapped SystemError
        raise ValueError(f"{path}: not a readable OpenCV FileStorage file: {exc}") from None
    try:
        if not fs.isOpened():
            raise ValueError(f"{path}: OpenCV cannot open it as FileStorage")

        def mat(key: str, shape: tuple[int, ...]) -> np.ndarray:
            node = fs.getNode(key)
            if node.empty():
                raise ValueError(f"{path}: missing key {key!r}")
            value = node.mat()
            if value is None or value.size != int(np.prod(shape)):
                raise ValueError(
                    f"{path}: key {key!r}: expected a matrix of {int(np.prod(shape))} values, "
                    f"got {None if value is None else value.shape}"
                )
            value = value.astype(np.float64).reshape(shape)
            if not np.isfinite(value).all():
                raise ValueError(f"{path}: key {key!r}: expected finite values, got {value}")
            return value

        def integer(key: str) -> int:
            node = fs.getNode(key)
            if node.empty() or not node.isInt() or node.real() <= 0:
                raise ValueError(
                    f"{path}: key {key!r}: expected a positive integer, got "
                    f"{None if node.empty() else node.real()}"
                )
            return int(node.real())

        kmat = mat("camera_matrix", (3, 3))
        raw = fs.getNode("distortion_coefficients").mat()  # None where missing
        count = 0 if raw is None else raw.size
        flag = fs.getNode("fisheye_model")
        pinhole = count in (5, 8, 12, 14) or (count == 4 and not flag.empty() and not flag.real())
        dist = mat("distortion_coefficients", (count if pinhole else 4,))
        w, h = integer("image_width"), integer("image_height")
    finally:
        fs.release()
    if abs(kmat[0, 1]) > 1e-9 or np.abs(kmat[2] - [0, 0, 1]).max() > 1e-9:
        raise ValueError(
            f"{path}: key 'camera_matrix': expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
            f"(no skew), got {kmat.tolist()}"
        )
    fx, fy, cx, cy = kmat[0, 0], kmat[1, 1], kmat[0, 2], kmat[1, 2]
    if pinhole:
        fit = fit_pinhole(kmat, dist, w, h)
        why = fit.refusal(max_fit_error_px)
        if why:
            raise ValueError(f"{path}: key 'distortion_coefficients': a pinhole lens: {why}")
        return fit.camera
    try:
        return FisheyeCamera(fx, fy, cx, cy, tuple(dist), w, h)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def save_opencv_camera(camera: FisheyeCamera, path: str | Path) -> None:
    """Write a camera as OpenCV FileStorage (the keys :func:`load_opencv_camera` reads)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", camera.width)
    fs.write("image_height", camera.height)
    fs.write("camera_matrix", camera.K)
    fs.write("distortion_coefficients", camera.distortion.reshape(4, 1).copy())
    fs.release()


class _Reader:
    """Reads typed values from parsed files, failing with file, key and bad value."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, value: object, why: str):
        raise ValueError(f"{self.source}: key {key!r}: {why}, got {value!r}")

    def get(self, data: Mapping, key: str, kind: type, parent: str | None = None):
        full = f"{parent}.{key}" if parent else key
        if key not in data:
            raise ValueError(f"{self.source}: missing key {full!r}")
        value = data[key]
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                self.fail(full, value, "expected a number")
            if not math.isfinite(value):
                self.fail(full, value, "expected a finite number")
            return float(value)
        if kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(full, value, "expected an integer")
            return value
        if not isinstance(value, kind):
            self.fail(full, value, f"expected a {kind.__name__}")
        return value

    def floats(self, data: Mapping, key: str, count: int, parent: str) -> list[float]:
        value = self.get(data, key, list, parent)
        ok = len(value) == count and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            for v in value
        )
        if not ok:
            self.fail(f"{parent}.{key}", value, f"expected {count} finite numbers")
        return [float(v) for v in value]

    def matrix(self, data: Mapping, key: str, shape: tuple[int, int], parent: str) -> np.ndarray:
        value = self.get(data, key, list, parent)
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != shape or not np.isfinite(arr).all():
            self.fail(f"{parent}.{key}", value, f"expected a {shape[0]}x{shape[1]} matrix")
        return arr

    @contextmanager
    def context(self, key: str) -> Iterator[None]:
        """Re-raise a ``ValueError`` from building a value with the file and key in front."""
        try:
            yield
        except ValueError as exc:
            raise ValueError(f"{self.source}: key {key!r}: {exc}") from None


# --------------------------------------------------------------------- the default rig
#: Mounting of the default rig's cameras; see :func:`default_rig` for the reasons.
DEFAULT_BASELINE_M = 0.10
DEFAULT_YAW_DEG = 15.0
DEFAULT_PITCH_DEG = 20.0
DEFAULT_FOCAL_PX = 240.0
DEFAULT_DISTORTION = (0.021, -0.0045, 0.0008, -0.0002)


def default_rig() -> Rig:
    """An XR2-reference-like HMD: two 640x480 grayscale fisheye cameras at the front corners.

    Rig frame: origin at the centre of the headset's front, axes as OpenCV's (x right, y down,
    z forward) when the wearer looks straight ahead. The numbers and why:

    - Lens: f = 240 px, k = (0.021, -0.0045, 0.0008, -0.0002), the values of typical 640x480
      tracking fisheyes (the calibration fixtures' order of magnitude). At the image's left and
      right edges (320 px from the centre) theta is about 74 degrees, so each camera spans about
      148 degrees horizontally; the image corners (400 px out) reach past the 90 degree valid
      half-angle, as a real fisheye's dark image-circle border would.
    - Baseline 0.10 m: the cameras sit at the headset's front corners, x = -/+ 0.05 m.
    - Yaw 15 degrees outward: the two views together cover about 2 (74 + 15) = 178 degrees
      horizontally, and overlap over about 118 degrees straight ahead, where hands usually are
      (stereo for most interactions).
    - Pitch 20 degrees down: hands are mostly below eye level (wrist 0.2-0.7 m in front, 0-0.4 m
      below the eyes), so pitching down centres the working volume in the images.
    """
    cameras = []
    for name, side in (("left", -1.0), ("right", 1.0)):
        rot = rotation_y(side * math.radians(DEFAULT_YAW_DEG)) @ rotation_x(
            -math.radians(DEFAULT_PITCH_DEG)
        )
        t = make_transform(rot, np.array([side * DEFAULT_BASELINE_M / 2, 0.0, 0.0]))
        camera = FisheyeCamera(
            DEFAULT_FOCAL_PX, DEFAULT_FOCAL_PX, 319.5, 239.5, DEFAULT_DISTORTION, 640, 480
        )
        cameras.append(RigCamera(name, camera, t))
    return Rig(tuple(cameras), name="default-hmd")
