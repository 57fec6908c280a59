"""Benchmark: int8 quantization variants of one checkpoint, side by side with fp32, in one run.

For each variant: file size, 4-crop latency (onnxruntime, 2 threads), MKPE mono/stereo on a
test set, and the quantized/float node counts. The shipped settings are chosen from this table
(by MKPE first, then latency and size).

    python benchmarks/int8_variants.py --checkpoint runs/main/best.pt \
        --calibration DATA --test-data DATA [--json benchmarks/results/int8_variants.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from direg3d.calibration import SynthCalibrationReader
from direg3d.export.cli import latency_ms
from direg3d.export.onnx_export import export_onnx
from direg3d.export.quantize import (
    FIRST_STAGE_PREFIX,
    STEREO_FUSION_PREFIXES,
    QuantizationSettings,
    node_counts,
    quantize_int8,
)
from direg3d.machine import cpu_description
from direg3d.runtime.predictor import OnnxPredictor
from direg3d.synth.dataset import SynthDataset
from direg3d.train.checkpoint import load_checkpoint
from direg3d.train.evaluate import evaluate

VARIANTS = {
    # shipped: backbone stages 2-4 + metadata and fusion FC int8; first stage, stereo branch FC,
    # heads, stem and shape blend fp32 arithmetic with int8 weights
    "shipped": QuantizationSettings(),
    "int8_stereo_fusion": QuantizationSettings(fp32_prefixes=(FIRST_STAGE_PREFIX,)),
    "int8_first_stage": QuantizationSettings(fp32_prefixes=STEREO_FUSION_PREFIXES),
    "fp32_first_two_stages": QuantizationSettings(
        fp32_prefixes=(FIRST_STAGE_PREFIX, "/backbone/stages/stages.1/", *STEREO_FUSION_PREFIXES)
    ),
    "shipped_fp32_weights": QuantizationSettings(int8_float_weights=False),
    "int8_stem_and_first_stage": QuantizationSettings(
        quantize_stem=True, fp32_prefixes=STEREO_FUSION_PREFIXES
    ),
    "all_fc": QuantizationSettings(quantize_heads=True, quantize_stem=True, fp32_prefixes=()),
    "shipped_no_reduce_range": QuantizationSettings(reduce_range=False),
    "shipped_percentile": QuantizationSettings(method="percentile"),
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--calibration", type=Path, required=True)
    p.add_argument("--test-data", type=Path, required=True)
    p.add_argument("--test-crops", type=int, default=1200)
    p.add_argument("--count", type=int, default=256)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS))
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args()
    net, norm, _ = load_checkpoint(a.checkpoint)
    calib = SynthDataset(a.calibration)
    test = SynthDataset(a.test_data)
    crops = np.arange(min(a.test_crops, test.num_crops))
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = export_onnx(net, norm, Path(tmp) / "fp32.onnx")
        models = {"fp32": (fp32, None)}
        for name in a.variants:
            s = VARIANTS[name]
            s = replace(s, calibration_count=a.count)
            out = quantize_int8(
                fp32,
                Path(tmp) / f"{name}.onnx",
                SynthCalibrationReader(calib, a.count, stereo_only=s.method != "minmax"),
                s,
            )
            models[name] = (out, s)
        for name, (path, _s) in models.items():
            rep = evaluate(OnnxPredictor(path), test, crops)
            rows[name] = {
                "size_bytes": path.stat().st_size,
                "latency_4crops_ms": latency_ms(path, 2),
                "mkpe_mono_mm": rep["mono"]["mkpe_mm"],
                "mkpe_stereo_mm": rep.get("stereo", {}).get("mkpe_mm"),
                "nodes": node_counts(path),
            }
            print(name, json.dumps(rows[name]))
    base = rows["fp32"]
    for r in rows.values():
        r["size_ratio"] = r["size_bytes"] / base["size_bytes"]
        r["latency_ratio"] = r["latency_4crops_ms"]["p50"] / base["latency_4crops_ms"]["p50"]
        r["mkpe_mono_delta_mm"] = r["mkpe_mono_mm"] - base["mkpe_mono_mm"]
    out = {
        "checkpoint": str(a.checkpoint),
        "test_crops": int(len(crops)),
        "machine": cpu_description(),  # latency ranks, and whether int8 pays, depend on it
        "variants": rows,
    }
    print(json.dumps(out, indent=1))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
