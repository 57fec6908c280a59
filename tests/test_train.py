"""direg3d-train end to end on a data set it generates: logs, checkpoints, resume, 2D-only
labels, and a two-process DDP run under torchrun (gloo, CPU)."""

import csv
import json
import os
import shutil
import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("numba")

from direg3d.train.loop import main  # noqa: E402

TINY = ["--backbone", "resnet6_w8", "--batch", "8", "--pairs", "2", "--warmup", "2"]
TINY += ["--threads", "1", "--log-every", "1", "--val-fraction", "0.2"]


def recipe(folder, **fields) -> list[str]:
    """``--recipe FILE`` with these TrainConfig fields (the experiment-specific settings)."""
    path = folder / f"recipe_{len(list(folder.glob('recipe_*.json')))}.json"
    path.write_text(json.dumps(fields))
    return ["--recipe", str(path)]


@pytest.fixture(scope="module")
def data_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    main(["--synth-frames", "16", "--out", str(out), "--steps", "6", "--val-every", "3", *TINY])
    return out


def test_train_writes_logs_checkpoints_and_curves(data_run):
    rows = list(csv.DictReader((data_run / "log.csv").open()))
    logged = [r for r in rows if r["loss"]]
    assert [int(r["step"]) for r in logged] == list(range(6))
    for term in ("keypoints", "bone_length", "bone_angle", "variance", "projection_2d"):
        assert all(float(r[f"mono/{term}"]) >= 0 for r in logged), term
    assert any(r["stereo/cross_view"] for r in logged)
    vals = [r for r in rows if r["val_mono_mkpe_mm"]]
    assert len(vals) == 2 and all(float(v["val_mono_mkpe_mm"]) > 0 for v in vals)
    for name in ("last.pt", "best.pt", "step_000003.pt", "loss_curves.png", "train_summary.json"):
        assert (data_run / name).is_file(), name
    summary = json.loads((data_run / "train_summary.json").read_text())
    assert summary["steps"] == 6 and len(summary["history"]) == 2


def test_resume_continues_from_last_step(data_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(data_run, run)
    main(
        ["--data", str(run / "data"), "--out", str(run), "--steps", "9", "--val-every", "3"]
        + ["--resume", *TINY]
    )
    steps = [int(r["step"]) for r in csv.DictReader((run / "log.csv").open()) if r["loss"]]
    assert steps == list(range(9))  # 0..5 from the first run, 6..8 resumed
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert ck["step"] == 9
    first = json.loads((data_run / "train_summary.json").read_text())["wall_s"]
    assert json.loads((run / "train_summary.json").read_text())["wall_s"] >= first  # accumulated


def test_two_d_labels_fine_tuning(data_run, tmp_path):
    out = tmp_path / "ft"
    main(
        ["--data", str(data_run / "data"), "--out", str(out), "--init", str(data_run / "best.pt")]
        + ["--labels", "2d", "--steps", "3", "--val-every", "3", *TINY]
        + recipe(tmp_path, preload=True)
    )
    assert json.loads((out / "train_summary.json").read_text())["config"]["preload"] is True
    logged = [r for r in csv.DictReader((out / "log.csv").open()) if r["loss"]]
    assert logged and all(not r.get("mono/keypoints") for r in logged)  # no 3D term used
    assert all(float(r["mono/projection_2d"]) > 0 for r in logged)


def test_init_grows_into_the_flattened_backbone(data_run, tmp_path):
    out = tmp_path / "grown"
    args = [
        "--data",
        str(data_run / "data"),
        "--out",
        str(out),
        "--init",
        str(data_run / "last.pt"),
    ]
    main(args + ["--steps", "2", "--val-every", "2", *TINY, "--backbone", "resnet6_w8_s4"])
    ck = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    src = torch.load(data_run / "last.pt", map_location="cpu", weights_only=True)
    assert ck["network"]["backbone"] == "resnet6_w8_s4"
    w, w0 = ck["state_dict"]["fusion.0.weight"], src["state_dict"]["fusion.0.weight"]
    assert w.shape[1] == 16 * 32 + 64 and w0.shape[1] == 32 + 64
    # the metadata columns and the heads carry over from the trained network
    assert torch.allclose(w[:, -64:], w0[:, -64:], atol=0.05)


def test_bad_labels_flag_exits_with_message(capsys):
    with pytest.raises(SystemExit):
        main(["--labels", "depth"])
    assert "--labels" in capsys.readouterr().err


def test_schedule_flag_errors_name_the_flag(capsys):
    with pytest.raises(SystemExit):
        main(["--schedule", "epochs"])
    assert "--schedule: expected 'steps' or 'time', got 'epochs'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--schedule", "time"])  # no --max-minutes: nothing to spread the schedule over
    assert "--max-minutes: expected > 0 with schedule 'time', got 0.0" in capsys.readouterr().err


