"""``direg3d-train-detector --data DIR [--data DIR ...] --out DIR [--steps N]``.

Trains the hand detector (``detector/network.py``) on the detector canvases of ``direg3d-synth
--detector-frames`` data sets: penalty-reduced focal loss on the hand heatmap (CenterNet's),
binary cross-entropy on the side and L1 on the centre offset and log size at the 3x3 cells
around each centre. Augmentation: a horizontal flip of the
canvas that swaps the sides (a mirrored right hand is a left hand), gain, gamma and sensor
noise. bf16 autocast where the CPU has it (``machine.has_bf16``). A share of the images is held
out; every ``val_every`` steps the detection figures on it (``detector/metrics.py``) are logged
and the checkpoint with the best AP50 + side accuracy is kept as ``detector.pt``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from direg3d.contract import DETECTOR_FORMAT_VERSION, detector_format_problem
from direg3d.detector.frames import DETECTOR_SIZE, transform_boxes
from direg3d.detector.metrics import choose_threshold, decode_raw, report_on, scores_by_threshold
from direg3d.detector.network import DEFAULT_WIDTHS, HandDetectorNet
from direg3d.detector.targets import ImageLabels, concat_labels, image_labels, target_maps
from direg3d.detector.trainer import (
    check_run_options,
    check_widths,
    fit,
    held_out_split,
    jsonable,
    predict_batches,
    read_checkpoint,
    run_main,
    run_parser,
    save_network,
    training_device,
)

CHECKPOINT_KIND = "direg3d-detector"


@dataclass(frozen=True)
class DetectorTrainConfig:
    """Options of ``direg3d-train-detector``."""

    data: tuple[Path, ...] = ()
    out: Path = Path("runs/detector")
    steps: int = 4000
    batch_size: int = 64
    lr: float = 3e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    offset_weight: float = 2.0  # loss weights of the centre offset, the log size and the side
    size_weight: float = 5.0
    side_weight: float = 1.0
    widths: tuple[int, int, int, int, int] = DEFAULT_WIDTHS
    val_share: float = 0.03
    val_every: int = 500
    threshold: float = 0.5
    seed: int = 0
    bf16: str = "auto"  # auto | on | off
    threads: int = 0  # torch threads (0: torch's default)
    init: Path | None = None  # start from this detector checkpoint
    # > 0: the cosine runs over this much wall time and training stops when it is spent
    # (``steps`` then bounds it); 0: over ``steps``
    max_minutes: float = 0.0

    def __post_init__(self) -> None:
        check_run_options(self)
        check_widths(self.widths, 5)


@dataclass
class DetectorData:
    """Canvases (N, S, S) uint8 in RAM, their labels, and each canvas' content width (the
    frame's part of the canvas, which a flip mirrors)."""

    canvas: np.ndarray
    labels: ImageLabels
    content_width: np.ndarray
    affine: np.ndarray  # (N, 2, 3) raw -> canvas
    sources: list[str] = field(default_factory=list)


def load_images(paths: tuple[Path, ...]) -> DetectorData:
    """All detector canvases of the data sets, read into RAM (a 160x160 canvas is 25 kB); they
    must share one canvas side (``direg3d-synth --detector-size``), the network's."""
    from direg3d.synth.dataset import SynthDataset

    canvases, labels, widths, affines = [], [], [], []
    for p in paths:
        d = SynthDataset(p)
        lab = image_labels(d)
        c = np.asarray(d["frame_detector"])
        if canvases and c.shape[-1] != canvases[0].shape[-1]:
            raise ValueError(
                f"data: {p} has canvases of side {c.shape[-1]}, {paths[0]} of side "
                f"{canvases[0].shape[-1]}: one run trains one canvas size"
            )
        canvases.append(c.reshape(-1, *c.shape[2:]))
        aff = np.asarray(d["frame_detector_affine"]).reshape(-1, 2, 3)
        cams = np.asarray(d["frame_cameras"]).reshape(-1, 10)
        corners = np.stack([-0.5 * np.ones(len(cams)), -0.5 * np.ones(len(cams)),
                            cams[:, 8] - 0.5, cams[:, 9] - 0.5], -1)  # fmt: skip
        edge = np.stack([transform_boxes(corners[i], aff[i]) for i in range(len(cams))])
        widths.append(np.round(edge[:, 2] + 0.5).astype(np.int32).clip(1, c.shape[-1]))
        labels.append(lab)
        affines.append(aff)
    merged = concat_labels(labels)
    return DetectorData(
        np.concatenate(canvases),
        merged,
        np.concatenate(widths),
        np.concatenate(affines),
        [str(p) for p in paths],
    )


