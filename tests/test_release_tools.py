"""The release tools (tools/: the model card, the ship decision) and the benchmarks' helpers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _run_in(folder: str, script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / folder / script), *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )


def _run(script: str, *args: str) -> subprocess.CompletedProcess:
    return _run_in("benchmarks", script, *args)


def _run_tool(script: str, *args: str) -> subprocess.CompletedProcess:
    return _run_in("tools", script, *args)


def _fake_eval(mkpe: float) -> dict:
    rows = [
        {"low": lo, "high": hi, "count": 10, "mkpe_mm": mkpe}
        for lo, hi in ((0.2, 0.35), (0.35, 0.5), (0.5, 0.7), (0.7, 1.0))
    ]
    head = {
        "mkpe_mm": mkpe,
        "auc_0_50": 0.5,
        "mpjpe_root_relative_mm": 15.0,
        "pa_mpjpe_mm": 10.0,
        "count": 40,
        "by_distance_m": rows,
        "mkpe_within_0.7m_mm": mkpe,
    }
    return {"mono": {**head, "scale_floor_mm": 20.0, "mkpe_known_shape_prior_mm": 25.0},
            "stereo": head, "network": {"backbone": "resnet10_w24_s4", "keypoints_2d": True,
                                        "keypoints_param_weight": 0.75}}  # fmt: skip


def test_model_card_is_built_from_the_release_files(tmp_path):
    """tools/model_card.py: the data and training commands, and every figure, come from the
    JSON files it is given."""
    from direg3d.train.loop import TrainConfig, _jsonable

    cfg = _jsonable(TrainConfig(data=Path("/x/train_w2"), steps=5000, lr=5e-4, seed=23))
    files = {
        "summary": {"config": cfg, "steps": 4321, "wall_s": 600.0, "best_val_mono_mkpe_mm": 30.0,
                    "machine": {"cpu": "Some CPU", "cores": 2, "isa": ["avx2"]}},
        "data-card": {"frames": 10, "crops": 30, "stereo_pairs": 9, "generator_version": "g2",
                      "merged_from": [{"path": "/x/a", "frames": 4, "seed": 1, "frames_per_shard": 200},
                                      {"path": "/x/b", "frames": 6, "seed": 2, "frames_per_shard": 200}]},
        "test-card": {"frames": 5, "seed": 999, "frames_per_shard": 250, "crops": 15, "stereo_pairs": 4},
        "eval": _fake_eval(21.5),
        "eval-int8": _fake_eval(22.25),
        "roll": {"frames": 60, "seed": 4242, "rigs": {
            "default_roll0": {"mono": {"mkpe_mm": 30.0, "ratio_to_roll0": 1.0},
                              "stereo": {"mkpe_mm": 20.0, "ratio_to_roll0": 1.0}},
            "quest3_like": {"mono": {"mkpe_mm": 33.0, "quest_to_default": 1.1},
                            "stereo": {"mkpe_mm": 21.0, "quest_to_default": 1.05}}}},
    }  # fmt: skip
    args = []
    for name, data in files.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(data))
        args += [f"--{name}", str(tmp_path / f"{name}.json")]
    out = tmp_path / "card.md"
    r = _run_tool("model_card.py", *args, "--recipe", "recipes/r.json", "--out", str(out))
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert "direg3d-synth --out a --frames 4 --seed 1 --frames-per-shard 200" in text
    assert "direg3d-synth --out train_w2 --merge a --merge b" in text
    line = next(x for x in text.splitlines() if x.startswith("direg3d-train "))
    assert "--recipe recipes/r.json" in line and "--steps 5000" in line and "--seed 23" in line
    assert "--lr 0.0005" in line
    assert "| stereo, int8 ONNX | 22.25 |" in text and "| mono | 21.50 |" in text
    assert "| quest3_like | 33.00 | 21.00 | 1.100 | 1.050 |" in text
    assert "4321 steps in 10.0 min on Some CPU" in text
    # the hand release's own record (tools/release.sh) stands in for the flags
    rel = tmp_path / "hand_release.json"
    rel.write_text(json.dumps({"recipe": "recipes/h.json", "init_name": "w.pt", "init_note": "W"}))
    r = _run_tool("model_card.py", *args, "--hand-release", str(rel), "--out", str(out))
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    line = next(x for x in text.splitlines() if x.startswith("direg3d-train "))
    assert "--recipe recipes/h.json" in line and "--init w.pt" in line
    assert "- Initial weights: W." in text
    assert "Weight average" not in text
    # a run with a weight average: the card compares it with the last step's and says which shipped
    summary = files["summary"] | {
        "history": [{"step": 4321, "val_mono_mkpe_mm": 31.0, "val_stereo_mkpe_mm": 20.5}],
        "weight_average": {"decay": 0.9995, "step": 4321, "val_mono_mkpe_mm": 30.75,
                           "val_stereo_mkpe_mm": 20.25},
    }  # fmt: skip
    (tmp_path / "summary_avg.json").write_text(json.dumps(summary))
    with_avg = [
        x if not x.endswith("summary.json") else str(tmp_path / "summary_avg.json") for x in args
    ]
    rel.write_text(json.dumps({"recipe": "recipes/h.json", "weights": "average"}))
    r = _run_tool("model_card.py", *with_avg, "--hand-release", str(rel), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert (
        "- Weight average (ema_decay 0.9995) at step 4321: held-out MKPE 30.75 mono / 20.25 stereo "
        "mm, the last step's weights 31.00 / 20.50; shipped: the average." in out.read_text()
    )
    r = _run_tool("model_card.py", *args, "--weights", "average", "--out", str(out))
    assert r.returncode != 0 and "no weight_average" in r.stderr
    bad = _run_tool("model_card.py", *args[:-2], "--eval", str(tmp_path / "missing.json"))
    assert bad.returncode != 0 and "missing.json" in bad.stderr
    # a data set whose shard size is unknown is refused, not guessed (its shard seeds depend on it)
    old = files["data-card"] | {"merged_from": [{"path": "/x/a", "frames": 4, "seed": 1}]}
    (tmp_path / "old-card.json").write_text(json.dumps(old))
    i = args.index("--data-card")
    bad = _run_tool(
        "model_card.py", *args[: i + 1], str(tmp_path / "old-card.json"), *args[i + 2 :]
    )
    assert bad.returncode != 0 and "frames_per_shard" in bad.stderr
    # the hand detector's section, from its own release files
    ev = {
        "images": 100,
        "required_hands": 80,
        "empty_frames": 20,
        "build": "int8",
        "threshold": 0.4,
        "recall_iou50": 0.9,
        "precision_iou50": 0.95,
        "ap50": 0.91,
        "side_accuracy": 0.97,
        "false_hands_per_1000_empty_frames": 2.5,
        "recall_by_distance_m": [{"low": 0.2, "high": 0.35, "count": 9, "recall": 1.0}],
        "stereo": {"support": 0.75},
        "each_camera_alone": {"recall_iou50": 0.8, "precision_iou50": 0.96, "ap50": 0.88,
                              "side_accuracy": 0.95, "false_hands_per_1000_empty_frames": 2.0},
    }  # fmt: skip
    stats = {"p50": 1.0, "p99": 2.0}
    det = {
        "detector-summary": {"config": {"widths": [12, 24, 48, 96, 32], "data": ["/x/da", "/x/de"],
                                        "steps": 600, "batch_size": 64},
                             "train_images": 90, "images": 100, "val_images": 10, "wall_s": 120,
                             "best": {"step": 500}},
        "detector-export": {"parameters": 123456, "macs_per_canvas": 24e6, "threshold": 0.5,
                            "threshold_data": "/x/val",
                            "size_bytes": {"int8": 150e3, "fp32": 450e3},
                            "latency_pair_ms": {"int8": stats}},
        "detector-eval": ev,
        "detector-quest": ev,
        "detector-bench": {"end_to_end_ms": {"p50": 6.5, "p99": 8.5}, "model": "int8",
                           "stages_ms": {"detector": stats}, "machine": {"cpu": "Some CPU"}},
        "detector-bench-without": {"end_to_end_ms": {"p50": 5.5, "p99": 7.5}},
        "detector-demo": {"detector": {"mkpe_mm": 30.1, "mkpe_mono_mm": 50.0,
                                       "mkpe_stereo_mm": 29.0, "hand_frames_missed": 3,
                                       "hand_frames_visible": 600}},
        "detector-data-cards": [{"frames": 50, "seed": 7, "scene": {"hand_count_p": [0, 0.4, 0.6]}},
                                {"frames": 5, "seed": 8, "scene": {"hand_count_p": [1, 0, 0]}}],
    }  # fmt: skip
    for name, data in det.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(data))
        args += [f"--{name}", str(tmp_path / f"{name}.json")]
    r = _run_tool("model_card.py", *args, "--out", str(out))
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert "## The hand detector" in text
    assert (
        "| cross-view confirmation (the runtime's) | 0.9000 | 0.9500 | 0.9100 | 0.9700 | 2.50 |"
        in text
    )
    assert "| each camera alone | 0.8000 | 0.9600 | 0.8800 | 0.9500 | 2.00 |" in text
    assert "direg3d-synth --out de --frames 5 --seed 8 --detector-frames --hands-p 1,0,0" in text
    assert "direg3d-train-detector --data da --data de --steps 600" in text
    assert "end to end p50 6.50 / p99 8.50 ms" in text and "p50 5.50 / p99 7.50 ms" in text
    assert "| detector | 30.1 | 50.0 | 29.0 | 3 of 600 |" in text


def test_error_breakdown_distance_parts_separate_distance_from_rays():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "error_breakdown", ROOT / "benchmarks" / "error_breakdown.py"
    )
    eb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(eb)
    rng = np.random.default_rng(0)
    t = np.tile(np.eye(4), (50, 1, 1))
    t[:, :3, 3] = rng.normal(0, 0.05, (50, 3))  # camera centres in the rig
    gt = t[:, None, :3, 3] + rng.normal([0, 0, 0.5], [0.04, 0.04, 0.02], (50, 21, 3))
    # every keypoint 10 % farther along its own ray: right rays, wrong distance
    far = t[:, None, :3, 3] + 1.1 * (gt - t[:, None, :3, 3])
    d = eb.distance_parts(far, gt, t, 0.18)
    assert d["mkpe_true_distance_mm"] < 1e-6 and d["ray_error_deg"]["mean"] < 1e-4
    assert abs(d["log_distance_ratio"]["mean"] - np.log(1.1)) < 1e-9
    assert d["log_distance_ratio"]["sd"] < 1e-9
    # moved sideways: the rays are wrong, and no distance fixes that
    side = gt + np.array([0.02, 0.0, 0.0])
    s = eb.distance_parts(side, gt, t, 0.18)
    assert s["ray_error_deg"]["mean"] > 1.0 and s["mkpe_true_distance_mm"] > 10.0
    # binned: a distance bias that depends on the binned quantity shows in the bins' means
    by = np.linspace(0.5, 2.0, 50)
    k = np.where(by < 1.25, 1.05, 0.95)[:, None, None]
    biased = t[:, None, :3, 3] + k * (gt - t[:, None, :3, 3])
    size_part = np.log(eb.hand_size(eb.rig_to_crop_camera(gt, t)) / 0.18)
    bins = eb.distance_bins(biased, gt, t, 0.18, by, bins=2)
    assert [b["count"] for b in bins] == [25, 25]
    assert bins[0]["low"] == 0.5 and bins[1]["high"] == 2.0
    for b, half, lk in zip(bins, (slice(0, 25), slice(25, 50)), np.log([1.05, 0.95]), strict=True):
        assert abs(b["mean"] - (lk + size_part[half].mean())) < 1e-9
        assert abs(b["sd"] - size_part[half].std()) < 1e-9


def test_val_compare_scores_the_held_out_frames_and_ships_only_a_better_candidate(
    small_export, tmp_path
):
    out = tmp_path / "compare.json"
    ck = str(small_export["checkpoint"])
    r = _run_tool(
        "val_compare.py", "--data", str(small_export["data"].root), "--val-fraction", "0.3",
        "--model", f"previous={ck}", "--model", f"candidate={ck}", "--json", str(out),
    )  # fmt: skip
    assert r.returncode == 3, r.stderr  # the same model is not better than itself
    report = json.loads(out.read_text())
    assert report["val_crops"] > 0 and report["ship"] is False
    assert report["previous"]["mono"] == report["candidate"]["mono"]
    assert report["previous"]["mono"]["mkpe_mm"] > 0
    bad = _run_tool("val_compare.py", "--data", "x", "--model", "only-a-path.pt")
    assert bad.returncode == 2 and "NAME=PATH" in bad.stderr


def test_ray_fusion_scale_grids_the_blend_weight_and_the_spread_scale(small_export, tmp_path):
    out = tmp_path / "rfs.json"
    ck = str(small_export["checkpoint"])
    r = _run(
        "ray_fusion_scale.py", "--model", ck, "--data", str(small_export["data"].root),
        "--val-fraction", "0.5", "--scales", "1.0", "2.0", "--param-weights", "0", "1",
        "--json", str(out),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    report = json.loads(out.read_text())
    assert sorted(report["grid"]) == ["0.0", "1.0"]
    assert all(sorted(g) == ["1.0", "2.0"] for g in report["grid"].values())
    best = report["grid"][str(report["best_keypoints_param_weight"])][
        str(report["best_spread_scale"])
    ]
    total = best["mono"]["mkpe_mm"] + best["stereo"]["mkpe_mm"]
    for g in report["grid"].values():
        for cell in g.values():
            assert total <= cell["mono"]["mkpe_mm"] + cell["stereo"]["mkpe_mm"] + 1e-12
    # the head alone and the layer alone fuse to different keypoints (the blend is real)
    assert report["grid"]["0.0"]["1.0"]["mono"] != report["grid"]["1.0"]["1.0"]["mono"]
    bad = _run("ray_fusion_scale.py", "--model", ck, "--data", "x", "--param-weights", "1.5")
    assert bad.returncode == 1 and "param_weights: expected values in [0, 1]" in bad.stderr
    onnx = _run("ray_fusion_scale.py", "--model", str(small_export["fp32"]), "--data", "x")
    assert onnx.returncode == 1 and "expected a torch checkpoint" in onnx.stderr


def test_roll_benchmark_quest_variants_change_only_baseline_or_yaw(monkeypatch):
    import importlib.util

    from direg3d.geometry import Rig, default_rig

    spec = importlib.util.spec_from_file_location(
        "roll_invariance", ROOT / "benchmarks" / "roll_invariance.py"
    )
    ri = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "roll_invariance", ri)  # its dataclass looks it up
    spec.loader.exec_module(ri)
    quest = Rig.load(ri.QUEST_RIG)
    ref = default_rig()
    wide = ri.with_baseline(quest, ri._baseline(ref))
    assert abs(ri._baseline(wide) - 0.1) < 1e-9
    for a, b in zip(wide, quest, strict=True):
        assert np.allclose(a.T_rig_cam[:3, :3], b.T_rig_cam[:3, :3])
    yaws = tuple(ri._yaw(rc.T_rig_cam) for rc in ref)
    yawed = ri.with_yaws(quest, yaws)
    for rc, q, y in zip(yawed, quest, yaws, strict=True):
        assert abs(ri._yaw(rc.T_rig_cam) - y) < 1e-9
        assert np.allclose(rc.T_rig_cam[:3, 3], q.T_rig_cam[:3, 3])
        # the pitch (the axis' height) and the roll about it are the rig's own
        assert abs(rc.T_rig_cam[1, 2] - q.T_rig_cam[1, 2]) < 1e-9
