"""``direg3d-train-verifier --data DIR [--data DIR ...] --out DIR [--steps N]``.

Trains the hand verifier (``detector/verifier_network.py``) on the patches of ``direg3d-synth
--verifier-patches`` data sets (``detector/patch_data.py``). Targets per patch, from its IoU with
the best matching hand's box:

* hand: 1 at IoU >= ``POSITIVE_IOU`` with a required hand, 0 under ``NEGATIVE_IOU``, not trained
  between (or on a hand too small to be required);
* side (binary cross-entropy) where the patch is on a hand (IoU >= ``SIDE_IOU``);
* box (L1 on the centre offset and log side ratio) where IoU >= ``BOX_IOU``.

Augmentation: a horizontal flip that swaps the side and the sign of the x offset (a mirrored
right hand is a left hand), gain, gamma, sensor noise. bf16 autocast where the CPU has it. A
share of the frames is held out; every ``val_every`` steps the held-out figures on the
detector's own candidates (``SOURCE_DETECTOR``: what the runtime shows it) are logged and the
checkpoint with the best hand accuracy + side accuracy is kept as ``verifier.pt``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from direg3d.contract import VERIFIER_FORMAT_VERSION
from direg3d.detector.decode import box_iou
from direg3d.detector.patch_data import SOURCE_DETECTOR
from direg3d.detector.patches import refined_boxes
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
from direg3d.detector.verifier_network import (
    DEFAULT_VERIFIER_HEAD,
    DEFAULT_VERIFIER_WIDTHS,
    VERIFIER_HEADS,
    HandVerifierNet,
)

CHECKPOINT_KIND = "direg3d-verifier"
POSITIVE_IOU = 0.5
NEGATIVE_IOU = 0.3
SIDE_IOU = 0.3
BOX_IOU = 0.15


@dataclass(frozen=True)
class VerifierTrainConfig:
    """Options of ``direg3d-train-verifier``."""

    data: tuple[Path, ...] = ()
    out: Path = Path("runs/verifier")
    steps: int = 6000
    batch_size: int = 256
    lr: float = 3e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    side_weight: float = 1.0
    box_weight: float = 2.0
    widths: tuple[int, int, int, int] = DEFAULT_VERIFIER_WIDTHS
    head: str = DEFAULT_VERIFIER_HEAD
    val_share: float = 0.03
    val_every: int = 500
    seed: int = 0
    bf16: str = "auto"  # auto | on | off
    threads: int = 0  # torch threads (0: torch's default)
    init: Path | None = None  # start from this verifier checkpoint
    # > 0: the cosine runs over this much wall time and training stops when it is spent
    max_minutes: float = 0.0

    def __post_init__(self) -> None:
        check_run_options(self)
        check_widths(self.widths, 4)
        if self.head not in VERIFIER_HEADS:
            raise ValueError(f"head: expected one of {VERIFIER_HEADS}, got {self.head!r}")


@dataclass
class PatchData:
    """Patches (N, 64, 64) uint8 in RAM and their labels (``patch_data.PATCH_ARRAYS``), with a
    frame number distinct across the data sets (``frame``)."""

    image: np.ndarray
    frame: np.ndarray
    source: np.ndarray
    box: np.ndarray
    affine: np.ndarray
    iou: np.ndarray
    side: np.ndarray
    required: np.ndarray
    target: np.ndarray
    det_score: np.ndarray
    det_p_left: np.ndarray

    def take(self, idx) -> PatchData:
        return PatchData(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))

    def hand_target(self) -> np.ndarray:
        """(N,) float32: 1 hand, 0 not a hand, NaN not trained."""
        t = np.full(len(self.iou), np.nan, np.float32)
        t[(self.iou >= POSITIVE_IOU) & self.required] = 1.0
        t[self.iou < NEGATIVE_IOU] = 0.0
        return t


def load_patches(paths: tuple[Path, ...]) -> PatchData:
    """All verifier patches of the data sets, read into RAM (a patch is 4 kB)."""
    from direg3d.synth.dataset import SynthDataset

    parts, offset = [], 0
    for p in paths:
        d = SynthDataset(p)
        if "patch_image" not in d.arrays:
            raise ValueError(
                f"data {p}: no verifier patches; generate it with direg3d-synth --verifier-patches"
            )
        parts.append(
            PatchData(
                np.asarray(d["patch_image"]),
                np.asarray(d["patch_frame"]) + offset,
                *(
                    np.asarray(d[f"patch_{k}"])
                    for k in (
                        "source",
                        "box",
                        "affine",
                        "iou",
                        "side",
                        "required",
                        "target",
                        "det_score",
                        "det_p_left",
                    )
                ),
            )
        )
        offset += int(d["frame_cameras"].shape[0])
    return PatchData(
        *(np.concatenate([getattr(q, f) for q in parts]) for f in PatchData.__dataclass_fields__)
    )


def augment(
    rng: np.random.Generator, images: torch.Tensor, side: np.ndarray, target: np.ndarray,
    gen: torch.Generator | None = None,
) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:  # fmt: skip
    """Flip (side swapped, x offset negated), gain, gamma, noise: patches (B, S, S) uint8 (a
    tensor on the training device) -> (B, 1, S, S) float32 0-255 and the flipped labels."""
    b = images.shape[0]
    flip = rng.random(b) < 0.5
    side = np.where(flip & (side >= 0), 1 - side, side).astype(side.dtype)
    target = target.copy()
    target[flip, 0] *= -1
    x = images.float()
    f = torch.as_tensor(flip, device=x.device)[:, None, None]
    x = torch.where(f, x.flip(-1), x)
    dev = x.device
    gain = torch.as_tensor(np.exp(rng.normal(0, 0.3, (b, 1, 1))), dtype=torch.float32, device=dev)
    gamma = torch.as_tensor(np.exp(rng.normal(0, 0.2, (b, 1, 1))), dtype=torch.float32, device=dev)
    sigma = torch.as_tensor(rng.uniform(0, 5, (b, 1, 1)), dtype=torch.float32, device=dev)
    x = 255.0 * torch.clamp(x / 255.0 * gain, 0, 1) ** gamma
    x = x + torch.randn(x.shape, generator=gen, device=dev) * sigma
    return torch.clamp(x, 0, 255)[:, None], side, target


def verifier_loss(
    out: torch.Tensor,
    hand: np.ndarray,
    side: np.ndarray,
    iou: np.ndarray,
    target: np.ndarray,
    side_weight: float = 1.0,
    box_weight: float = 2.0,
) -> tuple[torch.Tensor, dict]:
    """The three terms (module docstring) on a batch's outputs (B, 5)."""
    out = out.float()
    dev = out.device
    h_ok = torch.as_tensor(np.isfinite(hand), device=dev)
    h_t = torch.as_tensor(np.nan_to_num(hand), device=dev)
    zero = out.sum() * 0
    hand_l = F.binary_cross_entropy_with_logits(out[:, 0][h_ok], h_t[h_ok]) if h_ok.any() else zero
    s_ok = (side >= 0) & (iou >= SIDE_IOU)
    s_m = torch.as_tensor(s_ok, device=dev)
    s_t = torch.as_tensor(np.maximum(side, 0).astype(np.float32), device=dev)
    side_l = (
        F.binary_cross_entropy_with_logits(out[:, 1][s_m], s_t[s_m])
        if s_ok.any()
        else out.sum() * 0
    )
    b_ok = (iou >= BOX_IOU) & np.isfinite(target).all(1)
    b_m = torch.as_tensor(b_ok, device=dev)
    b_t = torch.as_tensor(np.nan_to_num(target), device=dev)
    box_l = (out[:, 2:][b_m] - b_t[b_m]).abs().sum(1).mean() if b_ok.any() else zero
    total = hand_l + side_weight * side_l + box_weight * box_l
    parts = {"hand": hand_l.item(), "side": side_l.item(), "box": box_l.item()}
    return total, parts


