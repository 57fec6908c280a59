"""A lean onnxruntime wrapper for the exported model: names, shapes and metadata cached at load.

The session is injectable (tests pass their own); everything the runtime needs comes from the
model's own metadata_props, never guessed from shapes or node names: the model's contract
(``direg3d.contract``), checked against the graph's inputs and outputs at load.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from direg3d.contract import FORMAT_VERSION, ModelContract
from direg3d.handmodel.builtin import RETIRED_TEMPLATES


def session_options(threads: int) -> ort.SessionOptions:
    """Chosen by measurement (``docs/experiments.md``): intra-op threads = cores, one inter-op
    thread (the graph is a chain), all graph optimisations, sequential execution. The intra-op
    threads spin while a run lasts (a graph of ~300 small nodes otherwise pays a thread wake-up
    per parallel node) and stop the moment it ends (``session.force_spinning_stop``), so they
    never burn the cores the app, the other session or the next frame's NumPy work need."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1")
    opts.add_session_config_entry("session.force_spinning_stop", "1")
    return opts


def open_session(path: Path, threads: int, source: str) -> ort.InferenceSession:
    """An onnxruntime session of the file ``path`` with :func:`session_options`; a missing or
    unloadable file raises ``ValueError`` naming ``source``."""
    if not Path(path).is_file():
        raise ValueError(f"{source}: no such file")
    try:
        return ort.InferenceSession(
            str(path), session_options(threads), providers=["CPUExecutionProvider"]
        )
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ValueError(f"{source}: onnxruntime cannot load it ({exc})") from None


def timed_runs(session, feed: dict, repeats: int, warmup: int = 20) -> np.ndarray:
    """Milliseconds of ``repeats`` ``session.run(None, feed)`` calls after ``warmup`` untimed
    ones (the export reports' latency)."""
    for _ in range(warmup):
        session.run(None, feed)
    out = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        session.run(None, feed)
        out[i] = (time.perf_counter() - t0) * 1e3
    return out


class ModelSession:
    """Runs batches of up to ``contract.max_crops`` crops and ``contract.max_pairs`` stereo
    pairs in one ``session.run``; the evaluation runs through it too, with the same settings."""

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
        source = f"model_path {self.path}"
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{source}: not a direg3d model of this version (format_version "
                f"{meta.get('format_version')!r}, expected {FORMAT_VERSION!r}): re-export it"
            )
        self.metadata = meta
        self.contract = ModelContract.from_json(meta.get("contract", ""), source)
        self.template_id = self.contract.hand_template_id
        if self.template_id in RETIRED_TEMPLATES:
            raise ValueError(
                f"{source}: made on hand template {self.template_id!r}, which is retired: "
                f"{RETIRED_TEMPLATES[self.template_id]}; export a model trained on the current hand"
            )
        self.contract.check(source)
        self.contract.check_session(session, source)
        self.fixed = self.contract.fixed
        self.quantization = json.loads(meta.get("quantization", "null"))
        self.input_names = [i.name for i in session.get_inputs()]
        self.output_names = [o.name for o in session.get_outputs()]
        c = self.contract
        self._crop_valid = np.zeros(c.max_crops, np.float32)
        self._pair_valid = np.zeros(c.max_pairs, np.float32)
        # the fixed variant's pair slots: crops (0, 1), (2, 3), ...
        self._pairs_fixed = np.arange(2 * c.max_pairs, dtype=np.int64).reshape(-1, 2) % c.max_crops
        self._stereo_fixed = np.zeros((c.max_pairs, c.stereo_dim), np.float32)
        self._pad = np.zeros((c.max_crops, 1, c.crop_size, c.crop_size), np.uint8)

    def run(
        self, crops: np.ndarray, meta: np.ndarray, pairs: np.ndarray, stereo: np.ndarray
    ) -> dict[str, np.ndarray]:
        """crops (N, 1, S, S) uint8, meta (N, 28) float32 raw, pairs (P, 2) int64, stereo
        (P, 12) float32 raw -> outputs by name (pair outputs have P rows); S, N <= max_crops and
        P <= max_pairs as the contract says."""
        n, p = crops.shape[0], pairs.shape[0]
        c = self.contract
        if not 1 <= n <= c.max_crops or p > c.max_pairs:
            raise ValueError(
                f"crops, pairs: expected 1..{c.max_crops} crops and 0..{c.max_pairs} pairs, got "
                f"{n} and {p}"
            )
        if self.fixed:
            m = c.max_crops
            self._crop_valid[:] = 0
            self._crop_valid[:n] = 1
            self._pair_valid[:] = 0
            self._pair_valid[:p] = 1
            self._pairs_fixed[:p] = pairs
            self._stereo_fixed[:p] = stereo
            feed = {
                "crops": crops if n == m else np.concatenate([crops, self._pad[: m - n]]),
                "meta": meta if n == m else np.concatenate([meta, np.repeat(meta[:1], m - n, 0)]),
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
        c = self.contract
        crops = self._pad
        meta = np.zeros((c.max_crops, c.metadata_dim), np.float32)
        pairs = self._pairs_fixed.copy()
        stereo = np.zeros((c.max_pairs, c.stereo_dim), np.float32)
        for _ in range(runs):
            self.run(crops, meta, pairs, stereo)
