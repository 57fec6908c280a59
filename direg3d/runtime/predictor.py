"""The evaluation's ``Predictor`` protocol over an exported model (fp32 or int8), on the
runtime's own :class:`~direg3d.runtime.session.ModelSession` (same session settings, same
contract checks), so evaluation measures what the tracker runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from direg3d.runtime.session import ModelSession


def make_session(path: Path, threads: int = 2) -> ort.InferenceSession:
    """The onnxruntime session of a direg3d model, as the runtime makes and checks it."""
    return ModelSession(path, threads).session


class OnnxPredictor:
    """Runs batches of at most the contract's crops and pairs through the model."""

    def __init__(self, path: Path, threads: int = 2) -> None:
        self.model = ModelSession(path, threads)
        self.meta = self.model.metadata
        self.network = json.loads(self.meta["network"])  # recorded in eval reports
        self.outputs = self.model.output_names

    def __call__(self, crops, meta_raw, pairs, stereo_raw):
        n = crops.shape[0]
        c = self.model.contract
        k = len(c.keypoint_order)
        crop_out = {"keypoints": np.zeros((n, k, 3)), "logvar": np.zeros((n, k))}
        if "keypoints_2d" in self.outputs:
            crop_out["keypoints_2d"] = np.zeros((n, k, 2))
            crop_out["keypoints_2d_spread"] = np.zeros((n, k))
        pk = np.zeros((len(pairs), k, 3))
        plv = np.zeros((len(pairs), k))
        per_call = min(c.max_pairs, c.max_crops // 2)
        if len(pairs):
            # each pair runs with its own two crops (up to max_pairs pairs per call)
            for s in range(0, len(pairs), per_call):
                rows = np.arange(s, min(s + per_call, len(pairs)))
                idx = pairs[rows].reshape(-1)
                local = np.arange(len(idx)).reshape(-1, 2)
                out = self._run(crops[idx], meta_raw[idx], local, stereo_raw[rows])
                pk[rows] = out["pair_keypoints"]
                plv[rows] = out["pair_logvar"]
                for name, value in crop_out.items():
                    value[idx] = out[name]
        else:
            for s in range(0, n, c.max_crops):
                out = self._run(
                    crops[s : s + c.max_crops],
                    meta_raw[s : s + c.max_crops],
                    np.zeros((0, 2), np.int64),
                    np.zeros((0, c.stereo_dim), np.float32),
                )
                for name, value in crop_out.items():
                    value[s : s + c.max_crops] = out[name]
        extras = {k: v for k, v in crop_out.items() if k != "keypoints"}
        extras["pair_logvar"] = plv
        return crop_out["keypoints"], pk, extras

    def _run(self, crops, meta, pairs, stereo) -> dict:
        return self.model.run(
            np.ascontiguousarray(crops, np.uint8),
            np.ascontiguousarray(meta, np.float32),
            np.ascontiguousarray(pairs, np.int64),
            np.ascontiguousarray(stereo, np.float32),
        )
