"""HandTracker (issue 7): against the torch model, mirroring, stereo, bad input, budget."""

from dataclasses import replace

import numpy as np
import pytest

from direg3d.geometry import Rig, default_rig
from direg3d.runtime import (
    BudgetSettings,
    Detection,
    HandTracker,
    HandTrackerOptions,
    LatencyBudget,
    MonoScaleCalibration,
    MonoScaleSettings,
    OneEuroFilter,
    OneEuroSettings,
)


@pytest.fixture(scope="module")
def setup(small_export):
    from direg3d.handmodel import HandModel
    from direg3d.synth.dataset import SynthConfig, make_frame

    rig = default_rig()
    model = HandModel.default()
    rng = np.random.default_rng(7)
    # a frame where both hands are seen by both cameras
    for _ in range(50):
        fr = make_frame(rng, model, SynthConfig(rigs=(rig,)))
        cams = {(c["camera"], c["side"]) for c in fr.crops}
        if len(cams) == 4:
            break
    frames = {rc.name: v.image for rc, v in zip(rig, fr.views, strict=True)}
    dets = [
        Detection(rig.names[c["camera"]], ("right", "left")[c["side"]], tuple(c["box"]), 0.9)
        for c in fr.crops
    ]
    return {"rig": rig, "frames": frames, "dets": dets, "frame": fr, **small_export}


def make(setup, path="fp32", **kw):
    opts = HandTrackerOptions(
        model_path=setup[path],
        rig=setup["rig"],
        min_confidence=0.0,
        warmup_runs=1,
        **{"filter": OneEuroSettings(enabled=False), **kw},
    )
    return HandTracker.create(opts)


def _torch_outputs(setup):
    """The tracker's crops of the setup frame (by score) through the torch graph, mono only."""
    import torch

    from direg3d.contract import output_names
    from direg3d.export.graph import InferenceGraph
    from direg3d.geometry.views import prepare_views, warp_crops

    rig = setup["rig"]
    dets = sorted(setup["dets"], key=lambda d: -d.score)
    idx = np.array([rig.index(d.camera) for d in dets])
    views = prepare_views(
        [rc.camera for rc in rig],
        idx,
        np.array([d.box for d in dets]),
        np.array([d.side == "left" for d in dets]),
        rig_rotations=rig.rotations,
    )
    crops = warp_crops(
        [setup["frames"][n] for n in rig.names],
        idx,
        views.affines,
        np.zeros((len(dets), 128, 128), np.uint8),
    )
    graph = InferenceGraph(setup["net"], setup["norm"]).eval()
    with torch.no_grad():
        out = graph(
            torch.as_tensor(crops[:, None]),
            torch.as_tensor(views.metadata, dtype=torch.float32),
            torch.zeros(0, 2, dtype=torch.long),
            torch.zeros(0, 12),
        )
    names = output_names(keypoints_2d=setup["net"].config.keypoints_2d)
    return dets, idx, views, {k: v.numpy() for k, v in zip(names, out, strict=True)}


def _to_rig(setup, kv, side, k, rotation):
    r = setup["rig"].cameras[k].T_rig_cam
    to_cam = rotation.T
    if side == "left":
        to_cam = np.diag([-1.0, 1, 1]) @ to_cam
    return kv @ (r[:3, :3] @ to_cam).T + r[:3, 3]


def test_fused_mono_results_match_torch_outputs_fused_in_numpy(setup):
    from direg3d.geometry.ray_fusion import RayFusionSettings, fuse_crops, ray_views

    dets, idx, views, out = _torch_outputs(setup)
    assert "keypoints_2d" in out
    meta = views.metadata.astype(np.float32)
    rays = ray_views(out["keypoints_2d"], out["keypoints_2d_spread"], meta, RayFusionSettings())
    fused = fuse_crops(out["keypoints"], out["logvar"], rays)
    with make(setup, budget=BudgetSettings(window=10, hold=1)) as tracker:
        tracker.budget.level = 1  # no stereo: each hand from its best view
        mono = tracker.track(setup["frames"], setup["dets"], 0.0)
    for h in mono.hands:
        i = next(j for j, d in enumerate(dets) if d.side == h.side and d.camera == h.views[0])
        ref = _to_rig(setup, fused[i], h.side, idx[i], views.rotations[i])
        assert np.abs(h.keypoints - ref).max() < 1e-4
        raw = _to_rig(setup, out["keypoints"][i], h.side, idx[i], views.rotations[i])
        assert np.abs(h.keypoints - raw).max() > 1e-6  # the fusion moved them


