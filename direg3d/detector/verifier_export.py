"""``direg3d-export --verifier CKPT [--int8] --calibration DATA --threshold-data VAL``: the hand
verifier's ONNX builds.

fp32: the graph with a dynamic batch (one patch per candidate), checked against torch; int8:
static QDQ quantization (the detector's settings: uint8 activations, 7-bit per-channel weights,
the linear head fp32), calibrated on the patches of ``DATA``. On ``VAL`` (a held-out set made
with ``--store-frames --detector-frames``, with frames without hands), decoded as the runtime
decodes (the shipped detector, cross-view confirmation, the verifier's refinement): the way
the two scores and sides combine (``VerifierOptions``, from a small grid) and then the operating
threshold (``metrics.choose_threshold``, at most ``VERIFIER_MAX_FALSE_PER_1000_EMPTY`` false
hands per 1000 empty frames) are chosen and written into both files' metadata. The
report: sizes, multiply-adds, latency of four patches, int8 against fp32, the choices and,
with ``--test-data``, each build's detection figures.
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import onnx
import torch

from direg3d.calibration.readers import FeedReader
from direg3d.contract import VERIFIER_FORMAT_VERSION, VerifierContract
from direg3d.detector.export import DETECTOR_QUANTIZATION, conv_macs, export_graph
from direg3d.detector.frames import dataset_canvases
from direg3d.detector.metrics import choose_threshold, scores_by_threshold
from direg3d.detector.verify import HandVerifier, VerifierOptions
from direg3d.export.onnx_export import set_metadata
from direg3d.export.quantize import quantize_int8
from direg3d.synth.dataset import SynthDataset

#: the combinations tried on the held-out set: (score_weight, detector_side_weight)
OPTION_GRID = ((0.2, 0.5), (0.3, 0.5), (0.5, 0.5), (0.7, 0.5), (0.3, 0.0), (0.3, 1.0))
#: the verifier's threshold may admit at most this many false hands per 1000 held-out frames
#: without a hand (the detector alone: ``metrics.MAX_FALSE_PER_1000_EMPTY``, 50): its score
#: separates hands from clutter well enough to keep phantoms near the issue's bar of 1 at a
#: small cost in recall (docs/experiments.md, "The hand verifier")
VERIFIER_MAX_FALSE_PER_1000_EMPTY = 5.0
VERIFIER_THRESHOLDS = (0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8)
VERIFIER_QUANTIZATION = replace(DETECTOR_QUANTIZATION, calibration_count=512)


class PatchReader(FeedReader):
    """Calibration feeds of a data set's verifier patches (batches of 16)."""

    def __init__(self, data: SynthDataset, count: int, seed: int = 0) -> None:
        p = data["patch_image"]
        rng = np.random.default_rng(seed)
        idx = np.sort(rng.permutation(p.shape[0])[:count])
        super().__init__([
            {"patches": np.asarray(p[idx[s : s + 16]])[:, None]} for s in range(0, len(idx), 16)
        ])  # fmt: skip


def _detector_maps(
    detector: Path, data: SynthDataset, threads: int
) -> tuple[np.ndarray, np.ndarray]:
    """(maps (F x K, 5, G, G), affine (F, K, 2, 3) raw -> canvas) of the detector ``detector``
    on every frame of ``data``."""
    from direg3d.detector.evaluate import detector_maps
    from direg3d.runtime.detector import detector_session

    session, contract = detector_session(detector, threads)
    canvas, affine = dataset_canvases(data, contract.canvas_size)
    return detector_maps(session, canvas), affine


