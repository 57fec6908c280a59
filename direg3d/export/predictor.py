"""The eval ``Predictor`` protocol over an exported ONNX model (fp32 or int8)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from direg3d.export.onnx_export import read_metadata


def make_session(path: Path, threads: int = 2) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


class OnnxPredictor:
    """Runs batches of at most 4 crops / 2 pairs (the model's limits) through onnxruntime."""

    def __init__(self, path: Path, threads: int = 2) -> None:
        self.meta = read_metadata(path)
        self.network = json.loads(self.meta["network"])  # recorded in eval reports
        self.session = make_session(path, threads)
        self.outputs = [o.name for o in self.session.get_outputs()]

    def __call__(self, crops, meta_raw, pairs, stereo_raw):
        n = crops.shape[0]
        crop_out = {"keypoints": np.zeros((n, 21, 3)), "logvar": np.zeros((n, 21))}
        if "keypoints_2d" in self.outputs:
            crop_out["keypoints_2d"] = np.zeros((n, 21, 2))
            crop_out["keypoints_2d_spread"] = np.zeros((n, 21))
        pk = np.zeros((len(pairs), 21, 3))
        plv = np.zeros((len(pairs), 21))
        if len(pairs):
            # each pair runs with its own two crops (up to two pairs per call)
            for s in range(0, len(pairs), 2):
                rows = np.arange(s, min(s + 2, len(pairs)))
                idx = pairs[rows].reshape(-1)
                local = np.arange(len(idx)).reshape(-1, 2)
                out = self._run(crops[idx], meta_raw[idx], local, stereo_raw[rows])
                pk[rows] = out["pair_keypoints"]
                plv[rows] = out["pair_logvar"]
                for name, value in crop_out.items():
                    value[idx] = out[name]
        else:
            for s in range(0, n, 4):
                out = self._run(
                    crops[s : s + 4],
                    meta_raw[s : s + 4],
                    np.zeros((0, 2), np.int64),
                    np.zeros((0, 12), np.float32),
                )
                for name, value in crop_out.items():
                    value[s : s + 4] = out[name]
        extras = {k: v for k, v in crop_out.items() if k != "keypoints"}
        extras["pair_logvar"] = plv
        return crop_out["keypoints"], pk, extras

    def _run(self, crops, meta, pairs, stereo) -> dict:
        feed = {
            "crops": np.ascontiguousarray(crops, np.uint8),
            "meta": np.ascontiguousarray(meta, np.float32),
            "pairs": np.ascontiguousarray(pairs, np.int64),
            "stereo": np.ascontiguousarray(stereo, np.float32),
        }
        return dict(zip(self.outputs, self.session.run(None, feed), strict=True))
