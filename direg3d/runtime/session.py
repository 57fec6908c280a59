"""A lean onnxruntime wrapper for the exported model: names, shapes and metadata cached at load.

The session is injectable (tests pass their own); everything the runtime needs comes from the
model's own metadata_props, never guessed from shapes or node names.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from direg3d.handmodel.builtin import RETIRED_TEMPLATES

FORMAT_VERSION = "direg3d-onnx-1"


def session_options(threads: int) -> ort.SessionOptions:
    """Chosen by measurement (benchmarks/results): intra-op threads = cores, one inter-op
    thread (the graph is a chain), all graph optimisations, sequential execution, no spinning
    between frames (it only burns the core the app needs)."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return opts


class ModelSession:
    """Runs batches of <= 4 crops and <= 2 stereo pairs in one ``session.run``."""

    def __init__(
        self, path: str | Path, threads: int = 2, session: ort.InferenceSession | None = None
    ) -> None:
        self.path = Path(path)
        if session is None:
            if not self.path.is_file():
                raise ValueError(f"model_path: no such file {self.path}")
            try:
                session = ort.InferenceSession(
                    str(self.path), session_options(threads), providers=["CPUExecutionProvider"]
                )
            except Exception as exc:  # onnxruntime raises its own exception types
                raise ValueError(
                    f"model_path {self.path}: onnxruntime cannot load it ({exc})"
                ) from None
        self.session = session
        meta = session.get_modelmeta().custom_metadata_map
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"model_path {self.path}: not a direg3d model (format_version "
                f"{meta.get('format_version')!r}, expected {FORMAT_VERSION!r})"
            )
        self.metadata = meta
        self.fixed = meta.get("variant") == "fixed"
        self.template_id = meta.get("hand_template_id", "")
        if self.template_id in RETIRED_TEMPLATES:
            raise ValueError(
                f"model_path {self.path}: made on hand template {self.template_id!r}, which is "
                f"retired: {RETIRED_TEMPLATES[self.template_id]}; export a model trained on "
                "the current hand"
            )
        self.quantization = json.loads(meta.get("quantization", "null"))
        self.input_names = [i.name for i in session.get_inputs()]
        self.output_names = [o.name for o in session.get_outputs()]
        self._crop_valid = np.zeros(4, np.float32)
        self._pair_valid = np.zeros(2, np.float32)
        self._pairs_fixed = np.array([[0, 1], [2, 3]], np.int64)
        self._stereo_fixed = np.zeros((2, 12), np.float32)

    def run(
        self, crops: np.ndarray, meta: np.ndarray, pairs: np.ndarray, stereo: np.ndarray
    ) -> dict[str, np.ndarray]:
        """crops (N, 1, 128, 128) uint8, meta (N, 28) float32 raw, pairs (P, 2) int64, stereo
        (P, 12) float32 raw -> outputs by name (pair outputs have P rows)."""
        n, p = crops.shape[0], pairs.shape[0]
        if self.fixed:
            self._crop_valid[:] = 0
            self._crop_valid[:n] = 1
            self._pair_valid[:] = 0
            self._pair_valid[:p] = 1
            self._pairs_fixed[:p] = pairs
            self._stereo_fixed[:p] = stereo
            feed = {
                "crops": crops
                if n == 4
                else np.concatenate([crops, np.zeros((4 - n, 1, 128, 128), np.uint8)]),
                "meta": meta if n == 4 else np.concatenate([meta, np.repeat(meta[:1], 4 - n, 0)]),
                "pairs": self._pairs_fixed,
                "stereo": self._stereo_fixed,
                "crop_valid": self._crop_valid,
                "pair_valid": self._pair_valid,
            }
            out = dict(zip(self.output_names, self.session.run(None, feed), strict=True))
            return {k: (v[:p] if k.startswith("pair_") else v[:n]) for k, v in out.items()}
        feed = {"crops": crops, "meta": meta, "pairs": pairs, "stereo": stereo}
        return dict(zip(self.output_names, self.session.run(None, feed), strict=True))

    def warm_up(self, runs: int = 10) -> None:
        crops = np.zeros((4, 1, 128, 128), np.uint8)
        meta = np.zeros((4, 28), np.float32)
        pairs = np.array([[0, 1], [2, 3]], np.int64)
        stereo = np.zeros((2, 12), np.float32)
        for _ in range(runs):
            self.run(crops, meta, pairs, stereo)