def test_matches_torch_model_on_same_crops(setup):
    from direg3d.geometry.ray_fusion import RayFusionSettings

    with make(setup) as tracker:
        res = tracker.track(setup["frames"], setup["dets"], 0.0)
    assert len(res.hands) == 2 and all(h.stereo for h in res.hands)
    # the same crops through the torch graph; the 3D heads alone (no ray fusion)
    dets, idx, views, out = _torch_outputs(setup)
    off = RayFusionSettings(enabled=False)
    with make(setup, budget=BudgetSettings(window=10, hold=1), ray_fusion=off) as tracker:
        tracker.budget.level = 1  # no stereo: each hand from its best view
        mono = tracker.track(setup["frames"], setup["dets"], 0.0)
    for h in mono.hands:
        i = next(j for j, d in enumerate(dets) if d.side == h.side and d.camera == h.views[0])
        ref = _to_rig(setup, out["keypoints"][i], h.side, idx[i], views.rotations[i])
        assert np.abs(h.keypoints - ref).max() < 1e-4


def test_int8_tracker_close_to_fp32(setup):
    with make(setup, "fp32") as a, make(setup, "int8") as b:
        ra, rb = (
            a.track(setup["frames"], setup["dets"], 0.0),
            b.track(setup["frames"], setup["dets"], 0.0),
        )
    for ha in ra.hands:
        hb = rb.hand(ha.side)
        assert hb is not None
        assert 1000 * np.linalg.norm(ha.keypoints - hb.keypoints, axis=1).mean() < 15.0


def test_left_right_mirroring_consistency(setup):
    """A left-hand detection of the mirrored image gives the mirror of the right-hand result."""
    rig = default_rig()
    cam = rig["left"].camera
    img = setup["frames"]["left"]
    from direg3d.geometry import mirror_image

    det = next(d for d in setup["dets"] if d.camera == "left" and d.side == "right")
    x0, y0, x1, y1 = det.box
    mdet = Detection("left", "left", (2 * cam.cx - x1, y0, 2 * cam.cx - x0, y1), 0.9)
    with make(setup) as tracker:
        r = tracker.track({"left": img}, [det], 0.0).hand("right")
        tracker.reset()
        l_ = tracker.track({"left": mirror_image(img, cam.cx)}, [mdet], 0.0).hand("left")
    # mirrored in the left camera's frame: x -> -x
    t = rig["left"].T_rig_cam
    rc = (r.keypoints - t[:3, 3]) @ t[:3, :3]
    lc = (l_.keypoints - t[:3, 3]) @ t[:3, :3]
    np.testing.assert_allclose(lc * [-1, 1, 1], rc, atol=2e-3)


def test_stereo_path_when_both_views_see_a_hand(setup):
    with make(setup, detection_free=False) as tracker:
        res = tracker.track(setup["frames"], setup["dets"], 0.0)
        assert {h.views for h in res.hands} == {("left", "right")}
        one_view = [d for d in setup["dets"] if d.camera == "left"]
        res1 = tracker.track(setup["frames"], one_view, 0.1)
    assert all(not h.stereo for h in res1.hands)


