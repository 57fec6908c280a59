"""Spiral mesh convolution decoder (Kulon et al., CVPR 2020; Gong et al., SpiralNet++).

Spiral indices are precomputed from the hand template's topology: for each vertex, the vertex
itself, then its 1-ring neighbours, then the 2-ring, each ring ordered by angle around the
vertex normal starting from a fixed reference direction, truncated to ``length``. They are
registered as buffers, so ``.to()``, ``state_dict`` and export carry them.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


def spiral_indices(vertices: np.ndarray, faces: np.ndarray, length: int = 9) -> np.ndarray:
    """(V, length) int64 spiral neighbourhoods (padded by repeating the last index)."""
    n_v = vertices.shape[0]
    nbrs: list[set[int]] = [set() for _ in range(n_v)]
    for a, b, c in faces:
        nbrs[a].update((b, c))
        nbrs[b].update((a, c))
        nbrs[c].update((a, b))
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True) + 1e-12
    out = np.zeros((n_v, length), np.int64)
    ref_axis = np.array([1.0, 0.0, 0.0])
    for v in range(n_v):
        seq = [v]
        seen = {v}
        ring = set(nbrs[v])
        n = vn[v]
        ref = ref_axis - n * (n @ ref_axis)
        if np.linalg.norm(ref) < 1e-6:
            ref = np.array([0.0, 1.0, 0.0]) - n * n[1]
        ref /= np.linalg.norm(ref)
        other = np.cross(n, ref)
        while len(seq) < length and ring:
            ring_list = sorted(ring - seen)
            d = vertices[ring_list] - vertices[v]
            ang = np.arctan2(d @ other, d @ ref)
            for i in np.argsort(ang):
                seq.append(ring_list[i])
                seen.add(ring_list[i])
            ring = set().union(*(nbrs[u] for u in ring_list)) - seen
        seq = (seq + [seq[-1]] * length)[:length]
        out[v] = seq
    return out


class SpiralConv(nn.Module):
    def __init__(self, cin: int, cout: int, indices: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("indices", indices)
        self.linear = nn.Linear(cin * indices.shape[1], cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, v, c = x.shape
        gathered = x[:, self.indices.reshape(-1)].reshape(n, v, -1)
        return self.linear(gathered)


class SpiralDecoder(nn.Module):
    """Latent (N, latent) -> vertex offsets (N, V, 3), metres, relative to the wrist."""

    def __init__(self, indices: np.ndarray, latent: int = 64, channels: int = 8) -> None:
        super().__init__()
        idx = torch.as_tensor(indices, dtype=torch.long)
        self.num_vertices = idx.shape[0]
        self.channels = channels
        self.fc = nn.Linear(latent, self.num_vertices * channels)
        self.convs = nn.ModuleList([SpiralConv(channels, channels, idx)])
        self.out = SpiralConv(channels, 3, idx)
        self.act = nn.ELU()

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.act(self.fc(z).reshape(-1, self.num_vertices, self.channels))
        for conv in self.convs:
            x = self.act(conv(x))
        return 0.1 * self.out(x)
