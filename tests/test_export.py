"""ONNX export, metadata, int8 quantization and their agreement (issue 6)."""

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from direg3d.export.onnx_export import INPUTS, example_inputs, read_metadata, torch_reference  # noqa: E402
from direg3d.export.quantize import (  # noqa: E402
    FIRST_STAGE_PREFIX,
    QuantizationSettings,
    node_counts,
)
from direg3d.runtime.predictor import make_session  # noqa: E402


@pytest.mark.parametrize("n, p", [(1, 0), (2, 1), (3, 1), (4, 0), (4, 2)])
def test_onnx_matches_torch_dynamic_n(small_export, n, p):
    sess = make_session(small_export["fp32"])
    ex = example_inputs(n, p, seed=n + p)
    out = sess.run(None, {k: ex[k] for k in INPUTS})
    ref = torch_reference(small_export["net"], small_export["norm"], ex)
    assert out[0].shape == (n, 21, 3) and out[7].shape == (p, 21, 3)
    # 1e-4 of each output's scale: metres for the 3D outputs, crop pixels (~64) for the 2D
    # head's, where fp32 rounding alone differs by 1e-4 between CPUs' kernels
    err = max(
        float(np.abs(a - b).max() / max(1.0, np.abs(b).max()))
        for a, b in zip(out, ref, strict=True)
        if a.size
    )
    assert err <= 1e-4, f"ORT vs torch max abs {err:.3g} of the output's scale"


def test_onnx_keypoints_are_the_checkpoints_reported_blend(small_export):
    """The graph's ``keypoints`` are what the torch predictor of the same checkpoint reports:
    the head / hand-layer blend of its network config (0.5 here), not the head alone."""
    from direg3d.train.checkpoint import TorchPredictor

    ex = example_inputs(4, 2, seed=5)
    out = dict(
        zip(
            [o.name for o in make_session(small_export["fp32"]).get_outputs()],
            make_session(small_export["fp32"]).run(None, {k: ex[k] for k in INPUTS}),
            strict=True,
        )
    )
    kv, pk, extras = TorchPredictor.load(small_export["checkpoint"])(
        ex["crops"], ex["meta"], ex["pairs"], ex["stereo"]
    )
    np.testing.assert_allclose(out["keypoints"], kv, atol=1e-4)
    np.testing.assert_allclose(out["pair_keypoints"], pk, atol=1e-4)
    head = extras["keypoints_head"]
    np.testing.assert_allclose(kv, 0.5 * (head + extras["keypoints_param"]), atol=1e-6)
    assert np.abs(out["keypoints"] - head).max() > 1e-3


@pytest.mark.parametrize("n, p", [(1, 0), (4, 2), (3, 1)])
def test_graph_decodes_crops_and_pairs_in_one_batch_as_the_network_does(small_export, n, p):
    """The graph runs the hand layer once on the crops' and pairs' rows together; every output
    must equal the network's own forward pass (mono and stereo heads decoded apart)."""
    import torch

    from direg3d.contract import OUTPUTS

    net, norm = small_export["net"], small_export["norm"]
    ex = example_inputs(n, p, seed=11)
    got = torch_reference(net, norm, ex)
    with torch.no_grad():
        meta = torch.as_tensor(norm.meta(ex["meta"]), dtype=torch.float32)
        stereo = torch.as_tensor(norm.stereo(ex["stereo"]), dtype=torch.float32)
        crops = torch.as_tensor(ex["crops"]).float() / 255.0
        mono, pair = net(crops, meta, torch.as_tensor(ex["pairs"]), stereo)
    source = {"keypoints": "keypoints_reported"}
    for i, key in enumerate(OUTPUTS):
        want = mono[source.get(key, key)].numpy()
        np.testing.assert_allclose(got[i], want, atol=2e-5, err_msg=key)
        if p:
            want = pair[source.get(key, key)].numpy()
            np.testing.assert_allclose(got[len(OUTPUTS) + i], want, atol=2e-5, err_msg=key)
        else:
            assert got[len(OUTPUTS) + i].shape[0] == 0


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
    from direg3d.contract import FORMAT_VERSION, ModelContract

    meta = read_metadata(small_export["int8"])
    assert meta["format_version"] == FORMAT_VERSION
    contract = ModelContract.from_json(meta["contract"])
    assert contract.keypoint_order[0] == "wrist" and len(contract.keypoint_order) == 21
    assert contract.hand_template_id == "direg3d-builtin-hand-v2"
    assert contract.mean_hand_size_m == pytest.approx(small_export["net"].mean_hand_size_m)
    assert (contract.crop_size, contract.metadata_dim, contract.stereo_dim) == (128, 28, 12)
    assert (contract.max_crops, contract.max_pairs) == (4, 2) and contract.keypoints_2d
    norm = json.loads(meta["normalization"])
    np.testing.assert_allclose(norm["meta"]["minimum"], small_export["norm"].meta.minimum)
    q = json.loads(meta["quantization"])
    assert q["format"] == "QDQ" and q["activations"] == "uint8" and q["reduce_range"] is True
    assert json.loads(read_metadata(small_export["fp32"])["quantization"]) is None