def test_calibrated_hand_size_scales_mono_about_camera(setup):
    """hand_size_m: mono hands scaled about their camera centre by size / mean; stereo unchanged."""
    from direg3d.handmodel import HandModel

    mean = HandModel.default().mean_hand_size()
    one_view = [d for d in setup["dets"] if d.camera == "left"]
    with (
        make(setup, detection_free=False) as a,
        make(setup, detection_free=False, hand_size_m=1.1 * mean) as b,
    ):
        ra, rb = a.track(setup["frames"], one_view, 0.0), b.track(setup["frames"], one_view, 0.0)
        sa, sb = (
            a.track(setup["frames"], setup["dets"], 0.1),
            b.track(setup["frames"], setup["dets"], 0.1),
        )
    centre = setup["rig"]["left"].T_rig_cam[:3, 3]
    assert ra.hands
    for ha in ra.hands:
        hb = rb.hand(ha.side)
        np.testing.assert_allclose(hb.keypoints - centre, 1.1 * (ha.keypoints - centre), atol=1e-6)
    for ha in sa.hands:
        np.testing.assert_allclose(sb.hand(ha.side).keypoints, ha.keypoints, atol=1e-6)
    with pytest.raises(ValueError, match="hand_size_m"):
        HandTrackerOptions(model_path=setup["fp32"], hand_size_m=83.0)


def test_mono_scale_learnt_from_stereo_frames(setup):
    """Stereo frames teach the tracker each side's mono -> metric scale (least squares about each
    view's camera centre, median of the logs); later mono results are scaled by it about their
    camera centre, stereo ones never; hand_size_m, where given, wins."""
    loose = MonoScaleSettings(min_samples=4, max_log_ratio=5.0)  # random weights: any ratio
    left = [d for d in setup["dets"] if d.camera == "left"]
    right = [d for d in setup["dets"] if d.camera == "right"]
    rig = setup["rig"]
    with (
        make(setup, detection_free=False, mono_scale=loose) as c,
        make(setup, detection_free=False, mono_scale=MonoScaleSettings(enabled=False)) as r,
    ):
        assert c.mono_scale("right") is None  # nothing learnt yet
        stereo_c = [c.track(setup["frames"], setup["dets"], t) for t in (0.0, 0.1)]
        empty = c.track(setup["frames"], [], 0.2)  # drops the tracks (and their filters)
        assert not empty.hands
        mono_c = c.track(setup["frames"], left, 0.3)
        stereo_r = r.track(setup["frames"], setup["dets"], 0.0)
        mono_left = r.track(setup["frames"], left, 0.1)
        mono_right = r.track(setup["frames"], right, 0.2)
    for hand in stereo_c[1].hands:
        np.testing.assert_allclose(hand.keypoints, stereo_r.hand(hand.side).keypoints, atol=1e-6)
        assert hand.mono_scale == 1.0
    assert mono_c.hands
    for hand in mono_c.hands:
        # the expected scale from the reference tracker's results, in the rig frame (a rotation
        # of each virtual frame about the same centre, so the same least-squares scale)
        p = stereo_r.hand(hand.side).keypoints
        logs = []
        for name, mono in (("left", mono_left), ("right", mono_right)):
            o = rig[name].T_rig_cam[:3, 3]
            m = mono.hand(hand.side).keypoints - o
            logs.append(np.log(float((m * (p - o)).sum() / (m * m).sum())))
        want = float(np.exp(np.mean(logs)))  # median of [a, a, b, b]
        assert c.mono_scale(hand.side) == pytest.approx(want, rel=1e-4)
        assert hand.mono_scale == pytest.approx(want, rel=1e-4)
        o = rig["left"].T_rig_cam[:3, 3]
        np.testing.assert_allclose(
            hand.keypoints - o, want * (mono_left.hand(hand.side).keypoints - o), atol=1e-5
        )
    from direg3d.handmodel import HandModel

    fixed = 1.05
    size = fixed * HandModel.default().mean_hand_size()
    with make(setup, detection_free=False, mono_scale=loose, hand_size_m=size) as h:
        h.track(setup["frames"], setup["dets"], 0.0)
        h.track(setup["frames"], setup["dets"], 0.1)
        assert h.mono_scale("left") == pytest.approx(fixed)
        assert h.scale_calibration.samples("left") == 4  # learnt, but the user's size wins
    with pytest.raises(ValueError, match="side: expected 'left' or 'right', got 'both'"):
        h.mono_scale("both")


