"""ONNX export, metadata, int8 quantization and their agreement (issue 6)."""

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from direg3d.export.onnx_export import INPUTS, example_inputs, read_metadata, torch_reference  # noqa: E402
from direg3d.export.predictor import make_session  # noqa: E402
from direg3d.export.quantize import node_counts  # noqa: E402


@pytest.mark.parametrize("n, p", [(1, 0), (2, 1), (3, 1), (4, 0), (4, 2)])
def test_onnx_matches_torch_dynamic_n(small_export, n, p):
    sess = make_session(small_export["fp32"])
    ex = example_inputs(n, p, seed=n + p)
    out = sess.run(None, {k: ex[k] for k in INPUTS})
    ref = torch_reference(small_export["net"], small_export["norm"], ex)
    assert out[0].shape == (n, 21, 3) and out[7].shape == (p, 21, 3)
    err = max(float(np.abs(a - b).max()) for a, b in zip(out, ref, strict=True) if a.size)
    assert err <= 1e-4, f"ORT vs torch max abs {err:.3g}"


def test_fixed_variant_masks(small_export):
    sess = make_session(small_export["fixed"])
    ex = example_inputs(4, 2)
    valid = {
        "crop_valid": np.array([1, 1, 1, 0], np.float32),
        "pair_valid": np.array([1, 0], np.float32),
    }
    out = sess.run(None, {**{k: ex[k] for k in INPUTS}, **valid})
    ref = torch_reference(small_export["net"], small_export["norm"], ex)
    np.testing.assert_allclose(out[0][:3], ref[0][:3], atol=1e-4)
    assert (out[0][3] == 0).all() and (out[7][1] == 0).all()
    np.testing.assert_allclose(out[7][0], ref[7][0], atol=1e-4)


def test_metadata_round_trip(small_export):
    meta = read_metadata(small_export["int8"])
    assert meta["format_version"] == "direg3d-onnx-1"
    assert (
        json.loads(meta["keypoint_order"])[0] == "wrist"
        and len(json.loads(meta["keypoint_order"])) == 21
    )
    assert meta["hand_template_id"] == "direg3d-builtin-hand-v1"
    norm = json.loads(meta["normalization"])
    np.testing.assert_allclose(norm["meta"]["minimum"], small_export["norm"].meta.minimum)
    q = json.loads(meta["quantization"])
    assert q["format"] == "QDQ" and q["activations"] == "uint8" and q["reduce_range"] is True
    assert json.loads(meta["input_spec"])["max_crops"] == 4
    assert json.loads(read_metadata(small_export["fp32"])["quantization"]) is None


def test_int8_agrees_with_fp32(small_export):
    data = small_export["data"]
    crops = np.asarray(data["crop_image"][:4])[:, None]
    meta = np.asarray(data["crop_meta"][:4], np.float32)
    feed = {
        "crops": crops,
        "meta": meta,
        "pairs": np.zeros((0, 2), np.int64),
        "stereo": np.zeros((0, 12), np.float32),
    }
    a = make_session(small_export["fp32"]).run(None, feed)[0]
    b = make_session(small_export["int8"]).run(None, feed)[0]
    err_mm = 1000 * np.linalg.norm(a - b, axis=-1).mean()
    print(f"int8 vs fp32 (random weights): mean keypoint difference {err_mm:.2f} mm")
    assert err_mm < 15.0  # random weights: a loose bound; the trained model's report is tighter
    counts = node_counts(small_export["int8"])
    assert counts["quantized_compute"] >= 8 and counts["quantize_linear"] > 0
    assert small_export["int8"].stat().st_size < small_export["fp32"].stat().st_size


def test_corrupt_files_clear_errors(tmp_path, small_export):
    from direg3d.export.cli import ExportConfig, run
    from direg3d.train.checkpoint import load_checkpoint

    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00not an onnx file" * 10)
    with pytest.raises(ValueError, match="bad.onnx: not a readable ONNX file"):
        read_metadata(bad)
    with pytest.raises(ValueError, match="no such file"):
        read_metadata(tmp_path / "missing.onnx")
    ck = tmp_path / "bad.pt"
    ck.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="bad.pt: cannot read it"):
        load_checkpoint(ck)
    with pytest.raises(ValueError, match="no such file"):
        run(ExportConfig(checkpoint=tmp_path / "none.pt", out=tmp_path / "o"))
    with pytest.raises(ValueError, match="not a direg3d-synth data set"):
        run(
            ExportConfig(
                checkpoint=small_export["checkpoint"],
                out=tmp_path / "o",
                int8=True,
                calibration=tmp_path,
            )
        )


def test_export_cli_exit_code(tmp_path):
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "direg3d.export.cli", "--checkpoint", str(tmp_path / "x.pt")],
        capture_output=True,
        text=True,
    )
    assert r.returncode != 0 and "no such file" in r.stderr
