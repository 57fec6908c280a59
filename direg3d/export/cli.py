"""``direg3d-export [--int8] [--vnni-variant] [--fixed] [--checkpoint PATH] [--calibration DATA]
[--test-data DATA] [--settings FILE] [--out DIR]``; ``direg3d-export --detector CKPT [--int8]
...`` exports the hand detector instead (``detector/export.py``), ``direg3d-export --verifier
CKPT --int8 --calibration DATA --threshold-data VAL`` the hand verifier
(``detector/verifier_export.py``).

Exports the fp32 inference graph (and with ``--fixed`` the static 4-crop/2-pair variant),
verifies it (``onnx.checker`` full check; onnxruntime vs torch on the same inputs), quantizes it
to int8 with calibration crops from a ``direg3d-synth`` data set, or without ``--calibration``
from a seeded synthetic set it renders (with ``--vnni-variant`` also the 8-bit-weight build for
VNNI CPUs), and prints one report: file sizes, fp32 vs int8 latency for 4 crops, MKPE fp32 vs
int8 on a test set, node counts, the machine it was measured on. The quantization experiments'
knobs (``ExportConfig`` fields: calibration method and count, reduce_range, which layers go
int8) come from ``--settings FILE`` (JSON).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from direg3d.assets import DEFAULT_CHECKPOINT
from direg3d.calibration.readers import CalibrationMethod, SynthCalibrationReader
from direg3d.configfile import load_fields
from direg3d.contract import OUTPUTS, OUTPUTS_2D
from direg3d.export.onnx_export import INPUTS, example_inputs, export_onnx, torch_reference
from direg3d.export.quantize import (
    FIRST_STAGE_PREFIX,
    KEYPOINTS_2D_PREFIXES,
    QUANTIZED_PREFIXES,
    STEREO_FUSION_PREFIXES,
    QuantizationSettings,
    node_counts,
    quantize_int8,
)
from direg3d.machine import cpu_description
from direg3d.runtime.predictor import OnnxPredictor, make_session
from direg3d.runtime.session import timed_runs


@dataclass(frozen=True)
class ExportConfig:
    checkpoint: Path = DEFAULT_CHECKPOINT
    out: Path = Path("out/export")
    int8: bool = False
    calibration: Path | None = None
    test_data: Path | None = None
    method: CalibrationMethod = CalibrationMethod.MINMAX
    reduce_range: bool = True
    quantize_heads: bool = False
    quantize_stem: bool = False
    int8_float_weights: bool = True
    quantize_first_stage: bool = False
    quantize_stereo_fusion: bool = False
    quantize_2d_head: bool = False  # the 2D head's convolutions (a model with the head)
    calibration_count: int = 256
    # also write {name}_int8_vnni.onnx: the same settings with 8-bit weights (no reduce_range),
    # the accurate build for VNNI hosts (the runtime picks it there, ``shipped_int8_model``)
    vnni_variant: bool = False
    fixed: bool = False
    with_decoder: bool = False
    threads: int = 2
    test_crops: int = 2000
    name: str = "direg3d"


def latency_ms(path: Path, threads: int, repeats: int = 200) -> dict:
    sess = make_session(path, threads)
    ex = example_inputs(4, 2)
    names = {i.name for i in sess.get_inputs()}
    feed = {k: ex[k] for k in INPUTS}
    if "crop_valid" in names:
        feed.update(crop_valid=np.ones(4, np.float32), pair_valid=np.ones(2, np.float32))
    t = timed_runs(sess, feed, repeats)
    return {"p50": float(np.median(t)), "p90": float(np.percentile(t, 90)), "min": float(np.min(t))}


def data_inputs(data, n: int, p: int) -> dict[str, np.ndarray]:
    """n crops of a data set (the first p stereo pairs' crops first) as model inputs."""
    pairs = np.asarray(data["pair_crops"][:p])
    idx = list(pairs.reshape(-1))
    idx += [i for i in range(n + len(idx)) if i not in idx][: n - len(idx)]
    idx = np.array(idx[:n])
    return {
        "crops": data["crop_image"][idx][:, None],
        "meta": np.asarray(data["crop_meta"])[idx].astype(np.float32),
        "pairs": np.arange(2 * p, dtype=np.int64).reshape(p, 2),
        "stereo": np.asarray(data["pair_stereo"][:p], np.float32),
    }


#: ``direg3d-export --int8`` without ``--calibration`` renders this many frames of this seed
#: (a seed no training set uses) with the synthetic generator and calibrates on them
CALIBRATION_FRAMES = 300
CALIBRATION_SEED = 9090


def _render_calibration_set(out: Path) -> Path:
    from direg3d.synth.cli import SynthCommand
    from direg3d.synth.cli import run as synth

    if not (out / "card.json").is_file():
        tqdm.write(
            f"direg3d-export: no --calibration given: rendering {CALIBRATION_FRAMES} synthetic "
            f"frames (seed {CALIBRATION_SEED}) into {out} to calibrate on"
        )
        synth(SynthCommand(out, CALIBRATION_FRAMES, CALIBRATION_SEED, 2, 150))
    return out


def run(cfg: ExportConfig) -> dict:
    """Export, verify and report: fp32 (checked against torch), int8 builds, their MKPE."""
    from direg3d.train.checkpoint import load_checkpoint

    net, norm, _ = load_checkpoint(cfg.checkpoint)
    cfg.out.mkdir(parents=True, exist_ok=True)
    report: dict = {"checkpoint": str(cfg.checkpoint)}
    with tqdm(total=3 if cfg.int8 else 2, desc="direg3d-export") as steps:
        fp32 = export_fp32(cfg, net, norm, report)
        steps.update()
        if cfg.int8:
            export_int8(cfg, fp32, report)
        steps.update()
        if cfg.test_data is not None:
            evaluate_builds(cfg, report)
        steps.update()
    (cfg.out / "export_report.json").write_text(json.dumps(report, indent=1))
    return report


def export_fp32(cfg: ExportConfig, net, norm, report: dict) -> Path:
    """The fp32 graph (and the fixed variant), checked output by output against torch on the
    test (or calibration) crops, or random inputs; its latency."""
    from direg3d.synth.dataset import SynthDataset

    fp32 = export_onnx(net, norm, cfg.out / f"{cfg.name}_fp32.onnx", with_decoder=cfg.with_decoder)
    sess = make_session(fp32, cfg.threads)
    diffs, diffs_px = [], []
    source = cfg.test_data or cfg.calibration
    real = SynthDataset(source) if source is not None else None
    metric = 2 * len(OUTPUTS)  # the 3D outputs (metres, radians) come first, 2D ones (pixels) next
    n2d = len(OUTPUTS_2D) if net.config.keypoints_2d else 0
    for n, p in ((4, 2), (1, 0), (2, 1), (3, 0)):
        ex = data_inputs(real, n, p) if real is not None else example_inputs(n, p, seed=n)
        out = sess.run(None, {k: ex[k] for k in INPUTS})
        ref = torch_reference(net, norm, ex)
        err = [
            float(np.abs(a - b).max()) if a.size else 0.0 for a, b in zip(out, ref, strict=False)
        ]
        diffs.append(max(err[:metric] + err[metric + n2d :]))
        diffs_px.append(max(err[metric : metric + n2d], default=0.0))
    report["fp32_vs_torch_max_abs_m"] = max(diffs)
    if net.config.keypoints_2d:
        report["fp32_vs_torch_max_abs_px"] = max(diffs_px)
    report["fp32_vs_torch_inputs"] = str(source) if source is not None else "random"
    report["files"] = {"fp32": fp32.name}
    report["size_bytes"] = {"fp32": fp32.stat().st_size}
    if cfg.fixed:
        fixed = export_onnx(net, norm, cfg.out / f"{cfg.name}_fp32_fixed.onnx", fixed=True)
        report["files"]["fp32_fixed"] = fixed.name
    report["latency_4crops_ms"] = {"fp32": latency_ms(fp32, cfg.threads)}
    report["machine"] = cpu_description()  # latency and int8 accuracy depend on the CPU
    return fp32


def quantization_settings(cfg: ExportConfig, reduce_range: bool | None = None):
    """The :class:`QuantizationSettings` an ExportConfig asks for."""
    return QuantizationSettings(
        method=cfg.method,
        reduce_range=cfg.reduce_range if reduce_range is None else reduce_range,
        calibration_count=cfg.calibration_count,
        quantize_heads=cfg.quantize_heads,
        quantize_stem=cfg.quantize_stem,
        int8_float_weights=cfg.int8_float_weights,
        prefixes=QUANTIZED_PREFIXES + (KEYPOINTS_2D_PREFIXES if cfg.quantize_2d_head else ()),
        fp32_prefixes=(() if cfg.quantize_first_stage else (FIRST_STAGE_PREFIX,))
        + (() if cfg.quantize_stereo_fusion else STEREO_FUSION_PREFIXES),
    )


def export_int8(cfg: ExportConfig, fp32: Path, report: dict) -> None:
    """The int8 build (and with ``vnni_variant`` the 8-bit-weight one), calibrated on
    ``calibration`` or a seeded synthetic set rendered for it; sizes, latency, node counts."""
    from direg3d.synth.dataset import SynthDataset

    if cfg.vnni_variant and not cfg.reduce_range:
        raise ValueError(
            "vnni_variant: the main int8 file already has 8-bit weights "
            "(--no-reduce-range); expected one of the two flags, got both"
        )
    calibration = cfg.calibration
    if calibration is None:
        calibration = _render_calibration_set(cfg.out / "calibration_data")
        report["calibration_rendered"] = {
            "frames": CALIBRATION_FRAMES,
            "seed": CALIBRATION_SEED,
            "path": str(calibration),
        }
    report["calibration"] = str(calibration)
    settings = quantization_settings(cfg)
    reader = SynthCalibrationReader(
        SynthDataset(calibration),
        cfg.calibration_count,
        stereo_only=cfg.method != CalibrationMethod.MINMAX,
    )
    int8 = quantize_int8(fp32, cfg.out / f"{cfg.name}_int8.onnx", reader, settings)
    report["files"]["int8"] = int8.name
    report["size_bytes"]["int8"] = int8.stat().st_size
    report["size_ratio_int8_fp32"] = int8.stat().st_size / fp32.stat().st_size
    report["latency_4crops_ms"]["int8"] = latency_ms(int8, cfg.threads)
    report["latency_ratio_int8_fp32"] = (
        report["latency_4crops_ms"]["int8"]["p50"] / report["latency_4crops_ms"]["fp32"]["p50"]
    )
    report["node_counts"] = {"int8": node_counts(int8), "fp32": node_counts(fp32)}
    report["quantization"] = json.loads(settings.to_json())
    if cfg.vnni_variant:
        vnni_settings = quantization_settings(cfg, reduce_range=False)
        reader.rewind()
        vnni = quantize_int8(fp32, cfg.out / f"{cfg.name}_int8_vnni.onnx", reader, vnni_settings)
        report["files"]["int8_vnni"] = vnni.name
        report["size_bytes"]["int8_vnni"] = vnni.stat().st_size
        report["latency_4crops_ms"]["int8_vnni"] = latency_ms(vnni, cfg.threads)
        report["quantization_int8_vnni"] = json.loads(vnni_settings.to_json())


def evaluate_builds(cfg: ExportConfig, report: dict) -> None:
    """MKPE of every build on the first ``test_crops`` crops of ``test_data``, and the int8
    builds' cost against fp32."""
    from direg3d.synth.dataset import SynthDataset
    from direg3d.train.evaluate import evaluate

    test = SynthDataset(cfg.test_data)
    crops = np.arange(min(cfg.test_crops, test.num_crops))
    report["mkpe_mm"] = {}
    for key in ("fp32", "int8", "int8_vnni"):
        if key in report["files"]:
            rep = evaluate(OnnxPredictor(cfg.out / report["files"][key], cfg.threads), test, crops)
            report["mkpe_mm"][key] = {
                "mono": rep["mono"]["mkpe_mm"],
                "stereo": rep.get("stereo", {}).get("mkpe_mm"),
            }
    for key in ("int8", "int8_vnni"):
        if key in report["mkpe_mm"]:
            report[f"mkpe_{key}_minus_fp32_mm"] = {
                k: report["mkpe_mm"][key][k] - report["mkpe_mm"]["fp32"][k]
                for k in ("mono", "stereo")
                if report["mkpe_mm"][key][k] is not None
            }


#: the flags ``direg3d-export`` keeps; the quantization experiments' knobs (which layers go
#: int8, calibration method and count, reduce_range, float weights) are ExportConfig fields set
#: in a settings file (``--settings FILE``, JSON)
CLI_FIELDS = tuple(
    "checkpoint out int8 vnni_variant fixed calibration test_data threads name".split()
)
_PATHS = ("checkpoint", "out", "calibration", "test_data")


def load_settings(path: Path) -> dict:
    """ExportConfig fields from a JSON (or YAML) file (``method`` by name)."""
    data = load_fields(path, ExportConfig, "settings", _PATHS)
    if "method" in data:
        data["method"] = CalibrationMethod(data["method"])
    return data


def config_from_args(argv: list[str] | None = None) -> ExportConfig:
    d = ExportConfig()
    p = argparse.ArgumentParser(prog="direg3d-export", description=__doc__.splitlines()[0])
    p.add_argument("--settings", type=Path, default=None, help="JSON of ExportConfig fields")
    p.add_argument("--checkpoint", type=Path, default=None, help=f"default {d.checkpoint}")
    p.add_argument("--out", type=Path, default=None, help=f"default {d.out}")
    p.add_argument("--int8", action="store_true", default=None)
    p.add_argument(
        "--vnni-variant",
        action="store_true",
        default=None,
        help="also write NAME_int8_vnni.onnx with 8-bit weights, for VNNI CPUs",
    )
    p.add_argument("--fixed", action="store_true", default=None, help="also the static 4/2 variant")
    p.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help="direg3d-synth data set (default with --int8: a seeded set rendered on the spot)",
    )
    p.add_argument("--test-data", type=Path, default=None, help="data set for MKPE fp32 vs int8")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--name", default=None)
    p.add_argument(
        "--detector",
        type=Path,
        default=None,
        help="export this hand-detector checkpoint (direg3d-train-detector) instead",
    )
    p.add_argument(
        "--verifier",
        type=Path,
        default=None,
        help="export this hand-verifier checkpoint (direg3d-train-verifier) instead",
    )
    p.add_argument(
        "--threshold-data",
        type=Path,
        default=None,
        help="with --detector or --verifier: held-out set (with empty frames) its threshold "
        "is chosen on (--verifier: made with --store-frames --detector-frames)",
    )
    a = vars(p.parse_args(argv))
    a.pop("detector")
    a.pop("verifier")
    a.pop("threshold_data")
    settings = a.pop("settings")
    try:
        base = load_settings(settings) if settings is not None else {}
        return ExportConfig(**{**base, **{k: v for k, v in a.items() if v is not None}})
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"direg3d-export: {exc}") from None


