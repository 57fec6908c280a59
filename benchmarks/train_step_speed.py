"""Benchmark: a whole ``direg3d-train`` step in fp32 against bf16 autocast, on this machine.

    python benchmarks/train_step_speed.py --data DATA --model CKPT [--recipe R] [--blocks 6]
        [--block-steps 10] [--json OUT.json]

Issue 23 asks for the speed-up of a whole training step (data, augmentation, forward, losses,
backward, update: ``direg3d.train.loop.train_step``), not of the backbone alone. The two
precisions run in alternating blocks of ``block-steps`` steps on the same stream of batches
(the load of a shared machine drifts within seconds; alternating puts both under the same drift),
each block's first step untimed (the switch re-packs oneDNN's weights). The report gives each
precision's median and mean step time, the median per-block ratio fp32 / bf16, and whether the
CPU computes bf16 natively (``direg3d.machine.has_bf16``): without it autocast emulates bf16 and
the training command keeps fp32 (``--bf16 auto``).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from direg3d.machine import cpu_description, has_bf16
from direg3d.reports import report_or_exit
from direg3d.train.data import Batcher
from direg3d.train.loop import (
    TrainConfig,
    build_network,
    load_recipe,
    make_optimizer,
    open_data,
    split_validation,
    train_step,
)


@dataclass(frozen=True)
class TrainStepSpeedConfig:
    data: Path
    model: Path
    recipe: Path | None = None
    blocks: int = 6  # blocks per precision
    block_steps: int = 10
    threads: int = 0  # 0: torch's default
    json: Path | None = None


def measure(cfg: TrainStepSpeedConfig) -> dict:
    if cfg.blocks < 1 or cfg.block_steps < 2:
        raise ValueError(
            f"blocks, block_steps: expected >= 1 and >= 2, got {cfg.blocks}, {cfg.block_steps}"
        )
    for name in ("data", "model"):
        if not Path(getattr(cfg, name)).exists():
            raise ValueError(f"{name}: no such path {getattr(cfg, name)}")
    base = load_recipe(cfg.recipe) if cfg.recipe is not None else {}
    tc = dataclasses.replace(TrainConfig(**base), data=cfg.data, init=cfg.model)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device("cpu")
    data = open_data(tc)
    train_idx, _ = split_validation(data, tc.val_fraction, tc.seed)
    net, norm, _, _, _ = build_network(tc, data)
    net.train()
    if tc.channels_last:  # as the training loop lays the network out
        net.to(memory_format=torch.channels_last)
    opt = make_optimizer(net, dataclasses.replace(tc, lr=1e-6))  # the weights barely move
    batches = Batcher(data, norm, tc.seed, train_idx).stream(tc.batch, tc.pairs)
    gen = torch.Generator().manual_seed(tc.seed)
    times: dict[str, list[float]] = {"fp32": [], "bf16": []}
    ratios, fp32_block = [], []
    order = [p for _ in range(cfg.blocks) for p in ("fp32", "bf16")]
    for bf16 in (False, True):  # first-step allocations
        train_step(net, net, opt, next(batches), tc, gen, device, bf16)
    try:
        for block in tqdm(order, desc="train-step blocks"):
            bf16 = block == "bf16"
            block_times = []
            for i in range(cfg.block_steps):
                b = next(batches)
                t0 = time.perf_counter()
                train_step(net, net, opt, b, tc, gen, device, bf16)
                if i:
                    block_times.append(time.perf_counter() - t0)
            times[block].extend(block_times)
            if bf16:  # each bf16 block against the fp32 block just before it
                ratios.append(np.median(fp32_block) / np.median(block_times))
            else:
                fp32_block = block_times
    finally:
        batches.close()

    def stats(x: list[float]) -> dict:
        return {"median_s": float(np.median(x)), "mean_s": float(np.mean(x)), "steps": len(x)}

    return {
        "benchmark": "train_step_speed",
        "model": str(cfg.model),
        "data": str(cfg.data),
        "batch": tc.batch,
        "pairs": tc.pairs,
        "decoder_rows": tc.decoder_rows,
        "threads": torch.get_num_threads(),
        "bf16_native": has_bf16(),
        "fp32": stats(times["fp32"]),
        "bf16": stats(times["bf16"]),
        "speedup_median_block": float(np.median(ratios)),
        "speedup_blocks": [round(float(r), 3) for r in ratios],
        "machine": cpu_description(),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--model", type=Path, required=True, help="checkpoint the steps start from")
    p.add_argument("--recipe", type=Path, default=None, help="direg3d-train recipe (batch etc.)")
    p.add_argument("--blocks", type=int, default=6)
    p.add_argument("--block-steps", type=int, default=10)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    cfg = TrainStepSpeedConfig(**vars(p.parse_args(argv)))
    report_or_exit("train_step_speed", lambda: measure(cfg), cfg.json)


if __name__ == "__main__":
    main()
