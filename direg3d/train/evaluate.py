"""``direg3d-eval``: MKPE, AUC, MPJPE and PA-MPJPE of a model on a test set, mono and stereo.

The model is a torch checkpoint or an ONNX file (fp32 or int8); both go through the same
``Predictor`` protocol: crops (B, 1, 128, 128) uint8, raw metadata (B, 28), pairs (P, 2) and
raw stereo extrinsics (P, 12) in; keypoints (B, 21, 3) and pair keypoints (P, 21, 3) in the
virtual camera frames out, optionally a third item, a dict of extra outputs (``logvar`` (B, 21),
``pair_logvar`` (P, 21), and from a network with the 2D head ``keypoints_2d`` (B, 21, 2) and
``keypoints_2d_spread`` (B, 21)).

With the 2D head the reported ``mono`` and ``stereo`` results are the 3D keypoints fused with
the 2D keypoints' rays (``direg3d.geometry.ray_fusion``), as the runtime gives them; the 3D
heads alone are under ``regressed`` and the 2D head's pixel errors under ``keypoints_2d``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from direg3d.geometry.mirror import MIRROR_CAMERA
from direg3d.geometry.ray_fusion import RayFusionSettings, fuse_frame
from direg3d.machine import cpu_description
from direg3d.synth.dataset import SynthDataset
from direg3d.train.metrics import (
    PCK_THRESHOLDS_MM,
    errors_mm,
    known_shape_correction,
    known_shape_prior_correction,
    pck_curve,
    scale_floor_mm,
    summarise,
    virtual_to_rig,
)

Predictor = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], tuple]


def run_predictor(
    predict: Predictor,
    data: SynthDataset,
    crops: np.ndarray | None = None,
    batch: int = 64,
    with_extras: bool = False,
) -> tuple:
    """Predictions for crops (all by default) and all pairs among them, batch by batch.

    Returns crop indices, their keypoints (N, 21, 3), pair rows, pair keypoints (P, 21, 3), and
    with ``with_extras`` a dict of the predictor's extra outputs (crop-level ones in the order
    of the crops, ``pair_*`` ones in the order of the pairs).
    """
    n = data.num_crops
    crops = np.arange(n) if crops is None else np.asarray(crops)
    inside = np.zeros(n, bool)
    inside[crops] = True
    pairs_all = np.asarray(data["pair_crops"])
    pair_rows = (
        np.nonzero(inside[pairs_all[:, 0]] & inside[pairs_all[:, 1]])[0]
        if len(pairs_all)
        else np.zeros(0, int)
    )
    images, meta = data["crop_image"], data["crop_meta"]
    stereo = data["pair_stereo"]
    out = np.zeros((len(crops), 21, 3))
    extras: dict[str, list[np.ndarray]] = {}
    for s in tqdm(range(0, len(crops), batch), desc="mono", leave=False):
        idx = crops[s : s + batch]
        k, _, *more = predict(
            np.asarray(images[idx])[:, None],
            np.asarray(meta[idx], np.float32),
            np.zeros((0, 2), np.int64),
            np.zeros((0, 12), np.float32),
        )
        out[s : s + len(idx)] = k
        for name, value in (more[0] if more else {}).items():
            if not name.startswith("pair_"):
                extras.setdefault(name, []).append(np.asarray(value))
    pout = np.zeros((len(pair_rows), 21, 3))
    half = max(batch // 2, 1)
    for s in tqdm(range(0, len(pair_rows), half), desc="stereo", leave=False):
        rows = pair_rows[s : s + half]
        pc = pairs_all[rows]
        idx = np.concatenate([pc[:, 0], pc[:, 1]])
        local = np.stack([np.arange(len(rows)), np.arange(len(rows), 2 * len(rows))], 1)
        _, pk, *more = predict(
            np.asarray(images[idx])[:, None],
            np.asarray(meta[idx], np.float32),
            local,
            np.asarray(stereo[rows], np.float32),
        )
        pout[s : s + len(rows)] = pk
        for name, value in (more[0] if more else {}).items():
            if name.startswith("pair_"):
                extras.setdefault(name, []).append(np.asarray(value))
    if not with_extras:
        return crops, out, pair_rows, pout
    return crops, out, pair_rows, pout, {k: np.concatenate(v) for k, v in extras.items()}


def fuse_predictions(
    data: SynthDataset,
    crops: np.ndarray,
    kv: np.ndarray,
    pair_rows: np.ndarray,
    pkv: np.ndarray,
    extras: dict,
    settings: RayFusionSettings,
) -> tuple[np.ndarray, np.ndarray]:
    """The 3D keypoints fused with the 2D head's rays (mono per crop, stereo per pair)."""
    pc = np.asarray(data["pair_crops"])[pair_rows].reshape(-1, 2)
    outputs = {**extras, "keypoints": kv, "pair_keypoints": pkv}
    return fuse_frame(
        outputs,
        np.asarray(data["crop_meta"])[crops],
        rows_of(crops, pc.reshape(-1)).reshape(-1, 2),
        np.asarray(data["pair_stereo"])[pair_rows],
        settings,
    )


