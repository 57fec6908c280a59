"""``direg3d-export --detector CKPT [--int8] [--calibration DATA] [--out DIR]``: the detector's
ONNX builds.

fp32: the graph with a dynamic batch (one canvas per camera), checked against torch on real
canvases; int8: static QDQ quantization (uint8 activations, 7-bit per-channel int8 weights so
that AVX2 CPUs without VNNI cannot saturate, the 1x1 output head left fp32), calibrated on the
detector canvases of ``DATA`` or, without it, of a seeded synthetic set rendered for it. The
report: sizes, MACs, latency of a frame pair for each build, int8 vs fp32 map differences and,
with ``--test-data``, each build's detection figures.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from direg3d.calibration.readers import FeedReader
from direg3d.contract import DETECTOR_FORMAT_VERSION, DetectorContract
from direg3d.detector.frames import dataset_canvases
from direg3d.detector.metrics import choose_threshold, detection_report, scores_by_threshold
from direg3d.detector.targets import image_labels
from direg3d.export.onnx_export import OPSET, set_metadata
from direg3d.export.quantize import QuantizationSettings, quantize_int8
from direg3d.synth.dataset import SynthDataset

#: without ``--calibration`` the detector calibrates on this many frames of this seed
CALIBRATION_FRAMES = 150
CALIBRATION_SEED = 9091
DETECTOR_QUANTIZATION = QuantizationSettings(
    prefixes=("/",), fp32_prefixes=("/head/",), calibration_count=128
)


def conv_macs(net: torch.nn.Module, size: int) -> int:
    """Multiply-adds of one canvas through the convolutions."""
    total = 0

    def hook(m, _i, o):
        nonlocal total
        total += o[0].numel() * (m.in_channels // m.groups) * m.kernel_size[0] * m.kernel_size[1]

    hooks = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        net(torch.zeros(1, 1, size, size, dtype=torch.uint8))
    for h in hooks:
        h.remove()
    return int(total)


class CanvasReader(FeedReader):
    """Calibration feeds of a data set's detector canvases (pairs of cameras)."""

    def __init__(self, data: SynthDataset, count: int, size: int, seed: int = 0) -> None:
        c = dataset_canvases(data, size)[0]
        rng = np.random.default_rng(seed)
        frames = np.sort(rng.permutation(c.shape[0])[: max(1, count // c.shape[1])])
        super().__init__([{"frames": np.asarray(c[int(f)])[:, None]} for f in frames])


def export_graph(
    net: torch.nn.Module, example: torch.Tensor, names: tuple[str, str], path: Path, meta: dict
) -> Path:
    """``net`` (eval mode) as an fp32 ONNX graph with a dynamic batch: one uint8 input and one
    output (``names``), ``meta`` in its metadata, checked by onnx."""
    net = net.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net,
            (example,),
            str(path),
            input_names=[names[0]],
            output_names=[names[1]],
            dynamic_axes={names[0]: {0: "N"}, names[1]: {0: "N"}},
            opset_version=OPSET,
            dynamo=False,
        )
    model = onnx.load(str(path))
    set_metadata(model, {"quantization": "null", **meta})
    onnx.save(model, str(path))
    onnx.checker.check_model(str(path), full_check=True)
    return path


def export_fp32(net: torch.nn.Module, path: Path, extra: dict) -> Path:
    c = DetectorContract(canvas_size=net.canvas_size)
    example = torch.zeros(2, 1, c.canvas_size, c.canvas_size, dtype=torch.uint8)
    meta = {
        "format_version": DETECTOR_FORMAT_VERSION,
        "contract": c.to_json(),
        "network": f"HandDetectorNet widths {list(net.widths)}",
        **extra,
    }
    return export_graph(net, example, ("frames", "maps"), path, meta)


def pair_latency_ms(path: Path, threads: int, canvases: np.ndarray, repeats: int = 300) -> dict:
    from direg3d.runtime.detector import detector_session
    from direg3d.runtime.session import timed_runs

    t = timed_runs(detector_session(path, threads)[0], {"frames": canvases[:2]}, repeats, 30)
    return {"p50": float(np.median(t)), "p99": float(np.percentile(t, 99))}


def _render_calibration_set(out: Path, size: int) -> Path:
    from direg3d.synth.cli import SynthCommand
    from direg3d.synth.cli import run as synth

    if not (out / "card.json").is_file():
        print(
            f"direg3d-export: no --calibration given: rendering {CALIBRATION_FRAMES} synthetic "
            f"frames (seed {CALIBRATION_SEED}) with detector canvases into {out}"
        )
        synth(
            SynthCommand(
                out, CALIBRATION_FRAMES, CALIBRATION_SEED, 2, 75, detector_frames=True,
                detector_size=size,
            )
        )  # fmt: skip
    return out


def export_detector(
    checkpoint: Path,
    out: Path,
    int8: bool,
    calibration: Path | None = None,
    test_data: Path | None = None,
    threads: int = 2,
    threshold_data: Path | None = None,
) -> dict:
    """Export the detector (fp32, and int8 with ``int8``) into ``out``; returns the report.

    The operating threshold written into the model (``choose_threshold``) is chosen on
    ``threshold_data`` (a held-out set with frames without hands: the false hands they draw
    limit it), decoded as the runtime decodes (cross-view confirmation on), else on the training
    run's held-out frames (each camera alone). The test figures are decoded the same way."""
    from direg3d.detector.evaluate import decode_dataset, detector_maps
    from direg3d.detector.stereo import StereoOptions
    from direg3d.detector.train import load_detector, predict
    from direg3d.runtime.detector import detector_session

    def make_session(path, threads):
        return detector_session(path, threads)[0]

    net, extra = load_detector(checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    size = net.canvas_size
    val = extra.get("val") or {}
    by = val.get("by_threshold")
    if threshold_data is not None:
        held = SynthDataset(threshold_data)
        c, aff = dataset_canvases(held, size)
        maps = predict(net, np.asarray(c[:]).reshape(-1, size, size))
        decoded = decode_dataset(maps, held, StereoOptions(), affine=aff)
        by = scores_by_threshold(*decoded, image_labels(held))
    threshold = choose_threshold(by) if by else 0.5
    meta = {"threshold": str(threshold), "threshold_choice": json.dumps(by)}
    fp32 = export_fp32(net, out / "detector_fp32.onnx", meta)
    if calibration is None and (int8 or test_data is None):
        calibration = _render_calibration_set(out / f"calibration_detector_{size}", size)
    calib = SynthDataset(calibration) if calibration is not None else SynthDataset(test_data)
    canvases = np.asarray(dataset_canvases(calib, size)[0][:16]).reshape(-1, 1, size, size)
    ref = predict(net, canvases[:, 0])
    got = make_session(fp32, threads).run(None, {"frames": canvases})[0]
    report: dict = {
        "checkpoint": str(checkpoint),
        "threshold": threshold,
        "threshold_data": str(threshold_data) if threshold_data else "training run's held-out",
        "threshold_by": by,
        "macs_per_canvas": conv_macs(net, size),
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "fp32_vs_torch_max_abs": float(np.abs(got - ref).max()),
        "files": {"fp32": fp32.name},
        "size_bytes": {"fp32": fp32.stat().st_size},
        "latency_pair_ms": {"fp32": pair_latency_ms(fp32, threads, canvases)},
    }
    if int8:
        reader = CanvasReader(calib, DETECTOR_QUANTIZATION.calibration_count, size)
        q = quantize_int8(fp32, out / "detector_int8.onnx", reader, DETECTOR_QUANTIZATION)
        got8 = make_session(q, threads).run(None, {"frames": canvases})[0]
        report["files"]["int8"] = q.name
        report["size_bytes"]["int8"] = q.stat().st_size
        report["latency_pair_ms"]["int8"] = pair_latency_ms(q, threads, canvases)
        report["int8_vs_fp32_heat_max_abs_logit"] = float(np.abs(got8[:, :2] - got[:, :2]).max())
        report["calibration"] = str(calibration)
    if test_data is not None:
        test = SynthDataset(test_data)
        labels = image_labels(test)
        c, aff = dataset_canvases(test, size)
        c = np.asarray(c[:])  # read once for both builds
        report["test"] = {}
        for key, name in report["files"].items():
            maps = detector_maps(make_session(out / name, threads), c)
            decoded = decode_dataset(maps, test, StereoOptions(), affine=aff)
            report["test"][key] = detection_report(*decoded, labels, threshold)
    return report
