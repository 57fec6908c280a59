"""What the detector's and the verifier's training commands share (``direg3d-train-detector``,
``direg3d-train-verifier``): the checks of their run options, the warm-up + cosine schedule
(over steps or over wall time), checkpoints read with ``weights_only=True``, the command line
of a run (``run_parser``) and what the command does with it (``run_main``)."""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from direg3d.configfile import from_namespace

#: the run options both configs have (name -> what the check expects)
_WHOLE = ("steps", "batch_size", "val_every")


def check_run_options(cfg) -> None:
    """Refuse bad run options of a training config (``data``, ``steps``, ``batch_size``,
    ``val_every``, ``val_share``, ``bf16``, ``init``, ``max_minutes``), naming the option."""
    if not cfg.data:
        raise ValueError("data: expected at least one direg3d-synth data set, got none")
    for d in cfg.data:
        if not Path(d).is_dir():
            raise ValueError(f"data: no such folder {d}")
    for name in _WHOLE:
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected a whole number >= 1, got {v!r}")
    if not 0 < cfg.val_share < 0.5:
        raise ValueError(f"val_share: expected in (0, 0.5), got {cfg.val_share!r}")
    if cfg.bf16 not in ("auto", "on", "off"):
        raise ValueError(f"bf16: expected auto, on or off, got {cfg.bf16!r}")
    if cfg.init is not None and not Path(cfg.init).is_file():
        raise ValueError(f"init: no such file {cfg.init}")
    if not (isinstance(cfg.max_minutes, (int, float)) and cfg.max_minutes >= 0):
        raise ValueError(f"max_minutes: expected >= 0, got {cfg.max_minutes!r}")


def check_widths(widths, count: int) -> None:
    if len(widths) != count or any(
        isinstance(x, bool) or not isinstance(x, int) or x < 1 for x in widths
    ):
        raise ValueError(f"widths: expected {count} whole channel counts >= 1, got {widths!r}")


def schedule_done(cfg, step: int, elapsed_s: float) -> float:
    """How far the cosine schedule has run (0-1): over ``steps``, or with ``max_minutes`` over
    that wall time."""
    if cfg.max_minutes > 0:
        return elapsed_s / (60.0 * cfg.max_minutes)
    return step / cfg.steps


def learning_rate(cfg, step: int, elapsed_s: float) -> tuple[float, bool]:
    """The step's rate (linear warm-up over ``warmup_steps``, then the cosine of
    :func:`schedule_done`) and whether it is the run's last step."""
    done = schedule_done(cfg, step, elapsed_s)
    lr = cfg.lr * min(1.0, step / cfg.warmup_steps)
    lr *= 0.5 * (1 + math.cos(math.pi * min(done, 1.0)))
    return lr, step == cfg.steps or done >= 1.0


def jsonable(cfg) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()} | {
        "data": [str(p) for p in cfg.data]
    }


def save_network(path: Path, kind: str, format_version: str, net, extra: dict) -> None:
    """A checkpoint of ``net`` (its ``arch()``: what builds it again, and its weights) with
    ``extra`` as JSON."""
    state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    torch.save({"kind": kind, "format_version": format_version, **net.arch(),
                "state_dict": state, "extra": json.dumps(extra)}, path)  # fmt: skip


