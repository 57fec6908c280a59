"""The side check (``runtime/side_check.py``): its features, its weights file, which candidates
it moves and how, and the shipped one on rendered hands of both sides."""

import json

import numpy as np
import pytest

from direg3d.detector.decode import Candidates
from direg3d.geometry import default_rig
from direg3d.geometry.ray_fusion import crop_rays
from direg3d.geometry.views import prepare_views
from direg3d.runtime.side_check import (
    SIDE_FEATURES,
    HandSideCheck,
    SideCheckOptions,
    SideCheckWeights,
    side_features,
)


def _views(n: int = 2):
    rig = default_rig()
    cams = [rc.camera for rc in rig]
    boxes = np.array([[250.0, 180.0, 350.0, 280.0]] * n)
    return prepare_views(
        cams, np.zeros(n, int), boxes, np.zeros(n, bool), rig_rotations=rig.rotations
    )


def test_features_see_3d_keypoints_leave_their_rays(rng):
    v = _views(2)
    k2 = rng.uniform(20, 108, (2, 21, 2))
    rays = crop_rays(k2, v.metadata)
    depth = rng.uniform(0.3, 0.5, (2, 21, 1))
    kp = rays * depth
    kp[1] += rng.normal(0, 0.01, (21, 3))  # the second crop's 3D keypoints off their rays
    out = {
        "keypoints": kp,
        "logvar": np.full((2, 21), -7.0),
        "keypoints_2d": k2,
        "keypoints_2d_spread": np.full((2, 21), 3.0),
    }
    f = side_features(out, v.metadata)
    assert f.shape == (2, len(SIDE_FEATURES))
    raw, centred = (
        SIDE_FEATURES.index("log_ray_residual"),
        SIDE_FEATURES.index("log_ray_residual_centred"),
    )
    assert f[0, raw] < np.log(1e-5) and f[1, raw] > np.log(1e-3)
    assert f[0, centred] < np.log(1e-5)
    np.testing.assert_allclose(f[:, SIDE_FEATURES.index("log_spread_mean")], np.log(3.0))
    np.testing.assert_allclose(f[:, SIDE_FEATURES.index("logvar_mean")], -7.0)
    # a turn common to every keypoint's direction is left out of the centred residual
    turned = dict(out, keypoints=(rays + np.array([0.004, 0.0, 0.0])) * depth)
    g = side_features(turned, v.metadata)
    assert g[0, raw] > np.log(1e-3) and g[0, centred] < g[0, raw] - 1.0


def test_weights_round_trip_and_refuse_bad_files(tmp_path):
    w = SideCheckWeights(0.5, (1.0, 2.0, 0.0, -1.0, 0.5), 0.1, ("abc",), "test")
    w.save(tmp_path / "w.json")
    assert SideCheckWeights.load(tmp_path / "w.json") == w
    assert json.loads((tmp_path / "w.json").read_text())["feature_names"] == list(SIDE_FEATURES)
    with pytest.raises(ValueError, match="features: expected 5"):
        SideCheckWeights(0.5, (1.0,), 0.0)
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="bad.json: not readable"):
        SideCheckWeights.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="max_per_view"):
        SideCheckOptions(max_per_view=0)


class _MirrorLovingModel:
    """A stand-in for ``ModelSession`` that is sure of every crop run as a left hand (odd rows
    of the side check's batches: its heatmaps are tight) and unsure of it as a right one."""

    output_names = ["keypoints", "logvar", "keypoints_2d", "keypoints_2d_spread"]

    class contract:  # noqa: N801 (the attributes the side check reads)
        max_crops, crop_size, stereo_dim = 4, 128, 12

    def __init__(self):
        self.crops_seen = 0

    def run(self, crops, meta, pairs, stereo):
        n = crops.shape[0]
        self.crops_seen += n
        k2 = np.tile(np.linspace(30, 90, 21)[:, None], (n, 1, 2))
        spread = np.where(np.arange(n)[:, None] % 2 == 1, 2.0, 8.0) * np.ones((n, 21))
        rays = crop_rays(k2, meta.astype(np.float64))
        return {
            "keypoints": rays * 0.4,
            "logvar": np.zeros((n, 21)),
            "keypoints_2d": k2,
            "keypoints_2d_spread": spread,
        }


