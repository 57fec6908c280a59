"""ShardedArray reads like the concatenated array and holds nothing open."""

import os
from pathlib import Path

import numpy as np
import pytest

from direg3d.synth.sharded import ShardedArray


@pytest.fixture()
def parts(tmp_path):
    rng = np.random.default_rng(0)
    arrays = [rng.integers(0, 255, (n, 3, 4), dtype=np.uint8) for n in (5, 1, 0, 7)]
    paths = []
    for i, a in enumerate(arrays):
        paths.append(tmp_path / f"p{i}.npy")
        np.save(paths[-1], a)
    return paths, np.concatenate(arrays)


def test_indexing_matches_concatenation(parts):
    paths, full = parts
    s = ShardedArray(paths)
    assert s.shape == full.shape and s.dtype == full.dtype and len(s) == 13 and s.ndim == 3
    assert s.nbytes == full.nbytes
    np.testing.assert_array_equal(np.asarray(s), full)
    for key in (0, 5, 12, -1, -13, np.int64(6)):
        np.testing.assert_array_equal(s[key], full[key])
    for key in (slice(None), slice(3, 9), slice(None, None, -2), slice(20, 30), slice(4, 6)):
        np.testing.assert_array_equal(s[key], full[key])
    for key in ([12, 0, 5, 5, 6], np.array([[1, 7], [11, 2]]), np.array([], int), [], [-1, -13]):
        np.testing.assert_array_equal(s[key], full[key])
    mask = np.arange(13) % 3 == 0
    np.testing.assert_array_equal(s[mask], full[mask])
    # a row index, then ints and slices on the rows
    np.testing.assert_array_equal(s[2, 1], full[2, 1])
    np.testing.assert_array_equal(s[[3, 8], 1:, 2], full[[3, 8], 1:, 2])
    np.testing.assert_array_equal(s[4:, :, 0], full[4:, :, 0])
    assert s[[0, 1]].dtype == np.uint8


def test_bad_indices_raise(parts):
    s = ShardedArray(parts[0])
    for key in (13, -14, [0, 13], [-14]):
        with pytest.raises(IndexError, match="out of bounds"):
            s[key]
    with pytest.raises(IndexError, match=r"boolean index: expected shape \(13,\), got \(4,\)"):
        s[np.ones(4, bool)]
    with pytest.raises(IndexError, match="expected ints"):
        s[np.array([0.5])]
    with pytest.raises(IndexError, match="only ints and slices"):
        s[[0, 1], [0, 1]]


def test_holds_no_file_descriptors(parts):
    if not Path("/proc/self/fd").is_dir():
        pytest.skip("needs /proc/self/fd to count open descriptors")
    before = len(os.listdir("/proc/self/fd"))
    s = ShardedArray(parts[0] * 50)  # 200 files
    rows = s[np.arange(0, len(s), 3)]
    assert rows.shape == (217, 3, 4)
    assert len(os.listdir("/proc/self/fd")) == before


def test_files_that_do_not_fit_are_named(parts, tmp_path):
    paths, _ = parts
    other = tmp_path / "other.npy"
    np.save(other, np.zeros((2, 3, 5), np.uint8))
    with pytest.raises(ValueError, match=r"other.npy: expected rows of shape \(3, 4\)"):
        ShardedArray([paths[0], other])
    np.save(other, np.zeros((2, 3, 4), np.float32))
    with pytest.raises(ValueError, match="other.npy: expected rows of shape .* dtype uint8"):
        ShardedArray([paths[0], other])
    short = tmp_path / "short.npy"
    short.write_bytes(paths[0].read_bytes()[:-7])
    with pytest.raises(ValueError, match="short.npy: corrupt shard array: .* bytes, expected"):
        ShardedArray([short])
    junk = tmp_path / "junk.npy"
    junk.write_bytes(b"not an npy file")
    with pytest.raises(ValueError, match="junk.npy: corrupt shard array"):
        ShardedArray([junk])
    with pytest.raises(ValueError, match="paths: expected at least one"):
        ShardedArray([])
