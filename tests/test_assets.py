"""The shipped default model: its checkpoint exports, and the shipped ONNX files are that
checkpoint (fp32 within 1e-4 m of torch, int8 close to fp32, a third of its size)."""

import json

import numpy as np
import onnx
import pytest

pytest.importorskip("torch")

from direg3d.assets import (  # noqa: E402
    DEFAULT_CHECKPOINT,
    DEFAULT_FP32,
    DEFAULT_INT8,
    DEFAULT_INT8_VNNI,
)
from direg3d.contract import OUTPUTS_2D  # noqa: E402
from direg3d.export.cli import data_inputs  # noqa: E402
from direg3d.export.onnx_export import (  # noqa: E402
    INPUTS,
    export_onnx,
    read_metadata,
    torch_reference,
)
from direg3d.runtime.predictor import OnnxPredictor, make_session  # noqa: E402
from direg3d.train.checkpoint import load_checkpoint  # noqa: E402
from direg3d.train.evaluate import evaluate  # noqa: E402


@pytest.fixture(scope="module")
def default_model():
    net, norm, _ = load_checkpoint(DEFAULT_CHECKPOINT)
    return net, norm


def test_default_checkpoint_exports(default_model, small_export, tmp_path):
    net, norm = default_model
    path = export_onnx(net, norm, tmp_path / "default_fp32.onnx")
    onnx.checker.check_model(str(path), full_check=True)
    ex = data_inputs(small_export["data"], 4, 2)
    sess = make_session(path)
    out = sess.run(None, {k: ex[k] for k in INPUTS})
    ref = torch_reference(net, norm, ex)
    names = [o.name for o in sess.get_outputs()]
    # metres (and radians, log-variances) to 1e-4; the 2D head's crop pixels to 1e-2 px
    for name, a, b in zip(names, out, ref, strict=True):
        if a.size:
            tol = 1e-2 if name in OUTPUTS_2D else 1e-4
            assert float(np.abs(a - b).max()) <= tol, (name, float(np.abs(a - b).max()))


def test_shipped_onnx_files_are_the_default_checkpoint(default_model, small_export):
    net, norm = default_model
    ex = data_inputs(small_export["data"], 4, 2)
    feed = {k: ex[k] for k in INPUTS}
    ref = torch_reference(net, norm, feed)
    fp32 = make_session(DEFAULT_FP32).run(None, feed)
    assert float(np.abs(fp32[0] - ref[0]).max()) <= 1e-4  # the shipped fp32 is this checkpoint
    # the int8 builds against fp32 on a metric: MKPE on the small rendered set (~90 crops). Per
    # crop they differ by a few millimetres where the network is unsure (a far mono hand); the
    # VNNI build is checked here too: on a host without VNNI its 8-bit u8s8 products may
    # saturate, which this bound would catch as well as a broken file
    data = small_export["data"]
    ref_rep = evaluate(OnnxPredictor(DEFAULT_FP32), data)
    for path, reduce_range in ((DEFAULT_INT8, True), (DEFAULT_INT8_VNNI, False)):
        rep = evaluate(OnnxPredictor(path), data)
        for head in ("mono", "stereo"):
            delta = rep[head]["mkpe_mm"] - ref_rep[head]["mkpe_mm"]
            print(f"shipped {path.name} - fp32, {head} MKPE: {delta:+.2f} mm")
            assert abs(delta) < 2.0, (path.name, head, delta)
        assert path.stat().st_size <= DEFAULT_FP32.stat().st_size / 3
        q = json.loads(read_metadata(path)["quantization"])
        assert q["reduce_range"] is reduce_range and q["format"] == "QDQ"
