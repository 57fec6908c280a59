from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def fixtures_dir() -> Path:
    return FIXTURES


@pytest.fixture(scope="session")
def small_export(tmp_path_factory):
    """A small random-weight network with data-derived normalisers, exported fp32 + int8.

    Shared by the export and runtime tests (torch and numba needed only to build it).
    """
    torch = pytest.importorskip("torch")
    pytest.importorskip("numba")
    from direg3d.calibration import SynthCalibrationReader
    from direg3d.export.onnx_export import export_onnx
    from direg3d.export.quantize import QuantizationSettings, quantize_int8
    from direg3d.handmodel import HandModel
    from direg3d.model import Direg3dNet, NetworkConfig
    from direg3d.synth.cli import SynthCommand, run
    from direg3d.synth.dataset import SynthDataset
    from direg3d.train.checkpoint import save_checkpoint
    from direg3d.train.data import Normalizers

    root = tmp_path_factory.mktemp("export")
    run(SynthCommand(out=root / "data", frames=30, seed=21, workers=1, frames_per_shard=30))
    data = SynthDataset(root / "data")
    torch.manual_seed(0)
    net = Direg3dNet(  # with the 2D head, as the shipped model has it
        HandModel.default(),
        NetworkConfig(
            backbone="resnet6_w8",
            fused=64,
            latent=16,
            keypoints_2d=True,
            keypoints_param_weight=0.5,
        ),
    ).eval()
    norm = Normalizers.fit(data)
    save_checkpoint(root / "small.pt", net, norm, {"step": 0})
    fp32 = export_onnx(net, norm, root / "small_fp32.onnx")
    fixed = export_onnx(net, norm, root / "small_fixed.onnx", fixed=True)
    int8 = quantize_int8(
        fp32,
        root / "small_int8.onnx",
        SynthCalibrationReader(data, 32),
        QuantizationSettings(calibration_count=32),
    )
    return {
        "root": root,
        "data": data,
        "net": net,
        "norm": norm,
        "fp32": fp32,
        "int8": int8,
        "fixed": fixed,
        "checkpoint": root / "small.pt",
    }


@pytest.fixture(scope="session")
def small_detector(tmp_path_factory):
    """A hand detector trained for a few steps on a tiny set with detector frames, exported
    fp32 + int8 (torch needed only to build it)."""
    pytest.importorskip("torch")
    from direg3d.detector.export import export_detector
    from direg3d.detector.train import DetectorTrainConfig, train
    from direg3d.synth.cli import SynthCommand, run
    from direg3d.synth.dataset import SynthDataset

    root = tmp_path_factory.mktemp("detector")
    run(SynthCommand(root / "data", 16, 31, 1, 8, detector_frames=True))
    run(SynthCommand(root / "empty", 4, 32, 1, 4, detector_frames=True, hands_p=(1.0, 0, 0)))
    cfg = DetectorTrainConfig(
        data=(root / "data", root / "empty"),
        out=root / "run",
        steps=12,
        batch_size=8,
        val_every=6,
        warmup_steps=2,
        val_share=0.2,
        widths=(4, 8, 8, 8, 8),
    )
    summary = train(cfg)
    report = export_detector(
        root / "run" / "detector.pt", root / "onnx", True, root / "data", root / "data"
    )
    return {
        "root": root,
        "data": SynthDataset(root / "data"),
        "summary": summary,
        "report": report,
        "checkpoint": root / "run" / "detector.pt",
        "fp32": root / "onnx" / "detector_fp32.onnx",
        "int8": root / "onnx" / "detector_int8.onnx",
    }


@pytest.fixture
def constant_verifier():
    """A function (folder, hand_logit, left_logit, box=(0, 0, 0)) -> the path of a hand-verifier
    ONNX file whose verdict is that constant for any patch (``contract.VerifierContract``)."""
    torch = pytest.importorskip("torch")
    from direg3d.contract import VERIFIER_FORMAT_VERSION, VerifierContract
    from direg3d.detector.export import export_graph
    from direg3d.detector.verifier_network import HandVerifierNet

    def make(folder: Path, hand_logit: float, left_logit: float, box=(0.0, 0.0, 0.0)) -> Path:
        net = HandVerifierNet((4, 4, 4, 4), "mean").eval()  # one linear layer: a constant is easy
        with torch.no_grad():
            net.head.weight.zero_()
            net.head.bias.copy_(torch.tensor([hand_logit, left_logit, *box]))
        c = VerifierContract()
        meta = {"format_version": VERIFIER_FORMAT_VERSION, "contract": c.to_json()}
        example = torch.zeros(2, 1, c.patch_size, c.patch_size, dtype=torch.uint8)
        return export_graph(net, example, ("patches", "verdict"), folder / "v.onnx", meta)

    return make
