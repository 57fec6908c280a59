"""Paired A/B latency of two ONNX models: ``session.run`` alternated call by call.

    python benchmarks/graph_ab.py --a OLD.onnx --b NEW.onnx --runs 2000 --json OUT.json

On a shared machine the load drifts within seconds, so two models benched one after the other
(``direg3d-bench --model A --model B``) can differ by more than what is measured. Here each
iteration runs both on the same 4-crop / 2-pair input, in alternating order, and the report
gives each model's percentiles and the median of the per-iteration ratio B / A (below 1: B is
faster); ``--a`` and ``--b`` the same file is the control (its ratio's distance from 1 is the
noise).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from direg3d.export.onnx_export import INPUTS, example_inputs
from direg3d.machine import cpu_description
from direg3d.reports import report_or_exit
from direg3d.runtime.predictor import make_session


@dataclass(frozen=True)
class GraphAbConfig:
    a: Path
    b: Path
    runs: int = 2000
    threads: int = 2
    json: Path | None = None


def measure(cfg: GraphAbConfig) -> dict:
    if cfg.runs < 10:
        raise ValueError(f"runs: expected >= 10, got {cfg.runs}")
    for name in ("a", "b"):
        if not Path(getattr(cfg, name)).is_file():
            raise ValueError(f"{name}: no such file {getattr(cfg, name)}")
    sessions = [make_session(Path(p), cfg.threads) for p in (cfg.a, cfg.b)]
    ex = example_inputs(4, 2, seed=1)
    feed = {k: ex[k] for k in INPUTS}
    for s in sessions:  # warm-up: first runs allocate
        for _ in range(50):
            s.run(None, feed)
    times = np.zeros((cfg.runs, 2))
    for i in tqdm(range(cfg.runs), desc="A/B runs"):
        for j in (0, 1) if i % 2 == 0 else (1, 0):
            t0 = time.perf_counter()
            sessions[j].run(None, feed)
            times[i, j] = time.perf_counter() - t0
    ms = times * 1e3

    def pct(x: np.ndarray) -> dict:
        return {f"p{q}": float(np.percentile(x, q)) for q in (50, 90, 99)}

    return {
        "a": str(cfg.a),
        "b": str(cfg.b),
        "runs": cfg.runs,
        "threads": cfg.threads,
        "a_ms": pct(ms[:, 0]),
        "b_ms": pct(ms[:, 1]),
        "median_ratio_b_over_a": float(np.median(ms[:, 1] / ms[:, 0])),
        "machine": cpu_description(),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--a", type=Path, required=True)
    p.add_argument("--b", type=Path, required=True)
    p.add_argument("--runs", type=int, default=GraphAbConfig.runs)
    p.add_argument("--threads", type=int, default=GraphAbConfig.threads)
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    cfg = GraphAbConfig(a.a, a.b, a.runs, a.threads, a.json)
    report_or_exit("graph_ab", lambda: measure(cfg), cfg.json)


if __name__ == "__main__":
    main()