def choose_options(
    path: Path, detector: Path, data: SynthDataset, threads: int = 2
) -> tuple[VerifierOptions, float, dict]:
    """The ``OPTION_GRID`` combination, and its threshold, whose figures on ``data`` (decoded
    as the runtime decodes) are best: at each one's threshold (``choose_threshold`` with at most
    ``VERIFIER_MAX_FALSE_PER_1000_EMPTY`` false hands), the worse of recall and precision plus
    side accuracy. Returns (options, threshold, the grid's figures at every threshold)."""
    from direg3d.detector.evaluate import decode_dataset
    from direg3d.detector.stereo import StereoOptions
    from direg3d.detector.targets import image_labels

    maps, affine = _detector_maps(detector, data, threads)
    labels = image_labels(data)
    grid, best = [], None
    verifier = HandVerifier(path, threads)  # one session, each combination in turn
    for score_w, side_w in OPTION_GRID:
        opts = VerifierOptions(score_weight=score_w, detector_side_weight=side_w)
        verifier.options = opts
        by = scores_by_threshold(
            *decode_dataset(maps, data, StereoOptions(), verifier=verifier, affine=affine),
            labels,
            VERIFIER_THRESHOLDS,
        )
        t = choose_threshold(by, VERIFIER_MAX_FALSE_PER_1000_EMPTY)
        r = by[str(t)]
        figure = min(r["recall_iou50"], r["precision_iou50"] or 0) + (r["side_accuracy"] or 0)
        grid.append(
            {"options": asdict(opts), "threshold": t, "figure": figure, **r, "by_threshold": by}
        )
        if best is None or figure > best[2]:
            best = (opts, t, figure)
    return best[0], best[1], {"grid": grid}


def export_verifier(
    checkpoint: Path,
    out: Path,
    int8: bool,
    calibration: Path,
    threshold_data: Path | None = None,
    test_data: Path | None = None,
    detector: Path | None = None,
    threads: int = 2,
) -> dict:
    """Export the verifier (fp32, and int8 with ``int8``) into ``out``; returns the report."""
    from direg3d.detector.evaluate import evaluate_detector
    from direg3d.detector.verifier_train import load_verifier, predict
    from direg3d.runtime.session import timed_runs

    if detector is None:
        from direg3d.assets import shipped_detector

        detector = shipped_detector()
    net, extra = load_verifier(checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    c = VerifierContract()
    example = torch.zeros(4, 1, c.patch_size, c.patch_size, dtype=torch.uint8)
    meta = {
        "format_version": VERIFIER_FORMAT_VERSION,
        "contract": c.to_json(),
        "network": f"HandVerifierNet widths {list(net.widths)} head {net.head_kind}",
        "training": json.dumps(extra.get("val", {})),
    }
    files = {
        "fp32": export_graph(net, example, ("patches", "verdict"), out / "verifier_fp32.onnx", meta)
    }
    calib = SynthDataset(calibration)
    patches = np.asarray(calib["patch_image"][:64])
    ref = predict(net, patches)
    fp32 = HandVerifier(files["fp32"], threads)
    report: dict = {
        "checkpoint": str(checkpoint),
        "detector": str(detector),
        "macs_per_patch": conv_macs(net, c.patch_size),
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "fp32_vs_torch_max_abs": float(np.abs(fp32.verdicts(patches) - ref).max()),
    }
    if int8:
        reader = PatchReader(calib, VERIFIER_QUANTIZATION.calibration_count)
        files["int8"] = quantize_int8(
            files["fp32"], out / "verifier_int8.onnx", reader, VERIFIER_QUANTIZATION
        )
        got8 = HandVerifier(files["int8"], threads).verdicts(patches)
        report["int8_vs_fp32_max_abs"] = float(np.abs(got8 - ref).max())
        report["calibration"] = str(calibration)
    shipped = files.get("int8", files["fp32"])
    if threshold_data is not None:
        options, threshold, grid = choose_options(shipped, detector, SynthDataset(threshold_data))
        report.update(threshold=threshold, options=asdict(options), choice=grid)
        report["threshold_data"] = str(threshold_data)
        for path in files.values():
            model = onnx.load(str(path))
            set_metadata(
                model, {"threshold": str(threshold), "options": json.dumps(asdict(options))}
            )
            onnx.save(model, str(path))
    report["files"] = {k: p.name for k, p in files.items()}
    report["size_bytes"] = {k: p.stat().st_size for k, p in files.items()}
    report["latency_4_patches_ms"] = {}
    for key, path in files.items():
        t = timed_runs(HandVerifier(path, threads).session, {"patches": example.numpy()}, 300, 30)
        report["latency_4_patches_ms"][key] = {
            "p50": float(np.median(t)),
            "p99": float(np.percentile(t, 99)),
        }
    if test_data is not None:
        test = SynthDataset(test_data)
        report["test"] = {
            key: evaluate_detector(detector, test, threads, verifier=HandVerifier(path, threads))
            for key, path in files.items()
        }
    return report