def test_session_checks_the_contract_and_names_what_differs(small_export, tmp_path):
    import onnx

    from direg3d.runtime.session import ModelSession

    session = ModelSession(small_export["fp32"])
    assert session.contract.max_crops == 4
    model = onnx.load(small_export["fp32"])
    cases = {
        "crop_size": lambda c: {**c, "crop_size": 96},
        "keypoints_2d": lambda c: {**c, "keypoints_2d": False},  # outputs then differ
    }
    for name, change in cases.items():
        m = onnx.ModelProto()
        m.CopyFrom(model)
        for prop in m.metadata_props:
            if prop.key == "contract":
                prop.value = json.dumps(change(json.loads(prop.value)))
        path = tmp_path / f"{name}.onnx"
        onnx.save(m, path)
        with pytest.raises(ValueError, match="crop_size|outputs"):
            ModelSession(path)
    m = onnx.ModelProto()
    m.CopyFrom(model)
    m.graph.output[0].name = "points"  # renamed outputs: refused at load, not in track()
    onnx.save(m, tmp_path / "renamed.onnx")
    with pytest.raises(ValueError):
        ModelSession(tmp_path / "renamed.onnx")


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
    assert counts["float_compute_int8_weights"] >= 8  # the heads and the shape blend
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


def test_vnni_variant_is_the_same_split_with_8_bit_weights(tmp_path, small_export):
    """--vnni-variant writes a second int8 file that differs from the default one only in
    reduce_range, and reports its size, latency and MKPE next to the default build's."""
    from direg3d.export.cli import ExportConfig, run

    cfg = ExportConfig(
        checkpoint=small_export["checkpoint"],
        out=tmp_path / "o",
        int8=True,
        vnni_variant=True,
        calibration=small_export["root"] / "data",
        calibration_count=32,
        test_data=small_export["root"] / "data",
        test_crops=16,
    )
    report = run(cfg)
    assert report["files"]["int8_vnni"] == "direg3d_int8_vnni.onnx"
    default = json.loads(read_metadata(tmp_path / "o" / "direg3d_int8.onnx")["quantization"])
    vnni = json.loads(read_metadata(tmp_path / "o" / "direg3d_int8_vnni.onnx")["quantization"])
    assert default["reduce_range"] is True and vnni["reduce_range"] is False
    assert {k: v for k, v in vnni.items() if k != "reduce_range"} == {
        k: v for k, v in default.items() if k != "reduce_range"
    }
    assert report["quantization_int8_vnni"] == vnni
    assert set(report["mkpe_int8_vnni_minus_fp32_mm"]) == {"mono", "stereo"}
    assert report["latency_4crops_ms"]["int8_vnni"]["p50"] > 0
    assert report["machine"]["cores"] >= 1
    both = ExportConfig(**{**cfg.__dict__, "reduce_range": False})
    with pytest.raises(ValueError, match="vnni_variant: .*got both"):
        run(both)


