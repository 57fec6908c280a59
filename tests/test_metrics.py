"""Evaluation metrics (NumPy): Procrustes, AUC, the mono scale floor and known-shape modes."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from direg3d.train.evaluate import rows_of
from direg3d.train.metrics import (
    auc,
    errors_mm,
    hand_size,
    known_shape_correction,
    known_shape_prior_correction,
    procrustes_align,
    rotation_error_deg,
    scale_floor_mm,
    summarise,
)


def _hands(rng, n=8):
    """Random 21-keypoint skeletons about 0.4-0.6 m in front of the camera (metres)."""
    kps = rng.normal(scale=0.04, size=(n, 21, 3))
    kps[:, :, 2] += rng.uniform(0.4, 0.6, size=(n, 1))
    return kps


def test_procrustes_recovers_similarity(rng):
    gt = _hands(rng)
    rot = Rotation.random(len(gt), random_state=3).as_matrix()
    pred = 1.3 * np.einsum("nij,nkj->nki", rot, gt) + rng.normal(size=(len(gt), 1, 3))
    np.testing.assert_allclose(procrustes_align(pred, gt), gt, atol=1e-9)
    rep = summarise(pred, gt)
    assert rep["pa_mpjpe_mm"] < 1e-6 and rep["mkpe_mm"] > 10


def test_procrustes_parts_and_rotation_error(rng):
    gt = _hands(rng)
    rotvec = rng.normal(size=(len(gt), 3))
    rotvec *= (
        np.radians(rng.uniform(5, 120, (len(gt), 1))) / np.linalg.norm(rotvec, axis=1)[:, None]
    )
    rot = Rotation.from_rotvec(rotvec).as_matrix()
    c = gt.mean(1, keepdims=True)
    rotated = np.einsum("nij,nkj->nki", rot, gt - c) + c + 0.01
    np.testing.assert_allclose(procrustes_align(rotated, gt, scale=False), gt, atol=1e-9)
    np.testing.assert_allclose(
        rotation_error_deg(rotated, gt), np.degrees(np.linalg.norm(rotvec, axis=1))
    )
    scaled = 0.8 * (gt - c) + c - 0.02
    np.testing.assert_allclose(procrustes_align(scaled, gt, rotation=False), gt, atol=1e-9)
    # rotation alone cannot undo a scale, nor scale a rotation
    assert errors_mm(procrustes_align(scaled, gt, scale=False), gt).mean() > 1
    assert errors_mm(procrustes_align(rotated, gt, rotation=False), gt).mean() > 1
    assert rotation_error_deg(scaled, gt).max() < 1e-5


def test_auc_bounds(rng):
    assert auc(np.zeros(100)) == 1.0
    assert auc(np.full(100, 60.0)) == 0.0
    assert 0.45 < auc(rng.uniform(0, 50, 100000)) < 0.55


def test_scale_floor_and_known_shape_modes(rng):
    gt = _hands(rng)
    mean = float(hand_size(gt).mean())
    s = mean / hand_size(gt)
    oracle = gt * s[:, None, None]  # knows the hand in the image, assumes the mean size
    floor = scale_floor_mm(gt, mean)
    assert abs(floor - errors_mm(oracle, gt).mean()) < 1e-9 and floor > 0
    # with the true size both corrections undo the oracle's only error
    assert errors_mm(known_shape_correction(oracle, gt), gt).max() < 1e-9
    assert errors_mm(known_shape_prior_correction(oracle, gt, mean), gt).max() < 1e-9
    # a prediction with shortened bones: only the size-free prior correction keeps its depth
    short = oracle.copy()
    short[:, 1:] = oracle[:, :1] + 0.8 * (oracle[:, 1:] - oracle[:, :1])
    by_pred = errors_mm(known_shape_correction(short, gt)[:, 0], gt[:, 0]).mean()
    by_prior = errors_mm(known_shape_prior_correction(short, gt, mean)[:, 0], gt[:, 0]).mean()
    assert by_prior < 1e-6 < by_pred


def test_rows_of_finds_predictions_of_a_crop_subset():
    crops = np.array([7, 2, 9, 4])  # the order run_predictor predicted them in
    np.testing.assert_array_equal(rows_of(crops, np.array([4, 7, 7, 9])), [3, 0, 0, 2])
    with pytest.raises(ValueError, match="wanted.*\\[5\\]"):
        rows_of(crops, np.array([2, 5]))
