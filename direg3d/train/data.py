"""Training batches from a ``direg3d-synth`` data set (torch imported here only).

A batch holds ``pairs`` stereo pairs (both crops) plus single crops up to ``crops`` in all;
every crop gets the mono losses, every pair the stereo losses. Targets are in each crop's
virtual camera frame (mirrored for left hands), as the network predicts them.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from direg3d.geometry import MetadataNormalizer
from direg3d.geometry.mirror import MIRROR_CAMERA
from direg3d.synth.dataset import SynthDataset


@dataclass(frozen=True, eq=False)
class Normalizers:
    meta: MetadataNormalizer
    stereo: MetadataNormalizer

    @classmethod
    def fit(cls, data: SynthDataset) -> Normalizers:
        stereo = np.asarray(data["pair_stereo"])
        if stereo.shape[0] == 0:
            stereo = np.zeros((1, 12))
        return cls(
            MetadataNormalizer.fit(np.asarray(data["crop_meta"])), MetadataNormalizer.fit(stereo)
        )

    def to_dict(self) -> dict:
        return {"meta": self.meta.to_dict(), "stereo": self.stereo.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizers:
        return cls(
            MetadataNormalizer.from_dict(d["meta"]), MetadataNormalizer.from_dict(d["stereo"])
        )


def crop_vertices_virtual(data: SynthDataset, crops: np.ndarray) -> np.ndarray:
    """Ground-truth vertices (B, V, 3) in the crops' virtual camera frames (mirrored for left)."""
    hand = np.asarray(data["crop_hand"])[crops]
    frame = np.asarray(data["crop_frame"])[crops]
    cam = np.asarray(data["crop_camera"])[crops].astype(np.int64)
    t = np.asarray(data["frame_T_rig_cam"])[frame, cam]  # (B, 4, 4)
    v = data["hand_vertices_rig"][hand].astype(np.float64)
    pc = np.einsum("bvi,bij->bvj", v - t[:, None, :3, 3], t[:, :3, :3])
    left = np.asarray(data["crop_side"])[crops] == 1
    pc[left] = pc[left] @ MIRROR_CAMERA
    rot = np.asarray(data["crop_rotation"])[crops]
    return np.einsum("bvj,bij->bvi", pc, rot)


class Batcher:
    """Random training batches (or all of a subset, in order, for evaluation)."""

    def __init__(
        self,
        data: SynthDataset,
        normalizers: Normalizers,
        seed: int,
        crop_subset: np.ndarray | None = None,
        rank: int = 0,
        world: int = 1,
    ) -> None:
        self.data = data
        self.norm = normalizers
        self.rng = np.random.default_rng([seed, rank])
        n = data.num_crops
        allowed = np.arange(n) if crop_subset is None else np.asarray(crop_subset)
        allowed = allowed[rank::world]
        mask = np.zeros(n, bool)
        mask[allowed] = True
        pairs = np.asarray(data["pair_crops"])
        self.pairs = (
            np.nonzero(mask[pairs[:, 0]] & mask[pairs[:, 1]])[0] if len(pairs) else np.zeros(0, int)
        )
        self.crops = allowed

    def sample(self, crops: int, pairs: int) -> dict[str, torch.Tensor]:
        p = (
            self.rng.choice(self.pairs, min(pairs, len(self.pairs)), replace=False)
            if len(self.pairs)
            else np.zeros(0, int)
        )
        pair_crops = np.asarray(self.data["pair_crops"])[p]
        singles = self.rng.choice(self.crops, max(crops - 2 * len(p), 0), replace=False)
        idx = np.concatenate([pair_crops[:, 0], pair_crops[:, 1], singles]).astype(np.int64)
        local = np.stack([np.arange(len(p)), np.arange(len(p), 2 * len(p))], 1)
        return self.make(idx, local, p)

    def stream(self, crops: int, pairs: int) -> Iterator[dict[str, torch.Tensor]]:
        """Endless :meth:`sample` batches, each read in a background thread while the caller
        trains on the one before (the same batches in the same order as calling ``sample``;
        the lazy image and mesh reads release the GIL). ``close()`` it when done."""
        with ThreadPoolExecutor(1, thread_name_prefix="direg3d-batcher") as pool:
            ahead = pool.submit(self.sample, crops, pairs)
            while True:
                batch = ahead.result()
                ahead = pool.submit(self.sample, crops, pairs)
                yield batch

    def make(
        self, idx: np.ndarray, local_pairs: np.ndarray, pair_rows: np.ndarray
    ) -> dict[str, torch.Tensor]:
        d = self.data
        meta_raw = np.asarray(d["crop_meta"])[idx]
        stereo_raw = (
            np.asarray(d["pair_stereo"])[pair_rows] if len(pair_rows) else np.zeros((0, 12))
        )
        f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        return {
            "index": torch.as_tensor(idx),
            "crops": torch.as_tensor(d["crop_image"][idx][:, None]).float() / 255.0,
            "meta": f32(self.norm.meta(meta_raw)),
            "meta_raw": f32(meta_raw),
            "pairs": torch.as_tensor(local_pairs, dtype=torch.long).reshape(-1, 2),
            "stereo": f32(self.norm.stereo(stereo_raw)) if len(pair_rows) else torch.zeros(0, 12),
            "stereo_raw": f32(stereo_raw),
            "keypoints": f32(np.asarray(d["crop_keypoints_virtual"])[idx]),
            "vertices": f32(crop_vertices_virtual(d, idx)),
            "keypoints_2d": f32(np.asarray(d["crop_keypoints_2d"])[idx]),
            "visibility": torch.as_tensor(np.asarray(d["crop_visibility"])[idx]),
        }


def photometric_augment(crops: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Random gain, gamma and noise per crop (geometry untouched: the metadata stays true)."""
    n = crops.shape[0]
    gain = torch.exp(torch.randn(n, 1, 1, 1, generator=gen) * 0.25)
    gamma = torch.exp(torch.randn(n, 1, 1, 1, generator=gen) * 0.15)
    noise = torch.randn(crops.shape, generator=gen) * (torch.rand(n, 1, 1, 1, generator=gen) * 0.03)
    return ((crops * gain).clamp(0, 1) ** gamma + noise).clamp(0, 1)