def keypoints_2d_report(data: SynthDataset, crops: np.ndarray, k2: np.ndarray) -> dict:
    """The 2D head's errors (crop pixels) on the keypoints whose label lies inside the crop."""
    gt = np.asarray(data["crop_keypoints_2d"])[crops]
    inside = ((gt >= 0) & (gt < 128)).all(-1)
    err = np.linalg.norm(k2 - gt, axis=-1)
    per_joint = [float(err[:, j][inside[:, j]].mean()) for j in range(err.shape[1])]
    return {
        "mean_px": float(err[inside].mean()),
        "median_px": float(np.median(err[inside])),
        "l1_per_axis_px": float(np.abs(k2 - gt)[inside].mean()),
        "per_joint_px": np.round(per_joint, 3).tolist(),
        "inside_fraction": float(inside.mean()),
    }


def evaluate(
    predict: Predictor,
    data: SynthDataset,
    crops: np.ndarray | None = None,
    batch: int = 64,
    fusion: RayFusionSettings | None = None,
) -> dict:
    """The JSON report (keys ``mono`` and ``stereo``) for a predictor on a data set.

    ``fusion``: how a network with the 2D head refines its 3D keypoints (default settings;
    ``RayFusionSettings(enabled=False)`` reports the 3D heads alone as ``mono``/``stereo``).
    """
    fusion = fusion or RayFusionSettings()
    crops, kv, pair_rows, pkv, extras = run_predictor(predict, data, crops, batch, True)
    regressed = None
    if fusion.enabled and "keypoints_2d" in extras:
        regressed = (kv, pkv)
        kv, pkv = fuse_predictions(data, crops, kv, pair_rows, pkv, extras, fusion)
    report = {"mono": _report(data, crops, kv, with_floor=True)}
    if len(pair_rows):
        a = np.asarray(data["pair_crops"])[pair_rows, 0]
        report["stereo"] = _report(data, a, pkv, with_floor=False)
        # the same hands, mono, from view a: the fair mono-vs-stereo comparison
        report["stereo"]["mono_same_hands_mkpe_mm"] = float(
            errors_mm(prediction_to_rig(data, a, kv[rows_of(crops, a)]), truth_rig(data, a)).mean()
        )
    if "keypoints_2d" in extras:
        report["keypoints_2d"] = keypoints_2d_report(data, crops, extras["keypoints_2d"])
    if regressed is not None:
        report["regressed"] = {"mono": _short(_report(data, crops, regressed[0], True))}
        if len(pair_rows):
            report["regressed"]["stereo"] = _short(_report(data, a, regressed[1], False))
    report["ray_fusion"] = {**asdict(fusion), "applied": regressed is not None}
    if getattr(predict, "network", None):  # the network config of a torch or ONNX predictor
        report["network"] = predict.network
    report["pck_thresholds_mm"] = PCK_THRESHOLDS_MM.tolist()
    return report


def _short(rep: dict) -> dict:
    return {k: v for k, v in rep.items() if k not in ("pck", "per_joint_mm")}