def test_mono_scale_calibration_median_outliers_and_fallback():
    rng = np.random.default_rng(0)
    mono = rng.normal(0, 0.03, (21, 3)) + [0.0, 0.0, 0.45]
    cal = MonoScaleCalibration(MonoScaleSettings(min_samples=5, max_log_ratio=0.3))
    for _ in range(4):
        assert cal.add("right", mono, 1.08 * mono)
        assert cal.scale("right") is None  # fewer than min_samples
    assert not cal.add("right", mono, 1.5 * mono)  # |log 1.5| = 0.41 > 0.3: a broken result
    assert not cal.add("right", np.zeros((21, 3)), mono)
    assert cal.add("right", mono, 1.10 * mono + 1e-4)
    assert cal.samples("right") == 5
    assert cal.scale("right") == pytest.approx(1.08, rel=1e-3)  # the median, not the mean
    assert cal.scale("left") == pytest.approx(1.08, rel=1e-3)  # borrows the other hand's
    for _ in range(5):
        cal.add("left", mono, 0.95 * mono)
    assert cal.scale("left") == pytest.approx(0.95) and cal.scale("right") == pytest.approx(1.08)
    cal.reset()
    assert cal.scale("right") is None and cal.samples("left") == 0
    off = MonoScaleCalibration(MonoScaleSettings(enabled=False, min_samples=1))
    off.add("right", mono, mono)
    assert off.scale("right") is None
    for kw, match in (
        ({"window": 0}, "window: expected >= 1"),
        ({"min_samples": 20, "window": 10}, r"min_samples: expected in \[1, window=10\], got 20"),
        ({"max_log_ratio": 0.0}, "max_log_ratio: expected > 0"),
    ):
        with pytest.raises(ValueError, match=match):
            MonoScaleSettings(**kw)


def test_more_than_four_and_no_detections(setup):
    with make(setup, detection_free=False) as tracker:
        extra = setup["dets"] + [Detection("left", "right", (10.0, 10.0, 90.0, 90.0), 0.1)]
        res = tracker.track(setup["frames"], extra, 0.0)
        assert any("duplicate" in s for s in res.skipped)
        empty = tracker.track(setup["frames"], [], 0.1)
        assert empty.hands == () and empty.timings.inference_ms == 0


@pytest.mark.parametrize(
    "frames, match",
    [
        ({"left": np.zeros((480, 640), np.float32)}, "frames\\['left'\\]: expected a uint8"),
        ({"left": np.zeros((240, 320), np.uint8)}, "expected shape \\(480, 640\\)"),
        ({"middle": np.zeros((480, 640), np.uint8)}, "unknown camera 'middle'"),
    ],
)
def test_bad_frames_raise_and_tracker_survives(setup, frames, match):
    with make(setup) as tracker:
        with pytest.raises(ValueError, match=match):
            tracker.track(frames, setup["dets"], 0.0)
        assert len(tracker.track(setup["frames"], setup["dets"], 0.1).hands) == 2


def test_bad_detections_skipped(setup):
    bad = [
        Detection("left", "right", (np.nan, 0, 10, 10), 0.9),
        Detection("left", "right", (50, 50, 40, 80), 0.9),
        Detection("right", "left", (700, 500, 800, 600), 0.9),
    ]
    with make(setup, detection_free=False) as tracker:
        res = tracker.track(setup["frames"], bad, 0.0)
        assert res.hands == () and len(res.skipped) == 3
        assert (
            "finite" in res.skipped[0]
            and "degenerate" in res.skipped[1]
            and "off the image" in res.skipped[2]
        )
        with pytest.raises(ValueError, match="detections\\[0\\].camera: unknown camera"):
            tracker.track(setup["frames"], [Detection("top", "right", (0, 0, 10, 10))], 0.0)
        with pytest.raises(ValueError, match="side"):
            tracker.track(setup["frames"], [Detection("left", "up", (0, 0, 10, 10))], 0.0)
        assert len(tracker.track(setup["frames"], setup["dets"], 0.2).hands) == 2


