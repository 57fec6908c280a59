"""Shipped assets: the built-in hand, the default model (torch checkpoint, fp32 and int8 ONNX),
its model card, and rig files. Paths only; nothing is loaded on import."""

from pathlib import Path

ASSETS = Path(__file__).resolve().parent
BUILTIN_HAND = ASSETS / "builtin_hand_v1.npz"
DEFAULT_CHECKPOINT = ASSETS / "direg3d_default.pt"
DEFAULT_FP32 = ASSETS / "direg3d_fp32.onnx"
DEFAULT_INT8 = ASSETS / "direg3d_int8.onnx"
MODEL_CARD = ASSETS / "MODEL_CARD.md"
OOD_RIG = ASSETS / "rig_ood_800x600.json"