def rows_of(crops: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Row of each crop index in ``wanted`` within ``crops`` (the order of :func:`run_predictor`'s
    predictions); every wanted crop must be among ``crops``."""
    crops, wanted = np.asarray(crops), np.asarray(wanted)
    pos = np.full(max(int(crops.max(initial=-1)), int(wanted.max(initial=-1))) + 1, -1)
    pos[crops] = np.arange(len(crops))
    rows = pos[wanted]
    if (rows < 0).any():
        raise ValueError(f"wanted: crops {wanted[rows < 0][:5].tolist()} were not predicted")
    return rows


def crop_t_rig_cam(data: SynthDataset, crops: np.ndarray) -> np.ndarray:
    """T_rig_cam (N, 4, 4) of each crop's camera in its frame's rig."""
    f = np.asarray(data["crop_frame"])[crops]
    k = np.asarray(data["crop_camera"])[crops].astype(np.int64)
    return np.asarray(data["frame_T_rig_cam"])[f, k]


def rig_to_crop_camera(points: np.ndarray, t_rig_cam: np.ndarray) -> np.ndarray:
    """Points (N, K, 3) in the rig frame -> each row's camera frame, given T_rig_cam (N, 4, 4)."""
    return np.einsum("nki,nij->nkj", points - t_rig_cam[:, None, :3, 3], t_rig_cam[:, :3, :3])


def prediction_to_rig(data: SynthDataset, crops: np.ndarray, kv: np.ndarray) -> np.ndarray:
    """Keypoints (N, 21, 3) in the crops' virtual camera frames -> rig frame, metres."""
    left = np.asarray(data["crop_side"])[crops] == 1
    return virtual_to_rig(
        kv, np.asarray(data["crop_rotation"])[crops], left, crop_t_rig_cam(data, crops)
    )


def truth_rig(data: SynthDataset, crops: np.ndarray) -> np.ndarray:
    """True keypoints (N, 21, 3) of each crop's hand, rig frame, metres."""
    return np.asarray(data["hand_keypoints_rig"])[np.asarray(data["crop_hand"])[crops]].astype(
        np.float64
    )


#: Wrist distances from the crop's camera (first view's, for a pair) of ``by_distance_m``.
DISTANCE_EDGES_M = (0.2, 0.35, 0.5, 0.7, 1.0)


def distance_rows(mkpe_mm: np.ndarray, wrist_m: np.ndarray) -> list[dict]:
    """Per-hand MKPE (N,) mm binned by wrist distance (N,) m: ``{"low", "high", "count",
    "mkpe_mm"}`` per bin of :data:`DISTANCE_EDGES_M` (NaN where a bin is empty)."""
    rows = []
    for lo, hi in zip(DISTANCE_EDGES_M[:-1], DISTANCE_EDGES_M[1:], strict=True):
        sel = (wrist_m >= lo) & (wrist_m < hi)
        mk = float(mkpe_mm[sel].mean()) if sel.any() else float("nan")
        rows.append({"low": lo, "high": hi, "count": int(sel.sum()), "mkpe_mm": round(mk, 3)})
    return rows


def _report(data: SynthDataset, crops: np.ndarray, kv: np.ndarray, with_floor: bool) -> dict:
    pred = prediction_to_rig(data, crops, kv)
    gt = truth_rig(data, crops)
    rep = summarise(pred, gt)
    err = errors_mm(pred, gt)
    rep["pck"] = pck_curve(err).round(4).tolist()
    wrist = np.linalg.norm(rig_to_crop_camera(gt, crop_t_rig_cam(data, crops))[:, 0], axis=1)
    rep["by_distance_m"] = distance_rows(err.mean(1), wrist)
    near = wrist < DISTANCE_EDGES_M[3]
    rep["mkpe_within_0.7m_mm"] = float(err[near].mean()) if near.any() else float("nan")
    if with_floor:
        left = np.asarray(data["crop_side"])[crops] == 1
        rot = np.asarray(data["crop_rotation"])[crops]
        pc = np.einsum("nkj,nji->nki", kv, rot)
        pc = np.where(left[:, None, None], pc @ MIRROR_CAMERA, pc)
        t = crop_t_rig_cam(data, crops)
        gc = rig_to_crop_camera(gt, t)
        from direg3d.handmodel import HandModel

        mean_size = HandModel.default().mean_hand_size()
        rep["scale_floor_mm"] = scale_floor_mm(gc, mean_size)
        rep["mkpe_known_shape_mm"] = float(errors_mm(known_shape_correction(pc, gc), gc).mean())
        rep["mkpe_known_shape_prior_mm"] = float(
            errors_mm(known_shape_prior_correction(pc, gc, mean_size), gc).mean()
        )
        depth = np.linalg.norm(gc[:, 0], axis=1)
        rep["mean_wrist_distance_m"] = float(depth.mean())
    return rep


def plot_pck(report: dict, path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    for key in ("mono", "stereo"):
        if key in report:
            r = report[key]
            ax.plot(
                report["pck_thresholds_mm"],
                r["pck"],
                label=f"{key}: MKPE {r['mkpe_mm']:.1f} mm, AUC {r['auc_0_50']:.3f}",
            )
    ax.set_xlabel("error threshold (mm)")
    ax.set_ylabel("PCK (3D, rig frame)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclass(frozen=True)
class EvalConfig:
    model: Path
    data: Path
    out: Path = Path("out/eval")
    batch: int = 64
    zero_metadata: bool = False
    first_frames: int = 0  # > 0: only the crops of the data set's first frames
    ray_fusion: bool = True  # a network with the 2D head: fuse its rays (as the runtime does)

    def __post_init__(self) -> None:
        if self.batch < 1:
            raise ValueError(f"batch: expected >= 1, got {self.batch}")
        if self.first_frames < 0:
            raise ValueError(f"first_frames: expected >= 0, got {self.first_frames}")


def first_frames_crops(data: SynthDataset, frames: int) -> np.ndarray | None:
    """Crop indices of the first ``frames`` frames (``None``, all crops, for 0).

    On a training set this measures the generalisation gap: the same model on frames it was
    trained on (apart from the validation share) against the held-out test set.
    """
    if frames < 0:
        raise ValueError(f"first_frames: expected >= 0, got {frames}")
    if frames == 0:
        return None
    crops = np.nonzero(np.asarray(data["crop_frame"]) < frames)[0]
    if len(crops) == 0:
        raise ValueError(f"first_frames: the first {frames} frames of the data set have no crops")
    return crops


def load_predictor(path: Path, zero_metadata: bool = False) -> Predictor:
    """A predictor for a torch checkpoint (.pt) or an ONNX model (.onnx)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"model: no such file {path}")
    if path.suffix == ".onnx":
        from direg3d.runtime.predictor import OnnxPredictor

        return OnnxPredictor(path)
    from direg3d.train.checkpoint import TorchPredictor

    return TorchPredictor.load(path, zero_metadata=zero_metadata)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="direg3d-eval", description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True, help="checkpoint .pt or .onnx")
    p.add_argument("--data", type=Path, required=True, help="direg3d-synth test set")
    p.add_argument("--out", type=Path, default=EvalConfig.out)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--zero-metadata", action="store_true", help="ablation: metadata set to 0")
    p.add_argument(
        "--first-frames",
        type=int,
        default=0,
        help="only the crops of the first N frames (e.g. of the training set: the generalisation gap)",
    )
    p.add_argument(
        "--ray-fusion",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="with a 2D head: report the 3D keypoints fused with its rays (the runtime's output)",
    )
    p.add_argument(
        "--detector",
        nargs="?",
        const="shipped",
        default=None,
        help="also evaluate the hand detector (default: the shipped int8 build; or its ONNX "
        "file) on the data set's detector frames: the JSON's 'detector' section",
    )
    p.add_argument(
        "--verifier",
        default="shipped",
        help="with --detector: the hand verifier as the runtime uses it ('shipped', the "
        "default, where one ships and the data set has raw frames; 'none'; or its ONNX file, "
        "which needs a data set made with --store-frames)",
    )
    p.add_argument(
        "--side-check",
        default="shipped",
        help="with --detector: the hand model's side check as the runtime runs it ('shipped', "
        "the default: the shipped weights, read by --model where it is an ONNX file with a 2D "
        "head, else by the shipped int8 build; 'none'; or a weights JSON file); needs raw frames",
    )
    a = p.parse_args(argv)
    try:
        detector = None
        if a.detector is not None:
            from direg3d.assets import shipped_detector

            detector = shipped_detector() if a.detector == "shipped" else Path(a.detector)
            if not detector.is_file():
                raise ValueError(f"detector: no such file {detector}")
        cfg = EvalConfig(
            a.model, a.data, a.out, a.batch, a.zero_metadata, a.first_frames, a.ray_fusion
        )
        data = SynthDataset(cfg.data)
        crops = first_frames_crops(data, cfg.first_frames)
        predict = load_predictor(cfg.model, cfg.zero_metadata)
    except ValueError as exc:
        raise SystemExit(f"direg3d-eval: {exc}") from None
    fusion = RayFusionSettings(enabled=cfg.ray_fusion)
    report = evaluate(predict, data, crops=crops, batch=cfg.batch, fusion=fusion)
    report["model"] = str(cfg.model)
    report["data"] = str(cfg.data)
    report["machine"] = cpu_description()  # int8 results depend on the CPU's instruction set
    if cfg.first_frames:
        report["first_frames"] = cfg.first_frames
    if detector is not None:
        from direg3d.detector.evaluate import evaluate_detector
        from direg3d.detector.verify import HandVerifier

        try:
            verifier = _verifier(a.verifier, data)
            report["detector"] = evaluate_detector(
                detector,
                data,
                picture=cfg.out / "detections.png",
                verifier=None if verifier is None else HandVerifier(verifier),
                side_check=load_side_check(a.side_check, cfg.model, data),
            )
            report["detector"].setdefault("verifier", None)
        except ValueError as exc:
            raise SystemExit(f"direg3d-eval: {exc}") from None
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "eval.json").write_text(json.dumps(report, indent=1))
    plot_pck(report, cfg.out / "pck.png", str(cfg.model.name))
    short = {
        k: {m: report[k][m] for m in report[k] if m not in ("pck", "per_joint_mm")}
        for k in ("mono", "stereo")
        if k in report
    }
    if detector is not None:
        short["detector"] = report["detector"]
    print(json.dumps(short, indent=1))


def _verifier(choice: str, data: SynthDataset) -> Path | None:
    """The verifier file ``direg3d-eval --verifier`` names (module docstring of ``main``)."""
    if choice == "none":
        return None
    if choice == "shipped":
        from direg3d.assets import shipped_verifier

        path = shipped_verifier()
        if path is not None and "frame_images" not in data.arrays:
            print("direg3d-eval: the data set has no raw frames: the detector without its verifier")
            return None
        return path
    path = Path(choice)
    if not path.is_file():
        raise ValueError(f"verifier: no such file {path}")
    return path


def load_side_check(choice: str, model: Path, data: SynthDataset):
    """The side check ``direg3d-eval --side-check`` names (None: none), reading the hand model
    the runtime would: ``model`` where it is an ONNX file with the 2D head, else the shipped
    int8 build."""
    if choice == "none":
        return None
    from direg3d.assets import shipped_int8_model, shipped_side_check
    from direg3d.runtime.session import ModelSession
    from direg3d.runtime.side_check import HandSideCheck, SideCheckWeights

    path = shipped_side_check() if choice == "shipped" else Path(choice)
    if path is None:
        return None
    if not path.is_file():
        raise ValueError(f"side_check: no such file {path}")
    if "frame_images" not in data.arrays:
        print("direg3d-eval: the data set has no raw frames: the detector without its side check")
        return None
    onnx = model if model.suffix == ".onnx" else shipped_int8_model()
    session = ModelSession(onnx, 2)
    if "keypoints_2d" not in session.output_names:
        print(f"direg3d-eval: {onnx} has no 2D head: the detector without its side check")
        return None
    return HandSideCheck(session, SideCheckWeights.load(path), model_path=onnx)


if __name__ == "__main__":
    main()