def test_time_schedule_follows_the_wall_clock():
    from direg3d.train.loop import TrainConfig, _lr

    cfg = TrainConfig(lr=1e-3, warmup=10, steps=1_000_000, schedule="time", max_minutes=2.0)
    assert _lr(0, cfg, 0.0) == pytest.approx(1e-4)  # warm-up by steps
    # after it, the cosine follows the elapsed share of the budget, whatever the step
    assert _lr(50, cfg, 0.0) == pytest.approx(1e-3)
    assert _lr(50, cfg, 60.0) == pytest.approx(0.5e-3) == _lr(5000, cfg, 60.0)
    assert _lr(50, cfg, 120.0) == pytest.approx(0.0, abs=1e-12)
    assert _lr(50, cfg, 500.0) == pytest.approx(0.0, abs=1e-12)  # clipped past the budget
    by_steps = TrainConfig(lr=1e-3, warmup=10, steps=110)
    assert _lr(60, by_steps, 1e9) == pytest.approx(0.5e-3)  # the clock is ignored


def test_time_boxed_run_stops_on_its_budget_and_anneals(data_run, tmp_path):
    out = tmp_path / "timed"
    main(
        ["--data", str(data_run / "data"), "--out", str(out), "--steps", "100000"]
        + ["--schedule", "time", "--max-minutes", "0.05", "--val-every", "100000", *TINY]
    )
    rows = [r for r in csv.DictReader((out / "log.csv").open()) if r["loss"]]
    summary = json.loads((out / "train_summary.json").read_text())
    assert 1 < summary["steps"] < 100000 and (out / "last.pt").is_file()
    lrs = [float(r["lr"]) for r in rows]
    peak = max(lrs)
    assert lrs[-1] < 0.5 * peak  # the last logged steps are far down the cosine
    assert all(b <= a + 1e-12 for a, b in zip(lrs[2:], lrs[3:], strict=False))  # after warm-up


def test_eval_of_the_first_frames_of_a_data_set(data_run, tmp_path):
    import numpy as np

    from direg3d.synth.dataset import SynthDataset
    from direg3d.train.evaluate import main as eval_main

    args = ["--model", str(data_run / "last.pt"), "--data", str(data_run / "data")]
    eval_main([*args, "--out", str(tmp_path / "all")])
    eval_main([*args, "--out", str(tmp_path / "first"), "--first-frames", "4"])
    full = json.loads((tmp_path / "all" / "eval.json").read_text())
    part = json.loads((tmp_path / "first" / "eval.json").read_text())
    frames = np.asarray(SynthDataset(data_run / "data")["crop_frame"])
    assert full["mono"]["count"] == len(frames)
    assert part["mono"]["count"] == int((frames < 4).sum()) < len(frames)
    assert part["first_frames"] == 4 and "first_frames" not in full
    assert part["mono"]["scale_floor_mm"] > 0
    with pytest.raises(SystemExit, match="first_frames: expected >= 0, got -1"):
        eval_main([*args, "--out", str(tmp_path / "bad"), "--first-frames", "-1"])


