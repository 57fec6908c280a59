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

Nodes left in float (the heads and stem when they are not quantized; the hand layer, whose
model constants are graph constants rather than initializers, stays fp32 as it is) keep fp32
arithmetic but, with ``int8_float_weights``, store their weights as
int8 per output channel times a scale (weight-only, "W8A32", see :func:`int8_weights_only`): the
file shrinks by about 4x for those weights while their products stay fp32, so the accuracy cost
is the weight rounding alone (at most 1/254 of each channel's largest weight), and the session
folds them back into fp32 weights at load time, so it costs no latency either.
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
#: the first residual stage (16 channels at 32x32): its int8 convolutions cost more than its
#: fp32 ones on AVX2 without VNNI (4 crops: 4.16 ms all int8 vs 4.01 ms with it fp32, fp32 3.78)
FIRST_STAGE_PREFIX = "/backbone/stages/stages.0/"
#: the stereo branch's FC layers (extrinsics FC and stereo fusion): int8 there cost the stage-8
#: model +0.51 mm stereo MKPE over fp32 on 1200 test crops, fp32 arithmetic (int8 weights)
#: +0.16 mm, at the same 4-crop latency (2.95 ms) and a smaller file
STEREO_FUSION_PREFIXES = ("/stereo_meta/", "/stereo_fusion/")
#: the 2D head's convolutions (not its logits, softmax and soft-argmax, which stay fp32)
KEYPOINTS_2D_PREFIXES = ("/keypoints_2d/lateral", "/keypoints_2d/smooth/", "/keypoints_2d/fine/")
WEIGHT_ONLY_OPS = ("Conv", "Gemm", "MatMul")
WEIGHT_ONLY_MIN_ELEMENTS = 1024
QUANTIZED_OPS = ("Conv", "Gemm", "MatMul", "Add", "Relu", "GlobalAveragePool", "Flatten", "Concat")


@dataclass(frozen=True)
class QuantizationSettings:
    method: CalibrationMethod = CalibrationMethod.MINMAX
    per_channel: bool = True
    reduce_range: bool = True
    calibration_count: int = 256
    percentile: float = 99.99
    prefixes: tuple[str, ...] = QUANTIZED_PREFIXES
    quantize_heads: bool = False
    quantize_stem: bool = False
    int8_float_weights: bool = True
    # kept float besides stem/heads
    fp32_prefixes: tuple[str, ...] = (FIRST_STAGE_PREFIX, *STEREO_FUSION_PREFIXES)

    def selected(self, name: str) -> bool:
        """Whether a node (by its exported name) is quantized under these settings."""
        prefixes = self.prefixes + (HEAD_PREFIXES if self.quantize_heads else ())
        if not self.quantize_stem and name.startswith(STEM_PREFIX):
            return False
        if self.fp32_prefixes and name.startswith(self.fp32_prefixes):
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


def int8_weights_only(model: onnx.ModelProto, min_elements: int = WEIGHT_ONLY_MIN_ELEMENTS) -> int:
    """Store the fp32 weights of float Conv/Gemm/MatMul nodes as int8 times a per-channel scale.

    Symmetric per output channel (scale = max|w| / 127): axis 0 for Conv and for Gemm with
    ``transB=1`` (weights (out, in)), the last axis for MatMul and plain Gemm (weights (in, out)).
    The weight becomes ``Cast(int8 -> float) * scale``, constants that onnxruntime folds back into
    an fp32 weight when the session loads, so the arithmetic and the speed are fp32's and only
    the file shrinks. (A ``DequantizeLinear`` would not do here: onnxruntime rewrites
    DequantizeLinear -> MatMul into MatMulNBits with int8 activations, which costs accuracy, and
    it would dequantize at every call.) Only initializers with at least ``min_elements`` values
    that feed input 1 of such a node are converted; a shared one is converted once. Returns the
    number of weights converted; the model is changed in place.
    """
    import numpy as np
    from onnx import helper, numpy_helper

    inits = {t.name: t for t in model.graph.initializer}
    done: dict[str, str] = {}
    new_nodes = []
    for node in model.graph.node:
        if node.op_type not in WEIGHT_ONLY_OPS or len(node.input) < 2:
            continue
        name = node.input[1]
        if name in done:
            node.input[1] = done[name]
            continue
        t = inits.get(name)
        if t is None or t.data_type != onnx.TensorProto.FLOAT:
            continue
        w = numpy_helper.to_array(t)
        if w.size < min_elements or w.ndim < 2:
            continue
        trans_b = any(a.name == "transB" and a.i == 1 for a in node.attribute)
        axis = 0 if node.op_type == "Conv" or (node.op_type == "Gemm" and trans_b) else w.ndim - 1
        red = tuple(i for i in range(w.ndim) if i != axis)
        scale = np.abs(w).max(axis=red, keepdims=True) / 127.0
        scale = np.where(scale > 0, scale, 1.0).astype(np.float32)
        q = np.clip(np.rint(w / scale), -127, 127).astype(np.int8)
        base = f"{name}_w8"
        model.graph.initializer.extend(
            [numpy_helper.from_array(q, base), numpy_helper.from_array(scale, f"{base}_scale")]
        )
        new_nodes += [
            helper.make_node(
                "Cast", [base], [f"{base}_float"], name=f"{base}_Cast", to=onnx.TensorProto.FLOAT
            ),
            helper.make_node(
                "Mul", [f"{base}_float", f"{base}_scale"], [f"{base}_weight"], name=f"{base}_Mul"
            ),
        ]
        done[name] = f"{base}_weight"
        node.input[1] = done[name]
    # the new nodes first (their inputs are initializers): the graph stays sorted
    nodes = new_nodes + list(model.graph.node)
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    used = {i for n in nodes for i in n.input}
    keep = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)
    return len(done)


def quantize_int8(fp32_path: Path, out_path: Path, reader, settings: QuantizationSettings) -> Path:
    """Quantize ``fp32_path`` with calibration feeds from ``reader``; metadata is carried over."""
    from onnxruntime.quantization import quantize_static

    from direg3d.export.onnx_export import set_metadata

    out_path = Path(out_path)
    quantize_static(str(fp32_path), str(out_path), reader, **settings.to_ort(fp32_path))
    src = {p.key: p.value for p in onnx.load(str(fp32_path)).metadata_props}
    model = onnx.load(str(out_path))
    if settings.int8_float_weights:
        int8_weights_only(model)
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
        "float_compute_int8_weights": 0,
        "float_compute": 0,
    }
    for n in model.graph.node:
        if n.op_type == "QuantizeLinear":
            counts["quantize_linear"] += 1
        elif n.op_type == "DequantizeLinear":
            counts["dequantize_linear"] += 1
        elif n.op_type in ("Conv", "Gemm", "MatMul"):
            src = produced_by.get(n.input[0])
            wsrc = produced_by.get(n.input[1]) if len(n.input) > 1 else None
            if src is not None and src.op_type == "DequantizeLinear":
                counts["quantized_compute"] += 1
            elif wsrc is not None and wsrc.op_type == "Mul" and wsrc.name.endswith("_w8_Mul"):
                counts["float_compute_int8_weights"] += 1
            else:
                counts["float_compute"] += 1
    return counts
