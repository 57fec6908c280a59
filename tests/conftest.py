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