def test_int8_without_calibration_renders_a_seeded_set(tmp_path, small_export, monkeypatch):
    """``direg3d-export --int8`` as written on the card: no --calibration, so it renders a
    seeded synthetic set and says so (the shipped model's int8 size is checked in
    test_assets.py: this tiny one is mostly graph constants)."""
    from direg3d.export import cli

    monkeypatch.setattr(cli, "CALIBRATION_FRAMES", 40)  # the test's budget, not the default's
    report = cli.run(
        cli.ExportConfig(
            checkpoint=small_export["checkpoint"],
            out=tmp_path / "o",
            int8=True,
            calibration_count=16,
        )
    )
    assert report["calibration_rendered"]["seed"] == cli.CALIBRATION_SEED
    assert (tmp_path / "o" / "calibration_data" / "card.json").is_file()
    assert report["files"]["int8"] == "direg3d_int8.onnx"
    assert report["size_bytes"]["int8"] < report["size_bytes"]["fp32"]


def test_export_cli_exit_code(tmp_path):
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "direg3d.export.cli", "--checkpoint", str(tmp_path / "x.pt")],
        capture_output=True,
        text=True,
    )
    assert r.returncode != 0 and "no such file" in r.stderr


def test_int8_weights_only_matches_rounded_weights(rng):
    """Weight-only int8 (fp32 arithmetic): Gemm (transB), MatMul and Conv give the product with
    the dequantized weights (in fp32: no int8 activations sneak in through an onnxruntime
    fusion), and stay within the rounding bound of fp32."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from direg3d.export.quantize import int8_weights_only

    w_gemm = rng.normal(size=(48, 64)).astype(np.float32)
    w_mm = (rng.normal(size=(48, 40)) * np.linspace(0.01, 3, 40)).astype(np.float32)
    w_conv = rng.normal(size=(16, 4, 3, 3)).astype(np.float32)
    small = rng.normal(size=(4, 4)).astype(np.float32)  # below the size threshold: untouched
    graph = helper.make_graph(
        [
            helper.make_node("Gemm", ["x", "w_gemm"], ["h"], transB=1),
            helper.make_node("MatMul", ["h", "w_mm"], ["y"]),
            helper.make_node("Conv", ["img", "w_conv"], ["c"], pads=[1, 1, 1, 1]),
            helper.make_node("MatMul", ["s", "small"], ["z"]),
        ],
        "g",
        [
            helper.make_tensor_value_info("x", TensorProto.FLOAT, [3, 64]),
            helper.make_tensor_value_info("img", TensorProto.FLOAT, [2, 4, 8, 8]),
            helper.make_tensor_value_info("s", TensorProto.FLOAT, [2, 4]),
        ],
        [
            helper.make_tensor_value_info("h", TensorProto.FLOAT, [3, 48]),
            helper.make_tensor_value_info("y", TensorProto.FLOAT, [3, 40]),
            helper.make_tensor_value_info("c", TensorProto.FLOAT, [2, 16, 8, 8]),
            helper.make_tensor_value_info("z", TensorProto.FLOAT, [2, 4]),
        ],
        [
            numpy_helper.from_array(w_gemm, "w_gemm"),
            numpy_helper.from_array(w_mm, "w_mm"),
            numpy_helper.from_array(w_conv, "w_conv"),
            numpy_helper.from_array(small, "small"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    fp32 = model.SerializeToString()
    assert int8_weights_only(model, min_elements=64) == 3
    onnx.checker.check_model(model, full_check=True)
    assert len(model.SerializeToString()) < 0.4 * len(fp32)
    feed = {
        "x": rng.normal(size=(3, 64)).astype(np.float32),
        "img": rng.normal(size=(2, 4, 8, 8)).astype(np.float32),
        "s": rng.normal(size=(2, 4)).astype(np.float32),
    }
    import onnxruntime as ort

    def session(blob: bytes) -> ort.InferenceSession:
        return ort.InferenceSession(blob, providers=["CPUExecutionProvider"])

    ref = session(fp32).run(None, feed)
    got = session(model.SerializeToString()).run(None, feed)
    np.testing.assert_array_equal(got[3], ref[3])
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    dq = {
        k: inits[f"{k}_w8"].astype(np.float32) * inits[f"{k}_w8_scale"].reshape(shape)
        for k, shape in (("w_gemm", (-1, 1)), ("w_mm", (1, -1)))
    }
    np.testing.assert_allclose(got[0], feed["x"] @ dq["w_gemm"].T, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[1], got[0] @ dq["w_mm"], rtol=1e-4, atol=1e-4)
    # per output channel: |w - dq(w)| <= max|w_channel| / 254
    assert np.all(np.abs(w_mm - dq["w_mm"]) <= np.abs(w_mm).max(0) / 254 + 1e-7)
    for a, b in zip(got[:3], ref[:3], strict=True):
        rel = np.linalg.norm(a - b) / np.linalg.norm(b)
        assert rel < 0.01, rel


def test_default_split_keeps_stereo_branch_and_first_stage_float():
    """The shipped split: mono backbone stages 2-4 and mono FC layers int8; the stereo branch's
    FC layers, the first stage, stem and heads float (the CLI flags bring each back)."""
    s = QuantizationSettings()
    quantized = ["/backbone/stages/stages.1/conv1/Conv", "/meta/0/Gemm", "/fusion/0/Gemm"]
    float_ = [
        "/stereo_fusion/0/Gemm",
        "/stereo_meta/0/Gemm",
        "/backbone/stages/stages.0/conv1/Conv",
        "/backbone/stem/0/Conv",
        "/heads/rot/Gemm",
    ]
    assert all(s.selected(n) for n in quantized)
    assert not any(s.selected(n) for n in float_)
    old = QuantizationSettings(fp32_prefixes=(FIRST_STAGE_PREFIX,))  # --int8-stereo-fusion
    assert old.selected("/stereo_fusion/0/Gemm") and old.selected("/stereo_meta/0/Gemm")
    assert not old.selected("/backbone/stages/stages.0/conv1/Conv")


def test_2d_head_float_by_default_and_its_convolutions_int8_on_request():
    from direg3d.export.quantize import KEYPOINTS_2D_PREFIXES, QUANTIZED_PREFIXES

    convs = ["/keypoints_2d/lateral.0/Conv", "/keypoints_2d/smooth/smooth.0/Conv"]
    convs.append("/keypoints_2d/fine/fine.1/Conv")
    assert not any(QuantizationSettings().selected(n) for n in convs)
    s = QuantizationSettings(prefixes=QUANTIZED_PREFIXES + KEYPOINTS_2D_PREFIXES)  # --int8-2d-head
    assert all(s.selected(n) for n in convs)
    # the logits and the softmax / soft-argmax stay fp32 either way
    assert not s.selected("/keypoints_2d/logits/Conv") and not s.selected("/keypoints_2d/Softmax")


def test_settings_file_sets_the_quantization_knobs(tmp_path):
    from direg3d.calibration.readers import CalibrationMethod
    from direg3d.export.cli import config_from_args

    path = tmp_path / "q.json"
    path.write_text(json.dumps({"method": "percentile", "reduce_range": False, "threads": 1}))
    cfg = config_from_args(["--settings", str(path), "--int8", "--threads", "2"])
    assert cfg.method is CalibrationMethod("percentile") and not cfg.reduce_range
    assert cfg.int8 and cfg.threads == 2  # a flag overrides the file
    path.write_text(json.dumps({"int8_typo": True}))
    with pytest.raises(SystemExit, match="int8_typo"):
        config_from_args(["--settings", str(path)])
