"""The release scripts in benchmarks/: keeping the replaced model's rows, and the model card's
training section built from the kept stage summaries and data cards."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )


def test_keep_previous_release_renames_rows_and_copies_reports(tmp_path):
    rows = {
        "full": {"checkpoint": "a", "mono": 70.0},
        "shipped": {"checkpoint": "direg3d/assets/direg3d_default.pt", "mono": 39.2},
        "shipped+zero_meta": {"checkpoint": "direg3d/assets/direg3d_default.pt", "mono": 340.0},
    }
    (tmp_path / "ablations.json").write_text(json.dumps(rows))
    (tmp_path / "eval_test.json").write_text(json.dumps({"mono": {"mkpe_mm": 39.2}}))
    r = _run(
        "keep_previous_release.py",
        "--name",
        "stage7_s4",
        "--description",
        "stage-7 model",
        "--results",
        str(tmp_path),
    )
    assert r.returncode == 0, r.stderr
    kept = json.loads((tmp_path / "ablations.json").read_text())
    assert list(kept) == ["full", "stage7_s4", "stage7_s4+zero_meta"]
    assert kept["stage7_s4"] == {"checkpoint": "stage-7 model", "mono": 39.2}
    assert kept["stage7_s4+zero_meta"]["mono"] == 340.0
    assert (
        json.loads((tmp_path / "eval_test_stage7_s4.json").read_text())["mono"]["mkpe_mm"] == 39.2
    )
    # a second run would lose the figures it kept: refused, naming the row
    again = _run(
        "keep_previous_release.py", "--name", "stage7_s4", "--description", "x",
        "--results", str(tmp_path),
    )  # fmt: skip
    assert again.returncode != 0 and "stage7_s4" in again.stderr


@pytest.mark.parametrize("name", ["shipped", "stage7", "7_s4"])
def test_keep_previous_release_rejects_names_that_are_not_stage_rows(tmp_path, name):
    (tmp_path / "ablations.json").write_text(json.dumps({"shipped": {"mono": 1.0}}))
    r = _run(
        "keep_previous_release.py", "--name", name, "--description", "x",
        "--results", str(tmp_path),
    )  # fmt: skip
    assert r.returncode != 0 and "stage<N>_<backbone>" in r.stderr


def test_model_card_lists_every_kept_stage_and_data_set(tmp_path):
    stages = sorted((RESULTS / "stages").glob("stage*.json"), key=lambda p: int(p.stem[5:]))
    cards = sorted((RESULTS / "data_cards").glob("*.json"))
    assert len(stages) >= 7 and cards
    out = tmp_path / "card.md"
    args = [a for s in stages for a in ("--train", str(s))]
    args += [a for c in cards for a in ("--data-card", str(c))]
    args += ["--eval", str(RESULTS / "eval_test.json")]
    args += ["--eval-int8", str(RESULTS / "eval_test_int8.json")]
    r = _run("model_card.py", *args, "--out", str(out))
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    numbers = [int(s.stem[5:]) for s in stages]
    for n in set(range(1, max(numbers) + 1)) - set(numbers):  # a stage that did not ship
        assert f"- Stage {n}: trained, not shipped" in text
    for i, s in zip(numbers, stages, strict=True):
        summary = json.loads(s.read_text())
        line = next(x for x in text.splitlines() if x.startswith(f"- Stage {i}: "))
        assert f"{summary['steps']} steps" in line
        assert f"--data {Path(summary['config']['data']).name} " in line
        schedule = summary["config"].get("schedule", "steps")
        assert (f"--schedule {schedule}" in line) == (schedule != "steps")
        if "machine" in summary:  # recorded since stage 10
            assert f" on {summary['machine']['cpu']}, " in line
    for c in cards:
        assert f"- Data `{c.stem}`: " in text
    int8 = json.loads((RESULTS / "eval_test_int8.json").read_text())
    assert f"| stereo, int8 ONNX | {int8['stereo']['mkpe_mm']:.2f} |" in text
    bad = _run("model_card.py", "--data-card", str(tmp_path / "missing.json"), "--out", str(out))
    assert bad.returncode != 0 and "missing.json" in bad.stderr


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
    r = _run(
        "val_compare.py", "--data", str(small_export["data"].root), "--val-fraction", "0.3",
        "--model", f"previous={ck}", "--model", f"candidate={ck}", "--json", str(out),
    )  # fmt: skip
    assert r.returncode == 3, r.stderr  # the same model is not better than itself
    report = json.loads(out.read_text())
    assert report["val_crops"] > 0 and report["ship"] is False
    assert report["previous"]["mono"] == report["candidate"]["mono"]
    assert report["previous"]["mono"]["mkpe_mm"] > 0
    bad = _run("val_compare.py", "--data", "x", "--model", "only-a-path.pt")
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