def augment(
    rng: np.random.Generator, images: torch.Tensor, boxes: np.ndarray, side: np.ndarray,
    required: np.ndarray, width: np.ndarray, gen: torch.Generator | None = None,
) -> tuple[torch.Tensor, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Flip (sides swapped), gain, gamma, noise: canvases (B, S, S) uint8 (a tensor, on the
    device that trains) -> (B, 1, S, S) float32 0-255 on that device, and the labels (NumPy:
    boxes, side, required, slot = side, so a flip swaps the slots). A flip mirrors the frame's
    part of the canvas (the first ``width`` columns), so the black margin stays put. ``gen``:
    the generator of the pixel noise (on the images' device)."""
    b, size = images.shape[0], images.shape[-1]
    boxes = boxes.copy()
    side = side.copy()
    required = required.copy()
    flip = rng.random(b) < 0.5
    for i in np.flatnonzero(flip):
        w = int(width[i])
        x0, x1 = boxes[i, :, 0].copy(), boxes[i, :, 2].copy()
        boxes[i, :, 0], boxes[i, :, 2] = w - 1 - x1, w - 1 - x0
        boxes[i] = boxes[i, ::-1]  # slot = side: right <-> left
        s = side[i, ::-1].copy()
        side[i] = np.where(s >= 0, 1 - s, -1)
        required[i] = required[i, ::-1].copy()
    dev = images.device
    col = torch.arange(size, device=dev)[None, :]
    w = torch.as_tensor(np.asarray(width), device=dev)[:, None]
    f = torch.as_tensor(flip, device=dev)[:, None]
    src = torch.where(f & (col < w), w - 1 - col, col)  # (B, S): the column each one reads
    x = images.float().gather(2, src[:, None, :].expand(b, size, size))
    gain = torch.as_tensor(np.exp(rng.normal(0, 0.3, (b, 1, 1))), dtype=torch.float32, device=dev)
    gamma = torch.as_tensor(np.exp(rng.normal(0, 0.2, (b, 1, 1))), dtype=torch.float32, device=dev)
    sigma = torch.as_tensor(rng.uniform(0, 5, (b, 1, 1)), dtype=torch.float32, device=dev)
    x = 255.0 * torch.clamp(x / 255.0 * gain, 0, 1) ** gamma
    x = x + torch.randn(x.shape, generator=gen, device=dev) * sigma
    return torch.clamp(x, 0, 255)[:, None], boxes, side, required


def focal_loss(logits: torch.Tensor, heat: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, per positive (alpha 2, beta 4)."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = heat.eq(1).float()
    pos_loss = torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = torch.log(1 - p) * p**2 * (1 - heat) ** 4 * (1 - pos) * weight
    return -(pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1.0)


def detector_loss(
    maps: torch.Tensor,
    targets,
    offset_weight: float = 1.0,
    size_weight: float = 1.0,
    side_weight: float = 1.0,
) -> tuple[torch.Tensor, dict]:
    heat, weight, reg, mask = (torch.from_numpy(t).to(maps.device) for t in targets)
    maps = maps.float()
    hm = focal_loss(maps[:, :1], heat, weight)
    n = mask.sum().clamp(min=1.0)
    side_ce = torch.nn.functional.binary_cross_entropy_with_logits(
        maps[:, 1:2], reg[:, 0:1], reduction="none"
    )
    side = (side_ce * mask).sum() / n
    off = ((maps[:, 2:4] - reg[:, 1:3]).abs() * mask).sum() / n
    size = ((maps[:, 4:5] - reg[:, 3:4]).abs() * mask).sum() / n
    total = hm + side_weight * side + offset_weight * off + size_weight * size
    parts = {"heat": hm.item(), "side": side.item(), "offset": off.item(), "size": size.item()}
    return total, parts


def predict(net: HandDetectorNet, canvas: np.ndarray, batch: int = 256) -> np.ndarray:
    """Maps (N, 5, G, G) of canvases (N, S, S) uint8 (eval mode, fp32)."""
    return predict_batches(net, canvas, batch)


def save_detector(path: Path, net: HandDetectorNet, extra: dict) -> None:
    save_network(path, CHECKPOINT_KIND, DETECTOR_FORMAT_VERSION, net, extra)


def load_detector(path: Path) -> tuple[HandDetectorNet, dict]:
    """A detector checkpoint (read with ``weights_only=True``: no code runs)."""
    ck = read_checkpoint(path, CHECKPOINT_KIND, "detector checkpoint")
    # a checkpoint without a format is format 1's (saved before checkpoints carried it)
    why = detector_format_problem(ck.get("format_version", "direg3d-detector-1"))
    if why:
        raise ValueError(f"detector checkpoint {path}: made for other maps ({why})")
    net = HandDetectorNet(tuple(ck["widths"]), int(ck.get("canvas_size", DETECTOR_SIZE)))
    net.load_state_dict(ck["state_dict"])
    return net.eval(), json.loads(ck.get("extra", "{}"))


def train(cfg: DetectorTrainConfig) -> dict:
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    init = load_detector(cfg.init)[0] if cfg.init is not None else None
    data = load_images(cfg.data)
    n = len(data.labels)
    train_idx, val_idx = held_out_split(rng, data.labels.frame, cfg.val_share)
    val_labels = data.labels.take(val_idx)
    size = int(data.canvas.shape[-1])
    net = HandDetectorNet(cfg.widths, size)
    if init is not None:  # convolutions: the weights of one canvas size serve another
        if init.widths != net.widths:
            raise ValueError(f"init: a detector of widths {init.widths}, expected {net.widths}")
        net.load_state_dict(init.state_dict())
    device, bf16 = training_device(cfg)
    net.to(device)
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    summary = {"config": jsonable(cfg), "images": n, "train_images": len(train_idx),
               "val_images": len(val_idx), "canvas_size": size, "bf16": bf16,
               "device": str(device)}  # fmt: skip

    def loss_of(_step):
        idx = rng.choice(train_idx, cfg.batch_size)
        lab = data.labels
        x, boxes, side, req = augment(
            rng, torch.from_numpy(data.canvas[idx]).to(device), lab.boxes_canvas[idx],
            lab.side[idx], lab.required[idx], data.content_width[idx], gen,
        )  # fmt: skip
        targets = target_maps(boxes, side, req, size)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            maps = net(x)
        return detector_loss(maps, targets, cfg.offset_weight, cfg.size_weight, cfg.side_weight)

    def validate(step):
        maps_v = predict(net, data.canvas[val_idx])
        val = report_on(maps_v, data.affine[val_idx], val_labels, cfg.threshold)
        # the operating threshold is chosen on held-out images, never on a test set
        val["by_threshold"] = scores_by_threshold(
            *decode_raw(maps_v, data.affine[val_idx]), val_labels
        )
        val["threshold_chosen"] = choose_threshold(val["by_threshold"])
        tqdm.write(
            f"step {step}: recall {val['recall_iou50']:.4f} precision "
            f"{val['precision_iou50'] or 0:.4f} ap50 {val['ap50']:.4f} side "
            f"{val['side_accuracy'] or 0:.4f}"
        )
        return val, val["ap50"] + (val["side_accuracy"] or 0)

    return fit(
        cfg, net, summary, loss_of, validate,
        lambda extra: save_detector(cfg.out / "detector.pt", net, extra),
        "direg3d-train-detector",
    )  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    d = DetectorTrainConfig.__dataclass_fields__
    p = run_parser("direg3d-train-detector", __doc__, DetectorTrainConfig, "detector")
    p.add_argument("--offset-weight", type=float, default=d["offset_weight"].default)
    p.add_argument("--size-weight", type=float, default=d["size_weight"].default)
    p.add_argument("--side-weight", type=float, default=d["side_weight"].default)
    run_main(p, argv, DetectorTrainConfig, train)


if __name__ == "__main__":
    main()