def predict(net: HandVerifierNet, patches: np.ndarray, batch: int = 1024) -> np.ndarray:
    """Outputs (N, 5) of patches (N, S, S) uint8 (eval mode, fp32)."""
    if not len(patches):
        return np.zeros((0, 5), np.float32)
    return predict_batches(net, patches, batch)


def held_out_figures(out: np.ndarray, data: PatchData) -> dict:
    """Figures of outputs (N, 5) on patches ``data``, on the detector's own candidates: the
    hand verdict's accuracy at 0.5 (and the detector score's, for comparison), the side's on
    hands (and the detector's), and the candidate boxes' mean IoU with their hand before and
    after refinement."""
    det = data.source == SOURCE_DETECTOR
    hand = data.hand_target()
    ok = det & np.isfinite(hand)
    rep: dict = {"patches": int(det.sum())}
    if ok.any():
        rep["hand_accuracy"] = float(((out[ok, 0] > 0) == (hand[ok] > 0.5)).mean())
        rep["detector_hand_accuracy"] = float(
            ((data.det_score[ok] > 0.5) == (hand[ok] > 0.5)).mean()
        )
    on = det & (data.side >= 0) & (data.iou >= POSITIVE_IOU) & data.required
    if on.any():
        rep["side_accuracy"] = float(((out[on, 1] > 0) == (data.side[on] == 1)).mean())
        rep["detector_side_accuracy"] = float(
            ((data.det_p_left[on] > 0.5) == (data.side[on] == 1)).mean()
        )
    near = det & (data.iou >= 0.3) & np.isfinite(data.target).all(1)
    if near.any():
        new = refined_boxes(data.box[near], out[near, 2:], data.affine[near])
        # the hand's box from the candidate box and its target (exact inverse)
        hand_box = refined_boxes(data.box[near], data.target[near], data.affine[near])
        rep["box_iou_before"] = float(data.iou[near].mean())
        rep["box_iou_after"] = float(
            np.mean([box_iou(a, b) for a, b in zip(new, hand_box, strict=True)])
        )
    return rep