def test_refine_moves_the_checked_candidates_only():
    rig = default_rig()
    model = _MirrorLovingModel()
    w = SideCheckWeights(1.0, (0.0, 1.0, 0.0, 0.0, 0.0), 0.0)  # log spread alone
    check = HandSideCheck(model, w, SideCheckOptions(floor=0.3, max_per_view=2))
    box = np.array([[250.0, 180.0, 350.0, 280.0], [400, 200, 460, 260], [100, 100, 150, 150]])
    cands = [
        Candidates(np.array([0.9, 0.5, 0.2]), np.array([0.2, 0.2, 0.2]), box),
        Candidates(np.array([0.8]), np.array([0.3]), box[:1]),
    ]
    images = [np.zeros((480, 640), np.uint8)] * 2
    known = [[], [box[0] + 2.0]]  # camera 1's candidate is a tracked hand
    out = check.refine(images, [rc.camera for rc in rig], rig.rotations, cands, known)
    # right minus left log spread = log 4: the prior's logit plus 1.386
    expected = 1.0 / (1.0 + np.exp(-(np.log(0.2 / 0.8) + np.log(4.0))))
    np.testing.assert_allclose(out[0].p_left[:2], expected)
    assert out[0].p_left[2] == 0.2  # under the floor
    assert out[1].p_left[0] == 0.3  # over a known box
    assert model.crops_seen == 4  # two candidates, each both ways, one run
    np.testing.assert_array_equal(out[0].score, cands[0].score)


def test_a_model_without_the_2d_head_is_refused():
    class NoHead(_MirrorLovingModel):
        output_names = ["keypoints", "logvar"]

    with pytest.raises(ValueError, match="no 2D head"):
        HandSideCheck(NoHead(), SideCheckWeights(1.0, (0.0,) * 5, 0.0))


def test_weights_of_another_model_warn(tmp_path):
    path = tmp_path / "m.onnx"
    path.write_bytes(b"not this one")
    w = SideCheckWeights(1.0, (0.0,) * 5, 0.0, ("0" * 64,))
    with pytest.warns(UserWarning, match="refit"):
        HandSideCheck(_MirrorLovingModel(), w, model_path=path)


@pytest.fixture(scope="module")
def shipped_check():
    from direg3d.assets import DEFAULT_INT8, shipped_side_check
    from direg3d.runtime.session import ModelSession

    if shipped_side_check() is None or not DEFAULT_INT8.is_file():
        pytest.skip("no shipped side check")
    model = ModelSession(DEFAULT_INT8, 2)
    return HandSideCheck(
        model, SideCheckWeights.load(shipped_side_check()), model_path=DEFAULT_INT8
    )


def test_the_shipped_side_check_tells_rendered_right_hands_from_left_ones(shipped_check):
    """Hands rendered through the default rig, half or more of their keypoints in view, at
    simulated detector boxes: the hand model's evidence alone (no detector logit) names the side of most (0.85-0.89 of all matched
    candidates on held-out frames, occluded ones included)."""
    from direg3d.handmodel import HandModel
    from direg3d.synth.dataset import SynthConfig, make_frame
    from direg3d.synth.scene import SceneOptions

    rig = default_rig()
    config = SynthConfig(rigs=(rig,), scene=SceneOptions(hand_count_p=(0.0, 0.5, 0.5)))
    rng = np.random.default_rng(5)
    right = total = 0
    for _ in range(48):
        fr = make_frame(rng, HandModel.default(), config)
        for c in fr.crops:
            if np.mean(c["visibility"]) < 0.5:
                continue
            k = c["camera"]
            feats = shipped_check.features(
                [v.image for v in fr.views],
                [rc.camera for rc in rig],
                rig.rotations,
                np.array([k]),
                np.asarray(c["box"])[None],
            )
            left = shipped_check.evidence(feats)[0] > 0
            right += left == (fr.scene.hands[c["hand"]].side == "left")
            total += 1
    assert total >= 30
    assert right / total >= 0.8, (right, total)


def test_a_candidate_past_the_lens_gets_no_evidence():
    rig = default_rig()
    model = _MirrorLovingModel()
    check = HandSideCheck(model, SideCheckWeights(1.0, (0.0, 1.0, 0.0, 0.0, 0.0), 0.0))
    cam = rig.cameras[0].camera
    far = np.array([[-400.0, -400.0, -300.0, -300.0]])  # centre far outside the image circle
    assert not cam.in_lens(0.5 * (far[0, :2] + far[0, 2:]))
    cands = [
        Candidates(np.array([0.9]), np.array([0.3]), far),
        Candidates(np.zeros(0), np.zeros(0), np.zeros((0, 4))),
    ]
    images = [np.zeros((480, 640), np.uint8)] * 2
    out = check.refine(images, [rc.camera for rc in rig], rig.rotations, cands)
    np.testing.assert_allclose(out[0].p_left, [0.3])
    assert model.crops_seen == 0


def test_the_tracker_checks_new_hands_with_its_own_model_unless_told_not_to():
    from dataclasses import replace

    from direg3d.assets import shipped_side_check
    from direg3d.runtime import HandTracker, HandTrackerOptions

    if shipped_side_check() is None:
        pytest.skip("no shipped side check")
    opts = HandTrackerOptions(warmup_runs=0)
    with HandTracker.create(opts) as tracker:
        assert tracker.detector.side_check is not None
        assert tracker.detector.side_check.model is tracker.model
    off = replace(opts, detector=replace(opts.detector, side_check=False))
    with HandTracker.create(off) as tracker:
        assert tracker.detector.side_check is None