def test_ddp_two_processes(data_run, tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cmd += ["-m", "direg3d.train.loop", "--data", str(data_run / "data"), "--out", str(out)]
    cmd += ["--steps", "4", "--val-every", "4", *TINY]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["steps"] == 4 and (out / "last.pt").is_file()


def test_init_adds_the_2d_head_and_trains_it(data_run, tmp_path):
    out = tmp_path / "kp2d"
    main(
        ["--data", str(data_run / "data"), "--out", str(out), "--init", str(data_run / "last.pt")]
        + ["--keypoints-2d", "--steps", "3", "--val-every", "3", *TINY]
        + recipe(tmp_path, lr_2d_head_scale=5.0)
    )
    ck = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    assert ck["network"]["keypoints_2d"] is True
    assert any(k.startswith("keypoints_2d.") for k in ck["state_dict"])
    logged = [r for r in csv.DictReader((out / "log.csv").open()) if r["loss"]]
    assert all(float(r["mono/keypoints_2d_head"]) > 0 for r in logged)
    # the head's learning rate is lr x its scale (the fresh head on a trained network)
    groups = ck["optimizer"]["param_groups"]
    assert sorted(g["lr_scale"] for g in groups) == [1.0, 5.0]


def test_train_only_the_2d_head_leaves_the_3d_network_untouched(data_run, tmp_path):
    head_run = tmp_path / "head"
    main(
        [
            "--data",
            str(data_run / "data"),
            "--out",
            str(head_run),
            "--init",
            str(data_run / "last.pt"),
        ]
        + ["--keypoints-2d", "--steps", "2", "--val-every", "2", *TINY]
    )
    out = tmp_path / "frozen"
    main(
        ["--data", str(data_run / "data"), "--out", str(out), "--init", str(data_run / "last.pt")]
        + ["--keypoints-2d", "--steps", "3", "--val-every", "3", *TINY]
        + recipe(tmp_path, init_2d_head=str(head_run / "last.pt"), train_only="keypoints_2d")
    )
    src = torch.load(data_run / "last.pt", map_location="cpu", weights_only=True)["state_dict"]
    head = torch.load(head_run / "last.pt", map_location="cpu", weights_only=True)["state_dict"]
    got = torch.load(out / "last.pt", map_location="cpu", weights_only=True)["state_dict"]
    # weights and batch-norm statistics of everything but the head: exactly as initialised
    assert all(torch.equal(got[k], v) for k, v in src.items())
    moved = [k for k in got if k.startswith("keypoints_2d.") and not torch.equal(got[k], head[k])]
    assert moved, "the head trained, starting from the copied one"
    with pytest.raises(SystemExit):
        main(["--synth-frames", "4", *TINY, *recipe(tmp_path, train_only="keypoints_2d")])


def test_train_only_the_stereo_branch_leaves_the_rest_untouched(data_run, tmp_path, capsys):
    out = tmp_path / "stereo"
    main(
        ["--data", str(data_run / "data"), "--out", str(out), "--init", str(data_run / "last.pt")]
        + ["--steps", "3", "--val-every", "3", *TINY, *recipe(tmp_path, train_only="stereo")]
    )
    src = torch.load(data_run / "last.pt", map_location="cpu", weights_only=True)["state_dict"]
    got = torch.load(out / "last.pt", map_location="cpu", weights_only=True)["state_dict"]
    branch = ("stereo_meta.", "stereo_fusion.", "stereo_heads.")
    # the backbone, metadata branch, fusion and mono heads (batch-norm statistics too) as they were
    assert all(torch.equal(got[k], v) for k, v in src.items() if not k.startswith(branch))
    moved = [k for k in src if k.startswith(branch) and not torch.equal(got[k], src[k])]
    assert any(k.startswith("stereo_fusion.") for k in moved) and any(
        k.startswith("stereo_heads.") for k in moved
    )
    with pytest.raises(SystemExit):
        main(["--synth-frames", "4", *TINY, *recipe(tmp_path, train_only="mono")])


def test_recipe_sets_the_config_and_flags_override_it(tmp_path):
    from direg3d.train.loop import config_from_args

    r = recipe(tmp_path, lr=1e-3, steps=7, weights={"bone_length": 1.5}, refit_normalizers=True)
    cfg = config_from_args(["--data", "x", *r, "--steps", "9"])
    assert cfg.lr == 1e-3 and cfg.steps == 9 and cfg.refit_normalizers
    assert cfg.weights.bone_length == 1.5 and cfg.weights.keypoints == 1.0
    for bad, named in (({"lr_typo": 1}, "lr_typo"), ({"weights": {"bone": 1}}, "weights")):
        with pytest.raises(SystemExit, match=named):
            config_from_args(["--data", "x", *recipe(tmp_path, **bad)])
    with pytest.raises(SystemExit, match="train_only: expected one of"):
        config_from_args(["--data", "x", *recipe(tmp_path, train_only="mono")])


def test_the_repositorys_recipes_load():
    from pathlib import Path

    from direg3d.train.loop import config_from_args

    recipes = sorted((Path(__file__).resolve().parents[1] / "recipes").glob("*.json"))
    assert recipes
    for path in recipes:
        cfg = config_from_args(["--data", "x", "--recipe", str(path)])
        assert cfg.weights.bone_length == 1.5, path.name


def test_train_step_speed_benchmark_times_both_precisions(data_run, tmp_path):
    """benchmarks/train_step_speed.py: alternating fp32 / bf16 blocks of whole training steps
    (the loop's own ``train_step``), a median per precision and their ratio."""
    from pathlib import Path

    from direg3d.machine import has_bf16

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "train_step_speed.py"
    out = tmp_path / "speed.json"
    args = [sys.executable, str(script), "--data", str(data_run / "data")]
    args += ["--model", str(data_run / "last.pt"), "--blocks", "1", "--block-steps", "3"]
    args += [*recipe(tmp_path, batch=8, pairs=2), "--threads", "1", "--json", str(out)]
    r = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(out.read_text())
    assert rep["bf16_native"] == has_bf16()
    assert (rep["batch"], rep["pairs"], rep["threads"]) == (8, 2, 1)
    for precision in ("fp32", "bf16"):
        assert rep[precision]["steps"] == 2  # a block's first step is not timed
        assert rep[precision]["median_s"] > 0
    assert rep["speedup_median_block"] == pytest.approx(
        rep["fp32"]["median_s"] / rep["bf16"]["median_s"]
    )
    bad = subprocess.run(
        [*args[:2], "--data", str(tmp_path / "none"), "--model", str(data_run / "last.pt")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0 and "data: no such path" in bad.stderr


def test_weight_average_follows_its_recursion():
    from direg3d.train.averaging import WeightAverage

    net = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    avg = WeightAverage(net, 0.9)
    expect = {k: v.clone() for k, v in net.state_dict().items()}
    for n in range(30):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(0.1 * (n + 1))
        net.train()(torch.randn(4, 3))  # moves the running statistics and the step count
        d = avg.update()
        assert d == pytest.approx(min(0.9, (1 + n) / (10 + n)))
        for k, v in net.state_dict().items():
            expect[k] = d * expect[k] + (1 - d) * v if v.is_floating_point() else v.clone()
    got = avg.module.state_dict()
    for k, v in expect.items():
        torch.testing.assert_close(got[k], v, msg=k)
    assert got["1.num_batches_tracked"] == 30  # integer buffers are copied, not averaged
    assert not any(p.requires_grad for p in avg.module.parameters())
    with pytest.raises(ValueError, match="decay"):
        WeightAverage(net, 1.0)


def test_weight_average_is_saved_validated_and_resumed(data_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(data_run, run)
    (run / "average_last.pt").unlink(missing_ok=True)
    args = ["--data", str(run / "data"), "--out", str(run), "--val-every", "3", *TINY]
    main(args + ["--steps", "9", "--resume"] + recipe(tmp_path, ema_decay=0.5))
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["weight_average"]["step"] == 9 and summary["weight_average"]["decay"] == 0.5
    assert summary["weight_average"]["val_mono_mkpe_mm"] > 0
    ck = torch.load(run / "average_last.pt", map_location="cpu", weights_only=True)
    assert ck["average_updates"] == 3 and ck["step"] == 9  # steps 6..8 of this run
    assert "optimizer" not in ck  # the trained network's state, not the average's
    last = torch.load(run / "last.pt", map_location="cpu", weights_only=True)["state_dict"]
    assert any(not torch.equal(v, last[k]) for k, v in ck["state_dict"].items())
    main(args + ["--steps", "12", "--resume"] + recipe(tmp_path, ema_decay=0.5))
    ck = torch.load(run / "average_last.pt", map_location="cpu", weights_only=True)
    assert ck["average_updates"] == 6  # restored, then three more
