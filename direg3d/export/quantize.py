"""int8 static quantization (QDQ, per-channel int8 weights, uint8 activations).

Our typed ``QuantizationSettings`` is translated into onnxruntime's options in one function
(:meth:`QuantizationSettings.to_ort`). Only the image backbone and the metadata/fusion FC layers
are quantized, and with ``quantize_heads`` the heads' fully connected layers; the hand layer
(skinning, rotations, the kinematic chain: few FLOPs, precision-sensitive) always stays fp32.
Which variant ships is decided by ``benchmarks/int8_variants.py`` (size, latency, MKPE).

On x86 CPUs without VNNI (AVX2 only, such as AMD Zen 1), onnxruntime's u8s8 kernels use
``vpmaddubsw``, whose 16-bit intermediate sums can saturate; ``reduce_range=True`` quantizes
weights to 7 bits so that they cannot. It is the default here and chosen by measured MKPE
(see the export report).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import onnx

from direg3d.calibration.readers import CalibrationMethod

QUANTIZED_PREFIXES = ("/backbone/", "/meta/", "/fusion/", "/stereo_meta/", "/stereo_fusion/")
HEAD_PREFIXES = ("/heads/", "/stereo_heads/")
STEM_PREFIX = "/backbone/stem/"
QUANTIZED_OPS = ("Conv", "Gemm", "MatMul", "Add", "Relu", "GlobalAveragePool", "Flatten", "Concat")


@dataclass(frozen=True)
class QuantizationSettings:
    method: CalibrationMethod = CalibrationMethod.MINMAX
    per_channel: bool = True
    reduce_range: bool = True
    calibration_count: int = 256
    percentile: float = 99.99
    prefixes: tuple[str, ...] = QUANTIZED_PREFIXES
    quantize_heads: bool = True
    quantize_stem: bool = True

    def selected(self, name: str) -> bool:
        """Whether a node (by its exported name) is quantized under these settings."""
        prefixes = self.prefixes + (HEAD_PREFIXES if self.quantize_heads else ())
        if not self.quantize_stem and name.startswith(STEM_PREFIX):
            return False
        return name.startswith(prefixes)

    def to_ort(self, model_path: Path) -> dict:
        """keyword arguments of ``onnxruntime.quantization.quantize_static``."""
        from onnxruntime.quantization import CalibrationMethod as OrtMethod
        from onnxruntime.quantization import QuantFormat, QuantType

        model = onnx.load(str(model_path))
        nodes = [
            n.name for n in model.graph.node if n.op_type in QUANTIZED_OPS and self.selected(n.name)
        ]
        method = {
            CalibrationMethod.MINMAX: OrtMethod.MinMax,
            CalibrationMethod.ENTROPY: OrtMethod.Entropy,
            CalibrationMethod.PERCENTILE: OrtMethod.Percentile,
        }[CalibrationMethod(self.method)]
        extra = {"ActivationSymmetric": False, "WeightSymmetric": True}
        if method == OrtMethod.Percentile:
            extra["CalibPercentile"] = self.percentile
        return {
            "quant_format": QuantFormat.QDQ,
            "activation_type": QuantType.QUInt8,
            "weight_type": QuantType.QInt8,
            "per_channel": self.per_channel,
            "reduce_range": self.reduce_range,
            "nodes_to_quantize": nodes,
            "calibrate_method": method,
            "extra_options": extra,
        }

    def to_json(self) -> str:
        d = asdict(self)
        d["method"] = CalibrationMethod(self.method).value
        d["activations"] = "uint8"
        d["weights"] = "int8 per-channel" if self.per_channel else "int8"
        d["format"] = "QDQ"
        return json.dumps(d)


def quantize_int8(fp32_path: Path, out_path: Path, reader, settings: QuantizationSettings) -> Path:
    """Quantize ``fp32_path`` with calibration feeds from ``reader``; metadata is carried over."""
    from onnxruntime.quantization import quantize_static

    from direg3d.export.onnx_export import set_metadata

    out_path = Path(out_path)
    quantize_static(str(fp32_path), str(out_path), reader, **settings.to_ort(fp32_path))
    src = {p.key: p.value for p in onnx.load(str(fp32_path)).metadata_props}
    model = onnx.load(str(out_path))
    src["quantization"] = settings.to_json()
    set_metadata(model, src)
    onnx.save(model, str(out_path))
    onnx.checker.check_model(str(out_path), full_check=True)
    return out_path


def node_counts(path: Path) -> dict:
    """How many compute nodes run on quantized inputs vs float, and the Q/DQ nodes."""
    model = onnx.load(str(path))
    produced_by = {o: n for n in model.graph.node for o in n.output}
    counts = {
        "quantize_linear": 0,
        "dequantize_linear": 0,
        "quantized_compute": 0,
        "float_compute": 0,
    }
    for n in model.graph.node:
        if n.op_type == "QuantizeLinear":
            counts["quantize_linear"] += 1
        elif n.op_type == "DequantizeLinear":
            counts["dequantize_linear"] += 1
        elif n.op_type in ("Conv", "Gemm", "MatMul"):
            src = produced_by.get(n.input[0])
            if src is not None and src.op_type == "DequantizeLinear":
                counts["quantized_compute"] += 1
            else:
                counts["float_compute"] += 1
    return counts
