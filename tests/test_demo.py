"""direg3d-demo (the README's main job) on the shipped int8 model, kept short."""

import json

import cv2
import pytest

from direg3d.demo import DemoConfig, main, run
from direg3d.geometry import default_rig


@pytest.fixture(scope="module")
def two_sequences(tmp_path_factory):
    pytest.importorskip("numba")
    out = tmp_path_factory.mktemp("demo")
    return out, run(DemoConfig(out=out, frames=6, seed=5, strip=2, sequences=2))


def test_summary_counts_and_picture(two_sequences):
    out, s = two_sequences
    assert s["sequences"] == 2 and len(s["per_sequence"]) == 2
    assert [p["seed"] for p in s["per_sequence"]] == [5, 6]
    # a hand-frame is missed where a camera sees the hand and the tracker gives none of it
    assert s["boxes"] == "detector" and s["hands_tracked"] <= 2 * 2 * 6
    assert s["detector_stereo"] is True
    assert 0 <= s["hand_frames_missed"] <= s["hand_frames_visible"] <= 2 * 2 * 6
    # nearer the other true hand than its own: at most every tracked hand-frame, and not most
    assert 0 <= s["hand_frames_on_other_hand"] <= s["hands_tracked"] // 2
    assert s["hands_tracked"] > 0 and s["hand_frames_from_detector"] > 0
    det = s["detector"]
    assert det["frames_run"] >= 2 and 0 <= det["recall_iou50"] <= 1
    img = cv2.imread(s["picture"])
    assert img is not None and s["picture"] == str(out / "demo.png")
    # 2 strip rows of the first sequence, both views side by side, halved
    c = default_rig().cameras[0].camera
    assert img.shape[:2] == ((2 * c.height) // 2, (2 * c.width) // 2)
    # the shipped model tracks the demo's hands to centimetres, not metres
    assert 0 < s["mkpe_mm"] < 100
    assert s["latency_ms"]["p50"] > 0
    assert s["frames_shed"] == 0 and s["latency_budget_ms"] == 9.0  # 6 frames: never shed


def test_overall_mkpe_pools_the_sequences_and_first_matches_a_single_run(two_sequences, tmp_path):
    _, s = two_sequences
    one = run(DemoConfig(out=tmp_path, frames=6, seed=5, strip=2, sequences=1))
    assert "per_sequence" not in one
    # a fresh tracker per sequence: sequence 1 of 2 is the same as a run of its own
    assert one["mkpe_mm"] == pytest.approx(s["per_sequence"][0]["mkpe_mm"], abs=0.02)
    lo = min(p["mkpe_mm"] for p in s["per_sequence"])
    hi = max(p["mkpe_mm"] for p in s["per_sequence"])
    assert lo - 0.01 <= s["mkpe_mm"] <= hi + 0.01


def test_rejects_bad_sequence_count(tmp_path, capsys):
    with pytest.raises(ValueError, match="sequences: expected >= 1, got 0"):
        run(DemoConfig(out=tmp_path, frames=3, sequences=0))
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path), "--sequences", "0"])
    assert "--sequences: expected >= 1, got 0" in capsys.readouterr().err


def test_cli_prints_the_summary_as_json(tmp_path, capsys):
    pytest.importorskip("numba")
    main(
        ["--out", str(tmp_path), "--frames", "3", "--seed", "2", "--json", str(tmp_path / "s.json")]
    )
    s = json.loads(capsys.readouterr().out)
    assert s["frames"] == 3 and s["sequences"] == 1 and (tmp_path / "demo.png").exists()
    assert json.loads((tmp_path / "s.json").read_text()) == s
    for key in ("mkpe_mm", "mkpe_mono_mm", "mkpe_stereo_mm", "hand_frames_missed", "detector"):
        assert key in s


def test_no_detector_stereo_flag_reaches_the_tracker(tmp_path, capsys, monkeypatch):
    pytest.importorskip("numba")
    import direg3d.runtime.tracker as tracker_module

    seen = []
    real = tracker_module.HandDetector

    def recording(*args, **kwargs):
        det = real(*args, **kwargs)
        seen.append(det.stereo)
        return det

    monkeypatch.setattr(tracker_module, "HandDetector", recording)
    main(["--out", str(tmp_path), "--frames", "3", "--seed", "2", "--no-detector-stereo"])
    s = json.loads(capsys.readouterr().out)
    assert s["detector_stereo"] is False and s["detector"]["frames_run"] >= 1
    assert seen == [None]


def test_rig_flag_renders_and_tracks_through_that_rig(tmp_path, capsys):
    pytest.importorskip("numba")
    from pathlib import Path

    quest = Path(__file__).parent / "fixtures" / "quest3-like-rig-1280x1024.json"
    main(["--out", str(tmp_path), "--frames", "3", "--seed", "2", "--rig", str(quest)])
    s = json.loads(capsys.readouterr().out)
    assert s["rig"] == "quest3-like-1280x1024" and s["hands_tracked"] > 0
    img = cv2.imread(s["picture"])  # both 1280x1024 views side by side, halved
    assert img.shape[1] == 1280
    with pytest.raises(SystemExit, match="nope.json"):
        main(["--out", str(tmp_path), "--frames", "3", "--rig", str(tmp_path / "nope.json")])


def test_simulated_boxes_leave_the_detector_off(tmp_path):
    pytest.importorskip("numba")
    s = run(DemoConfig(out=tmp_path, frames=4, seed=5, strip=2, boxes="simulated"))
    assert s["boxes"] == "simulated" and s["detector"] is None
    assert s["hand_frames_from_detector"] == 0 and s["hands_tracked"] > 0


def test_mono_from_withholds_the_second_camera_and_mono_scale_only_moves_mono(tmp_path):
    """--mono-from 0.5: the second half of the sequence is tracked mono; the online mono scale
    learnt in the first half changes only the mono hand-frames."""
    pytest.importorskip("numba")
    kw = {"frames": 12, "seed": 5, "strip": 2, "mono_from": 0.5, "boxes": "simulated"}
    on = run(DemoConfig(out=tmp_path / "on", **kw))
    off = run(DemoConfig(out=tmp_path / "off", mono_scale=False, **kw))
    # the first (stereo) half is tracked alike; in the mono half the scale moves the hands, so
    # the boxes predicted from them, so a track may end a frame earlier or later
    stereo_on = on["hands_tracked"] - on["hands_tracked_mono"]
    assert stereo_on == off["hands_tracked"] - off["hands_tracked_mono"] > 0
    assert on["hands_tracked_mono"] > 0 and off["hands_tracked_mono"] > 0
    # at most the 2 x 6 hand-frames of the first half can be stereo
    assert stereo_on <= 12
    assert on["mkpe_stereo_mm"] == off["mkpe_stereo_mm"]
    assert on["mkpe_mono_mm"] != off["mkpe_mono_mm"]
    with pytest.raises(ValueError, match=r"mono_from: expected a fraction in \[0, 1\], got 1.5"):
        DemoConfig(mono_from=1.5)