def read_checkpoint(path: Path, kind: str, what: str) -> dict:
    """A checkpoint of ``kind`` read with ``weights_only=True`` (no code runs); a foreign or
    broken file raises ``ValueError`` naming ``what``."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a foreign file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ValueError(f"{what} {path}: cannot read it ({type(exc).__name__}: {first})") from None
    if not isinstance(ck, dict) or ck.get("kind") != kind:
        raise ValueError(f"{what} {path}: not a direg3d {what.split()[0]} checkpoint")
    return ck


def run_parser(prog: str, doc: str, config, what: str) -> argparse.ArgumentParser:
    """The command line of a training command with the flags a run of either command has
    (``config``: its config dataclass, whose defaults the flags take; ``what``: the network)."""
    d = config.__dataclass_fields__
    p = argparse.ArgumentParser(prog=prog, description=doc.splitlines()[0])
    p.add_argument("--data", type=Path, action="append", required=True, help="repeatable")
    p.add_argument("--out", type=Path, default=d["out"].default)
    p.add_argument("--steps", type=int, default=d["steps"].default)
    p.add_argument("--batch-size", type=int, default=d["batch_size"].default)
    p.add_argument("--lr", type=float, default=d["lr"].default)
    p.add_argument("--val-every", type=int, default=d["val_every"].default)
    p.add_argument("--val-share", type=float, default=d["val_share"].default)
    p.add_argument("--seed", type=int, default=d["seed"].default)
    p.add_argument("--bf16", default=d["bf16"].default, choices=("auto", "on", "off"))
    p.add_argument("--threads", type=int, default=d["threads"].default)
    p.add_argument("--init", type=Path, default=None, help=f"start from a {what} checkpoint")
    p.add_argument(
        "--max-minutes",
        type=float,
        default=d["max_minutes"].default,
        help="the schedule runs over this wall time, then training stops (--steps bounds it)",
    )
    widths = d["widths"].default
    p.add_argument("--widths", type=int, nargs=len(widths), default=list(widths))
    return p


def run_main(p: argparse.ArgumentParser, argv: list[str] | None, config, train) -> None:
    """Parse ``argv``, build ``config`` from it, ``train`` it and print its best held-out
    figures; a bad option exits naming it."""
    a = p.parse_args(argv)
    try:
        cfg = from_namespace(config, a, data=tuple(a.data), widths=tuple(a.widths))
        summary = train(cfg)
    except ValueError as exc:
        raise SystemExit(f"{p.prog}: {exc}") from None
    print(json.dumps(summary["best"], indent=1))


def held_out_split(rng, frame_of_row: np.ndarray, share: float) -> tuple[np.ndarray, np.ndarray]:
    """(training rows, held-out rows): whole frames held out (both cameras of a frame see the
    same hands), ``share`` of them."""
    frames = np.unique(frame_of_row)
    val_frames = rng.choice(frames, max(1, int(share * len(frames))), replace=False)
    is_val = np.isin(frame_of_row, val_frames)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def predict_batches(net, images: np.ndarray, batch: int) -> np.ndarray:
    """The outputs of ``net`` (eval mode, fp32) for uint8 images (N, S, S), in batches, as a
    NumPy array (N, ...)."""
    net.eval()
    device = next(net.parameters()).device
    out = []
    with torch.no_grad():
        for s in range(0, len(images), batch):
            x = torch.from_numpy(np.ascontiguousarray(images[s : s + batch, None])).to(device)
            out.append(net(x).float().cpu())
    net.train()
    return torch.cat(out).numpy()


def training_device(cfg) -> tuple[torch.device, bool]:
    """CUDA where there is one, else the CPU; and whether bf16 autocast is on (``cfg.bf16``:
    auto where the device computes bf16 natively)."""
    from direg3d.machine import has_bf16

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    fast = torch.cuda.is_bf16_supported() if device.type == "cuda" else has_bf16()
    return device, cfg.bf16 == "on" or (cfg.bf16 == "auto" and fast)


def fit(cfg, net, summary: dict, loss_of, validate, save, desc: str) -> dict:
    """The loop both commands run: AdamW at :func:`learning_rate`, ``loss_of(step)`` -> (loss
    tensor, parts) of a batch, a log line every 20 steps, every ``val_every`` steps (and at the
    last) ``validate(step)`` -> (figures, score), the best score's checkpoint by ``save(extra)``;
    ``summary.json`` in ``cfg.out`` at the end, which it returns."""
    import time

    from tqdm import tqdm

    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    cfg.out.mkdir(parents=True, exist_ok=True)
    best, best_val = -1.0, None
    t0 = time.perf_counter()
    with (cfg.out / "log.jsonl").open("w") as log, tqdm(range(1, cfg.steps + 1), desc=desc) as bar:
        for step in bar:
            lr, last = learning_rate(cfg, step, time.perf_counter() - t0)
            for group in opt.param_groups:
                group["lr"] = lr
            loss, parts = loss_of(step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % 20 == 0:
                bar.set_postfix(
                    loss=f"{loss.item():.3f}", **{k: f"{v:.3f}" for k, v in parts.items()}
                )
                log.write(json.dumps({"step": step, "lr": lr, "loss": loss.item(), **parts,
                                      "wall_s": time.perf_counter() - t0}) + "\n")  # fmt: skip
            if step % cfg.val_every == 0 or last:
                figures, score = validate(step)
                log.write(json.dumps({"step": step, "val": figures}) + "\n")
                log.flush()
                if score > best:
                    best, best_val = score, {"step": step, **figures}
                    save({**summary, "val": best_val})
            if last:
                break
    summary.update(wall_s=time.perf_counter() - t0, steps_run=step, best=best_val)
    (cfg.out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