def save_verifier(path: Path, net: HandVerifierNet, extra: dict) -> None:
    save_network(path, CHECKPOINT_KIND, VERIFIER_FORMAT_VERSION, net, extra)


def load_verifier(path: Path) -> tuple[HandVerifierNet, dict]:
    """A verifier checkpoint (read with ``weights_only=True``: no code runs)."""
    ck = read_checkpoint(path, CHECKPOINT_KIND, "verifier checkpoint")
    if ck.get("format_version") != VERIFIER_FORMAT_VERSION:
        raise ValueError(
            f"verifier checkpoint {path}: format_version {ck.get('format_version')!r}, "
            f"expected {VERIFIER_FORMAT_VERSION!r}"
        )
    # checkpoints from before the head was a choice have the global average
    net = HandVerifierNet(tuple(ck["widths"]), ck.get("head", "mean"))
    net.load_state_dict(ck["state_dict"])
    return net.eval(), json.loads(ck.get("extra", "{}"))


def train(cfg: VerifierTrainConfig) -> dict:
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    data = load_patches(cfg.data)
    train_idx, val_idx = held_out_split(rng, data.frame, cfg.val_share)
    val = data.take(val_idx)
    hand = data.hand_target()
    net = HandVerifierNet(cfg.widths, cfg.head)
    if cfg.init is not None:
        init = load_verifier(cfg.init)[0]
        if init.arch() != net.arch():
            raise ValueError(f"init: a verifier of {init.arch()}, expected {net.arch()}")
        net.load_state_dict(init.state_dict())
    device, bf16 = training_device(cfg)
    net.to(device)
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    summary = {"config": jsonable(cfg), "patches": len(data.iou), "train_patches": len(train_idx),
               "val_patches": len(val_idx), "bf16": bf16, "device": str(device)}  # fmt: skip

    def loss_of(_step):
        idx = rng.choice(train_idx, cfg.batch_size)
        x, side, target = augment(
            rng, torch.from_numpy(data.image[idx]).to(device), data.side[idx],
            data.target[idx], gen,
        )  # fmt: skip
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = net(x)
        return verifier_loss(
            out, hand[idx], side, data.iou[idx], target, cfg.side_weight, cfg.box_weight
        )

    def validate(step):
        figures = held_out_figures(predict(net, val.image), val)
        tqdm.write(f"step {step}: " + json.dumps(figures))
        return figures, figures.get("hand_accuracy", 0) + figures.get("side_accuracy", 0)

    return fit(
        cfg, net, summary, loss_of, validate,
        lambda extra: save_verifier(cfg.out / "verifier.pt", net, extra),
        "direg3d-train-verifier",
    )  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    d = VerifierTrainConfig.__dataclass_fields__
    p = run_parser("direg3d-train-verifier", __doc__, VerifierTrainConfig, "verifier")
    p.add_argument("--side-weight", type=float, default=d["side_weight"].default)
    p.add_argument("--box-weight", type=float, default=d["box_weight"].default)
    p.add_argument("--head", default=d["head"].default, choices=VERIFIER_HEADS)
    run_main(p, argv, VerifierTrainConfig, train)


if __name__ == "__main__":
    main()
