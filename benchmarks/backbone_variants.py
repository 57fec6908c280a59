"""Benchmark: every registered backbone in the full network: MACs and parameters per crop, ONNX
fp32 latency for 4 crops (onnxruntime, 2 threads), on random weights (latency does not depend
on them). Accuracy exists only for variants that were trained (see the model card).

    python benchmarks/backbone_variants.py [--json benchmarks/results/backbone_variants.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from direg3d.export.cli import latency_ms
from direg3d.export.onnx_export import export_onnx
from direg3d.geometry import MetadataNormalizer
from direg3d.handmodel import HandModel
from direg3d.model import BACKBONES, Direg3dNet, NetworkConfig
from direg3d.model.complexity import count_macs, count_parameters
from direg3d.train.data import Normalizers


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    model = HandModel.default()
    rng = np.random.default_rng(0)
    norm = Normalizers(
        MetadataNormalizer.fit(rng.normal(size=(64, 28))),
        MetadataNormalizer.fit(rng.normal(size=(64, 12))),
    )
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in sorted(BACKBONES):
            torch.manual_seed(0)
            net = Direg3dNet(model, NetworkConfig(backbone=name)).eval()
            crop, meta = torch.rand(1, 1, 128, 128), torch.zeros(1, 28)
            with torch.no_grad():
                feats = net.forward_features(crop, meta)
            row = {
                "backbone_macs_per_crop": count_macs(net.backbone, crop),
                # mono: backbone, metadata branch, fusion, heads (the hand layer not counted)
                "network_macs_per_crop": count_macs(net, crop, meta, call=net.forward_features)
                + count_macs(net, feats, call=net.forward_head),
                "backbone_parameters": count_parameters(net.backbone),
                "network_parameters": count_parameters(net),
            }
            path = export_onnx(net, norm, Path(tmp) / f"{name}.onnx")
            row["fp32_latency_4crops_ms"] = latency_ms(path, a.threads)
            rows[name] = row
            print(name, json.dumps(row))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
