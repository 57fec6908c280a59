"""One array split over many shard files, indexed by row and read on demand.

A data set's big per-row arrays (crop images, hand meshes, raw frames: about 65 kB of every
70 kB a frame takes) would otherwise have to sit in RAM all at once: 300,000 frames are 21 GB.
:class:`ShardedArray` keeps only each shard file's header (path, data offset, shape, dtype)
and reads the requested rows when indexed, so nothing is held open between reads (a merged set
of a thousand shards would otherwise hold a thousand memory maps, one file descriptor each) and
the operating system's page cache decides what stays in memory.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np


def _header(path: Path) -> tuple[int, tuple[int, ...], np.dtype]:
    """(data offset in bytes, shape, dtype) of a C-ordered ``.npy`` file."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            offset = f.tell()
    except OSError as exc:
        if exc.errno in (errno.EMFILE, errno.ENFILE):
            raise ValueError(
                f"{path}: out of file descriptors: raise the open-file limit (ulimit -n)"
            ) from None
        raise ValueError(f"{path}: corrupt shard array: {exc}") from None
    except ValueError as exc:
        raise ValueError(f"{path}: corrupt shard array: {exc}") from None
    if fortran or dtype.hasobject:
        raise ValueError(f"{path}: corrupt shard array: expected a C-ordered plain array")
    rows = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
    if path.stat().st_size < offset + shape[0] * rows:
        raise ValueError(
            f"{path}: corrupt shard array: {path.stat().st_size} bytes, expected at least "
            f"{offset + shape[0] * rows} for shape {shape}"
        )
    return offset, tuple(shape), dtype


class ShardedArray:
    """Rows of one array over shard files, concatenated in order (read-only, lazy).

    Indexing with an int, a slice, an integer or boolean array (or a tuple whose first element
    is one of those, the rest applied to the rows read) returns a NumPy array, as indexing the
    concatenated array would; ``np.asarray`` reads every row (small data sets, tests).

    Parameters
    ----------
    paths : sequence of Path
        The ``.npy`` files in row order; every file's trailing shape and dtype must agree.
    """

    def __init__(self, paths) -> None:
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise ValueError("paths: expected at least one .npy file, got none")
        headers = [_header(p) for p in self.paths]
        self._offsets = np.array([h[0] for h in headers], np.int64)
        tail, dtype = headers[0][1][1:], headers[0][2]
        for p, (_, shape, dt) in zip(self.paths, headers, strict=True):
            if shape[1:] != tail or dt != dtype:
                raise ValueError(
                    f"{p}: expected rows of shape {tail} and dtype {dtype} like "
                    f"{self.paths[0].name} of the first shard, got {shape[1:]} {dt}"
                )
        counts = np.array([h[1][0] for h in headers], np.int64)
        self._starts = np.concatenate([[0], np.cumsum(counts)])
        self.dtype = dtype
        self.shape = (int(self._starts[-1]), *tail)

    # -------------------------------------------------------------- array-like
    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = self._rows(np.arange(len(self)))
        return out if dtype is None else out.astype(dtype, copy=False)

    def __repr__(self) -> str:
        return f"ShardedArray(shape={self.shape}, dtype={self.dtype}, shards={len(self.paths)})"

    def __getitem__(self, key) -> np.ndarray:
        rest = ()
        if isinstance(key, tuple):
            key, rest = (key[0], key[1:]) if key else (slice(None), ())
        if isinstance(key, (int, np.integer)):
            i = int(key)
            if not -len(self) <= i < len(self):
                raise IndexError(f"index {i} is out of bounds for {len(self)} rows")
            out = self._rows(np.array([i % len(self)]))[0]
        elif isinstance(key, slice):
            out = self._rows(np.arange(len(self))[key])
        else:
            idx = np.asarray(key)
            if idx.size == 0 and idx.dtype != bool:  # [] is float to NumPy, an index to us
                idx = idx.astype(np.int64)
            if idx.dtype == bool:
                if idx.shape != (len(self),):
                    raise IndexError(
                        f"boolean index: expected shape ({len(self)},), got {idx.shape}"
                    )
                idx = np.nonzero(idx)[0]
            elif idx.dtype.kind not in "iu":
                raise IndexError(f"index: expected ints, a slice or a mask, got {idx.dtype}")
            flat = idx.reshape(-1).astype(np.int64)
            if flat.size and (flat.min() < -len(self) or flat.max() >= len(self)):
                raise IndexError(f"index out of bounds for {len(self)} rows")
            out = self._rows(flat % max(len(self), 1)).reshape(*idx.shape, *self.shape[1:])
        if not rest:
            return out
        if isinstance(key, (int, np.integer)):
            return out[rest]
        if not all(isinstance(r, (int, np.integer, slice)) or r is Ellipsis for r in rest):
            raise IndexError("index: after the row index, only ints and slices are supported")
        return out[(slice(None),) * (out.ndim - len(self.shape) + 1) + rest]

    # -------------------------------------------------------------- reading
    def _rows(self, rows: np.ndarray) -> np.ndarray:
        """Rows (R,) non-negative -> (R, *tail), in the order asked.

        ``os.preadv`` straight into the output (a memory map per shard cost ~0.4 ms, as much as
        reading 64 rows), one call per run of consecutive rows; the GIL is released while the
        kernel reads, so a prefetching thread overlaps with training.
        """
        out = np.empty((len(rows), *self.shape[1:]), self.dtype)
        if not len(rows):
            return out
        row_bytes = out[0].nbytes
        flat = out.reshape(len(rows), -1).view(np.uint8)
        part = np.searchsorted(self._starts, rows, side="right") - 1
        order = np.lexsort((rows, part))
        bounds = np.searchsorted(part[order], np.arange(len(self.paths) + 1))
        for s in np.nonzero(np.diff(bounds))[0]:
            pos = order[bounds[s] : bounds[s + 1]]
            local = rows[pos] - self._starts[s]
            # runs where both the file rows and the output rows are consecutive
            cut = np.nonzero((np.diff(local) != 1) | (np.diff(pos) != 1))[0] + 1
            fd = os.open(self.paths[s], os.O_RDONLY)
            try:
                for lo, hi in zip(np.r_[0, cut], np.r_[cut, len(pos)], strict=True):
                    buf = flat[pos[lo] : pos[lo] + (hi - lo)]
                    offset = int(self._offsets[s]) + int(local[lo]) * row_bytes
                    if row_bytes and os.preadv(fd, [buf], offset) != buf.nbytes:
                        raise ValueError(f"{self.paths[s]}: corrupt shard array: file truncated")
            finally:
                os.close(fd)
        return out