def test_box_centred_past_the_lens_skips_that_box_only(setup):
    """A box that reaches into the image but centres past the lens' valid angle has no virtual
    camera: that detection is skipped, the frame's other hands are still tracked."""
    rim = Detection("left", "right", (-3000.0, -3000.0, 10.0, 10.0), 0.99)
    others = [d for d in setup["dets"] if (d.camera, d.side) != ("left", "right")]
    with make(setup, detection_free=False) as tracker:
        res = tracker.track(setup["frames"], [rim, *others], 0.0)
        assert len(res.skipped) == 1 and "valid angle" in res.skipped[0]
        assert res.skipped[0].startswith("detections[0] (left, right)")
        assert len(res.hands) == 2  # the right hand is still seen by the right camera


def test_detection_free_tracking(setup):
    with make(setup) as tracker:
        tracker.track(setup["frames"], setup["dets"], 0.0)
        res = tracker.track(setup["frames"], [], 1 / 30)
    assert len(res.hands) == 2 and not any(h.from_detection for h in res.hands)


def test_options_rejected_at_creation(setup):
    with pytest.raises(ValueError, match="threads"):
        HandTrackerOptions(model_path=setup["fp32"], threads=0)
    with pytest.raises(ValueError, match="min_confidence"):
        HandTrackerOptions(model_path=setup["fp32"], min_confidence=1.5)
    with pytest.raises(ValueError, match="model_path: no such file"):
        HandTracker.create(model_path=setup["root"] / "nope.onnx")
    with pytest.raises(ValueError, match="either an options object or keyword"):
        HandTracker.create(HandTrackerOptions(model_path=setup["fp32"]), threads=2)
    rig = default_rig()
    three = Rig((*rig.cameras, replace(rig["left"], name="side")))
    with pytest.raises(ValueError, match=r"at most two views.*rig.subset"):
        HandTrackerOptions(model_path=setup["fp32"], rig=three)
    assert HandTrackerOptions(model_path=setup["fp32"], rig=three.subset(("left", "side")))


def test_budget_sheds_and_recovers():
    b = LatencyBudget(BudgetSettings(budget_ms=5.0, window=30, hold=30))
    with pytest.warns(RuntimeWarning, match=r"over budget_ms 5, so the tracker sheds"):
        for _ in range(40):
            b.update(8.0, True)
    assert b.level == 1
    for _ in range(40):
        b.update(8.0, True)
    assert b.level == 2
    for _ in range(80):
        b.update(1.0, True)
    assert b.level == 0


def test_budget_judges_a_full_window_so_one_slow_frame_does_not_shed():
    b = LatencyBudget(BudgetSettings())  # 9 ms, 120 frames
    b.update(20.0, True)  # a frame that started a track
    for _ in range(200):
        b.update(8.0, True)
    assert b.level == 0
    b = LatencyBudget(BudgetSettings())
    with pytest.warns(RuntimeWarning):
        for i in range(120):
            b.update(10.0, True)
            assert b.level == (1 if i == 119 else 0)  # judged once the window is full


def test_a_frame_reports_the_shed_level_it_ran_at(setup):
    budget = BudgetSettings(budget_ms=1e-3, window=10, hold=10)  # over budget on every frame
    with make(setup, budget=budget) as tracker:
        with pytest.warns(RuntimeWarning, match="sheds work"):
            levels = [
                tracker.track(setup["frames"], setup["dets"], i / 30).timings.shed_level
                for i in range(12)
            ]
    # the 10th frame fills the window and raises the level: the 11th is the first shed one
    assert levels == [0] * 10 + [1, 1]


def test_one_euro_smooths_jitter_and_follows_motion():
    rng = np.random.default_rng(0)
    f = OneEuroFilter(OneEuroSettings())
    still = [f(np.array([0.1, 0.2, 0.3]) + rng.normal(0, 0.002, 3), t / 60) for t in range(120)]
    assert np.std(np.array(still)[60:], axis=0).max() < 0.001
    f.reset()
    moving = [f(np.array([t / 60 * 1.0, 0, 0]), t / 60) for t in range(120)]
    assert abs(moving[-1][0] - 119 / 60) < 0.02  # 1 m/s: lag under 2 cm


