"""ONNX export of the inference graph, self-describing metadata, and its verification."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from direg3d.contract import (
    CROP_SIZE,
    FORMAT_VERSION,
    INPUTS,
    METADATA_DIM,
    STEREO_DIM,
    ModelContract,
    output_names,
)
from direg3d.export.graph import InferenceGraph
from direg3d.model import Direg3dNet
from direg3d.train.data import Normalizers

OPSET = 17


def example_inputs(n: int = 4, p: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    pairs = np.array([[0, 1], [2, 3]], np.int64)[:p] % max(n, 1)
    return {
        "crops": rng.integers(0, 255, (n, 1, CROP_SIZE, CROP_SIZE), dtype=np.uint8),
        "meta": rng.normal(0, 1, (n, METADATA_DIM)).astype(np.float32),
        "pairs": pairs,
        "stereo": rng.normal(0, 0.1, (p, STEREO_DIM)).astype(np.float32),
    }


def export_onnx(
    net: Direg3dNet,
    norm: Normalizers,
    path: Path,
    fixed: bool = False,
    with_decoder: bool = False,
    extra_metadata: dict | None = None,
) -> Path:
    """Export the inference graph (dynamic N = 1..4, P = 0..2, or the fixed 4/2 variant)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    graph = InferenceGraph(net, norm, fixed=fixed, with_decoder=with_decoder).eval()
    ex = example_inputs()
    args = [torch.as_tensor(ex[k]) for k in INPUTS]
    names = list(INPUTS)
    dynamic = None
    if fixed:
        args += [torch.ones(4), torch.ones(2)]
        names += ["crop_valid", "pair_valid"]
    else:
        outs = output_names(with_decoder, net.config.keypoints_2d)
        dynamic = {"crops": {0: "N"}, "meta": {0: "N"}, "pairs": {0: "P"}, "stereo": {0: "P"}}
        dynamic.update({o: {0: "P" if o.startswith("pair_") else "N"} for o in outs})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            graph,
            tuple(args),
            str(path),
            input_names=names,
            output_names=output_names(with_decoder, net.config.keypoints_2d),
            dynamic_axes=dynamic,
            opset_version=OPSET,
            dynamo=False,
        )
    model = onnx.load(str(path))
    meta = model_metadata(net, norm, fixed, with_decoder)
    meta.update(extra_metadata or {})
    set_metadata(model, meta)
    onnx.save(model, str(path))
    onnx.checker.check_model(str(path), full_check=True)
    return path


def model_contract(net: Direg3dNet, fixed: bool = False, with_decoder: bool = False):
    """The :class:`~direg3d.contract.ModelContract` of ``net`` exported this way."""
    return ModelContract(
        hand_template_id=net.layer.template_id,
        mean_hand_size_m=net.mean_hand_size_m,
        keypoints_2d=net.config.keypoints_2d,
        fixed=fixed,
        with_decoder=with_decoder and net.decoder is not None,
    )


def model_metadata(net: Direg3dNet, norm: Normalizers, fixed: bool, with_decoder: bool) -> dict:
    contract = model_contract(net, fixed, with_decoder)
    return {
        "format_version": FORMAT_VERSION,
        "contract": contract.to_json(),
        "normalization": json.dumps(norm.to_dict()),
        "variant": "fixed" if fixed else "dynamic",
        "with_decoder": json.dumps(contract.with_decoder),
        "network": json.dumps(net.config.__dict__),
        "quantization": json.dumps(None),
    }


def set_metadata(model: onnx.ModelProto, meta: dict) -> None:
    existing = {p.key: p for p in model.metadata_props}
    for k, v in meta.items():
        if k in existing:
            existing[k].value = str(v)
        else:
            model.metadata_props.add(key=k, value=str(v))


def read_metadata(path: Path) -> dict:
    """The metadata_props of a direg3d ONNX model; a corrupt or foreign file raises ValueError."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"model: no such file {path}")
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # protobuf raises DecodeError and friends
        raise ValueError(
            f"model {path}: not a readable ONNX file ({type(exc).__name__}: {exc})"
        ) from None
    meta = {p.key: p.value for p in model.metadata_props}
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"model {path}: not a direg3d model (format_version {meta.get('format_version')!r}, expected {FORMAT_VERSION!r})"
        )
    return meta


def torch_reference(net: Direg3dNet, norm: Normalizers, inputs: dict) -> list[np.ndarray]:
    graph = InferenceGraph(net, norm).eval()
    with torch.no_grad():
        outs = graph(*[torch.as_tensor(inputs[k]) for k in INPUTS])
    return [o.numpy() for o in outs]
