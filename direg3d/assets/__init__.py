"""Shipped assets: the built-in hand, the default model (torch checkpoint, fp32 ONNX and two int8
ONNX builds), its model card, and rig files. Paths only; nothing is loaded on import."""

from pathlib import Path

ASSETS = Path(__file__).resolve().parent
BUILTIN_HAND = ASSETS / "builtin_hand_v2.npz"
DEFAULT_CHECKPOINT = ASSETS / "direg3d_default.pt"
DEFAULT_FP32 = ASSETS / "direg3d_fp32.onnx"
#: int8 with 7-bit weights (``reduce_range``): safe on every x86 CPU (u8s8 cannot saturate)
DEFAULT_INT8 = ASSETS / "direg3d_int8.onnx"
#: int8 with 8-bit weights, for hosts with VNNI, where it is closer to fp32 than DEFAULT_INT8
DEFAULT_INT8_VNNI = ASSETS / "direg3d_int8_vnni.onnx"
MODEL_CARD = ASSETS / "MODEL_CARD.md"
OOD_RIG = ASSETS / "rig_ood_800x600.json"


def shipped_int8_model(cpu: dict | None = None) -> Path:
    """The shipped int8 build for a host (``cpu`` as ``direg3d.machine.cpu_description()``
    gives it; None: this host): DEFAULT_INT8_VNNI where the host has VNNI and the file is
    shipped, else DEFAULT_INT8 (docs/ARCHITECTURE.md, "int8 and QNN")."""
    from direg3d.machine import has_vnni

    if has_vnni(cpu) and DEFAULT_INT8_VNNI.exists():
        return DEFAULT_INT8_VNNI
    return DEFAULT_INT8


#: the built-in hand detector (``direg3d-train-detector``, exported by ``direg3d-export
#: --detector``): fp32, and int8 with 7-bit weights (safe on every x86 CPU)
DETECTOR_CHECKPOINT = ASSETS / "detector_default.pt"
DETECTOR_FP32 = ASSETS / "detector_fp32.onnx"
DETECTOR_INT8 = ASSETS / "detector_int8.onnx"


def shipped_detector() -> Path:
    """The shipped detector the tracker loads by default (``docs/ARCHITECTURE.md``, "The hand
    detector", says why this build)."""
    return DETECTOR_INT8


#: the hand verifier (``direg3d-train-verifier``, exported by ``direg3d-export --verifier``):
#: the detector's candidates looked at again at full resolution (``detector/verify.py``)
VERIFIER_CHECKPOINT = ASSETS / "verifier_default.pt"
VERIFIER_FP32 = ASSETS / "verifier_fp32.onnx"
VERIFIER_INT8 = ASSETS / "verifier_int8.onnx"


def shipped_verifier() -> Path | None:
    """The shipped verifier the tracker's detector uses by default (None where none ships)."""
    return VERIFIER_INT8 if VERIFIER_INT8.exists() else None


#: the side check's weights (``runtime/side_check.py``, fitted by ``tools/fit_side_check.py``
#: on held-out detector frames for the shipped hand model, detector and verifier)
SIDE_CHECK = ASSETS / "side_check.json"


def shipped_side_check() -> Path | None:
    """The shipped side check weights (None where none ship)."""
    return SIDE_CHECK if SIDE_CHECK.exists() else None