def _detector_flag(argv: list[str] | None, flag: str = "--detector") -> Path | None:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument(flag, type=Path, default=None, dest="value")
    return p.parse_known_args(argv)[0].value


def main(argv: list[str] | None = None) -> None:
    cfg = config_from_args(argv)
    detector = _detector_flag(argv)
    verifier = _detector_flag(argv, "--verifier")
    try:
        if verifier is not None:
            from direg3d.detector.verifier_export import export_verifier

            if not verifier.is_file():
                raise ValueError(f"verifier: no such file {verifier}")
            if cfg.calibration is None:
                raise ValueError("calibration: --verifier needs a data set with --verifier-patches")
            report = export_verifier(
                verifier,
                cfg.out,
                cfg.int8,
                cfg.calibration,
                _detector_flag(argv, "--threshold-data"),
                cfg.test_data,
                threads=cfg.threads,
            )
            (cfg.out / "verifier_export_report.json").write_text(json.dumps(report, indent=1))
        elif detector is not None:
            from direg3d.detector.export import export_detector

            if not detector.is_file():
                raise ValueError(f"detector: no such file {detector}")
            report = export_detector(
                detector,
                cfg.out,
                cfg.int8,
                cfg.calibration,
                cfg.test_data,
                cfg.threads,
                _detector_flag(argv, "--threshold-data"),
            )
            (cfg.out / "detector_export_report.json").write_text(json.dumps(report, indent=1))
        else:
            report = run(cfg)
    except ValueError as exc:
        raise SystemExit(f"direg3d-export: {exc}") from None
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