# ---------------------------------------------------------------------- no input poisons it
def test_bad_timestamps_raise_and_leave_the_tracker_as_it_was(setup):
    opts = {"filter": OneEuroSettings()}
    with make(setup, **opts) as fresh, make(setup, **opts) as tracker:
        tracker.track(setup["frames"], setup["dets"], 0.0)
        fresh.track(setup["frames"], setup["dets"], 0.0)
        for bad in (float("nan"), float("inf"), -1.0, "0.1", True):
            with pytest.raises(ValueError, match="timestamp"):
                tracker.track(setup["frames"], setup["dets"], bad)
        a = tracker.track(setup["frames"], setup["dets"], 1 / 30)
        b = fresh.track(setup["frames"], setup["dets"], 1 / 30)
        assert len(a.hands) == len(b.hands) > 0
        for ha, hb in zip(a.hands, b.hands, strict=True):
            np.testing.assert_array_equal(ha.keypoints, hb.keypoints)
            assert np.isfinite(ha.keypoints).all()


def test_no_timestamp_means_the_monotonic_clock_at_the_call(setup):
    import time

    with make(setup) as tracker:
        before = time.monotonic()
        first = tracker.track(setup["frames"], setup["dets"])
        second = tracker.track(setup["frames"], setup["dets"])
        assert before <= first.timestamp <= second.timestamp <= time.monotonic()
        assert len(second.hands) > 0
        with pytest.raises(ValueError, match="previous frame"):  # another clock, gone back
            tracker.track(setup["frames"], setup["dets"], 0.0)


def test_editing_a_result_does_not_move_the_track(setup):
    with make(setup) as tracker, make(setup) as ref:
        r = tracker.track(setup["frames"], setup["dets"], 0.0)
        ref.track(setup["frames"], setup["dets"], 0.0)
        for h in r.hands:
            with pytest.raises(ValueError):
                h.keypoints += 0.25  # read-only
        # the next frame without detections: boxes predicted from the previous hands
        a = tracker.track(setup["frames"], [], 0.1)
        b = ref.track(setup["frames"], [], 0.1)
        for ha, hb in zip(a.hands, b.hands, strict=True):
            np.testing.assert_array_equal(ha.keypoints, hb.keypoints)


def test_one_tracker_entered_from_two_threads_raises_never_wrong(setup):
    import threading

    with make(setup) as tracker, make(setup) as ref:
        expected = ref.track(setup["frames"], setup["dets"], 0.0)
        errors, results = [], []

        def work(offset):
            for i in range(12):
                try:
                    results.append(tracker.track(setup["frames"], setup["dets"], offset + 0.0 * i))
                except RuntimeError as exc:
                    errors.append(str(exc))

        threads = [threading.Thread(target=work, args=(0.0,)) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert results, "some calls ran"
        assert all("another" in e for e in errors)
        for r in results:  # whatever ran, ran whole: same frame, same result
            for h, e in zip(r.hands, expected.hands, strict=True):
                np.testing.assert_allclose(h.keypoints, e.keypoints, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"tracking_padding": 0.0}, "tracking_padding"),
        ({"tracking_padding": float("nan")}, "tracking_padding"),
        ({"tracking_crop_scale": 0.9}, "tracking_crop_scale"),
        ({"tracking_crop_scale": float("nan")}, "tracking_crop_scale"),
        ({"stereo_scale_gate": 0.0}, "stereo_scale_gate"),
        ({"stereo_scale_gate": float("nan")}, "stereo_scale_gate"),
        ({"max_distance_m": -1.0}, "max_distance_m"),
        ({"warmup_runs": -1}, "warmup_runs"),
        ({"threads": 2.5}, "threads"),
    ],
)
def test_bad_options_fail_at_creation_naming_them(setup, kwargs, name):
    with pytest.raises(ValueError, match=name):
        HandTrackerOptions(model_path=setup["fp32"], rig=setup["rig"], **kwargs)


def test_bad_settings_and_detections_name_the_argument():
    with pytest.raises(ValueError, match="beta"):
        OneEuroSettings(beta=float("nan"))
    with pytest.raises(ValueError, match="hold"):
        BudgetSettings(hold=0)
    for kwargs, name in (
        ({"score": 1.5}, "score"),
        ({"score": None}, "score"),
        ({"score": "high"}, "score"),
        ({"box": None}, "box"),
        ({"box": (1, 2, 3)}, "box"),
        ({"side": "middle"}, "side"),
    ):
        args = {"camera": "left", "side": "right", "box": (0, 0, 10, 10), "score": 0.5} | kwargs
        with pytest.raises(ValueError, match=name):
            Detection(**args)


def test_skips_are_typed_and_a_refused_box_skips_alone(setup, monkeypatch):
    from direg3d.runtime import tracker as tracker_module
    from direg3d.runtime.results import Handedness, Skip, SkipReason

    assert Handedness.LEFT == "left" and Handedness("right") is Handedness.RIGHT
    bad = [Detection("left", "right", (50, 50, 40, 80), 0.9)]
    with make(setup, detection_free=False) as tracker:
        res = tracker.track(setup["frames"], bad + list(setup["dets"]), 0.0)
        skip = res.skipped[0]
        assert isinstance(skip, Skip) and skip.reason is SkipReason.DEGENERATE_BOX
        assert (skip.detection, skip.camera, skip.side) == (0, "left", "right")
        # a box prepare_views refuses (here: every left-hand box) is skipped alone
        real = tracker_module.prepare_views

        def refuse_left(cameras, idx, boxes, mirror, *a, **k):
            if np.asarray(mirror).any():
                raise ValueError("boxes[0]: centre lies outside the lens' valid angle")
            return real(cameras, idx, boxes, mirror, *a, **k)

        monkeypatch.setattr(tracker_module, "prepare_views", refuse_left)
        res = tracker.track(setup["frames"], setup["dets"], 0.1)
        assert [h.side for h in res.hands] == ["right"]
        assert {s.reason for s in res.skipped} == {SkipReason.OUTSIDE_LENS}
        assert all(s.side == "left" for s in res.skipped)


def test_filtered_mesh_and_rotation_follow_the_filtered_skeleton(setup):
    """With the One Euro filter on, the mesh and the hand rotation move with the filtered
    keypoints (one rigid motion), so mesh and skeleton agree as they do unfiltered."""
    moved = {k: np.roll(v, 24, axis=1) for k, v in setup["frames"].items()}
    dets2 = [
        Detection(d.camera, d.side, (d.box[0] + 24, d.box[1], d.box[2] + 24, d.box[3]), d.score)
        for d in setup["dets"]
    ]
    with make(setup, filter=OneEuroSettings()) as on, make(setup) as off:
        for t, frames, dets in ((0.0, setup["frames"], setup["dets"]), (1 / 30, moved, dets2)):
            a = on.track(frames, dets, t)
            b = off.track(frames, dets, t)
        for ha, hb in zip(a.hands, b.hands, strict=True):
            assert np.abs(ha.keypoints - hb.keypoints).max() > 1e-4  # the filter acted
            off_a = ha.vertices.mean(0) - ha.keypoints.mean(0)
            off_b = hb.vertices.mean(0) - hb.keypoints.mean(0)
            np.testing.assert_allclose(np.linalg.norm(off_a), np.linalg.norm(off_b), atol=1e-9)
            # the mesh's shape is the unfiltered one's, moved rigidly
            da = np.linalg.norm(ha.vertices[:, None] - ha.vertices[None, :50], axis=-1)
            db = np.linalg.norm(hb.vertices[:, None] - hb.vertices[None, :50], axis=-1)
            np.testing.assert_allclose(da, db, atol=1e-9)
            r = ha.global_rotation
            np.testing.assert_allclose(abs(np.linalg.det(r)), 1.0, atol=1e-5)  # float32 output


def test_session_threads_spin_only_while_a_run_lasts():
    from direg3d.runtime.session import session_options

    opts = session_options(2)
    assert opts.intra_op_num_threads == 2 and opts.inter_op_num_threads == 1
    # spinning within a run (many small nodes), stopped at its end (docs/experiments.md)
    assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "1"
    assert opts.get_session_config_entry("session.force_spinning_stop") == "1"
