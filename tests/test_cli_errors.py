"""Every command given a bad argument or file exits non-zero with one line naming it, never a
traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytest.importorskip("torch")

MODULES = {
    "synth": "direg3d.synth.cli",
    "train": "direg3d.train.loop",
    "eval": "direg3d.train.evaluate",
    "export": "direg3d.export.cli",
    "bench": "direg3d.bench",
    "demo": "direg3d.demo",
    "train-detector": "direg3d.detector.train",
}


def _cases(tmp):
    not_a_set = tmp / "empty_set"
    (not_a_set / "shard_00000").mkdir(parents=True)
    corrupt = tmp / "corrupt.onnx"
    corrupt.write_bytes(b"not a model")
    a_file = tmp / "a_file"
    a_file.write_text("x")
    bad_rig = tmp / "rig.json"
    bad_rig.write_text("{bad")
    out = str(tmp / "out")
    return [
        ("synth", ["--out", out, "--frames-per-shard", "0"], "frames_per_shard"),
        ("synth", ["--out", out, "--frames-per-shard", "-1"], "frames_per_shard"),
        ("synth", ["--out", out, "--seed", "-1"], "seed"),
        ("synth", ["--out", out, "--rig", str(tmp / "missing.json")], "rig"),
        ("synth", ["--out", out, "--rig", str(bad_rig)], "rig.json"),
        ("synth", ["--out", str(a_file)], "out"),
        ("train", ["--data", str(not_a_set), "--out", out], "shard.json"),
        ("train", ["--data", str(not_a_set), "--steps", "-1"], "steps"),
        ("train", ["--data", str(not_a_set), "--batch", "0"], "batch"),
        ("eval", ["--model", str(tmp / "m.pt"), "--data", str(not_a_set), "--batch", "0"], "batch"),
        ("eval", ["--model", str(tmp / "m.pt"), "--data", str(not_a_set)], "shard.json"),
        ("export", ["--checkpoint", str(tmp / "m.pt")], "no such file"),
        ("bench", ["--frames", "0"], "frames"),
        ("bench", ["--soak", "-5"], "soak"),
        ("demo", ["--model", str(tmp / "missing.onnx"), "--out", out], "missing.onnx"),
        ("demo", ["--model", str(corrupt), "--out", out], "corrupt.onnx"),
        ("demo", ["--detector", str(corrupt), "--out", out], "corrupt.onnx"),
        ("synth", ["--out", out, "--hands-p", "0.5,0.6,0"], "hands_p"),
        ("train-detector", ["--data", str(tmp / "missing")], "no such folder"),
        ("train-detector", ["--data", str(not_a_set), "--steps", "0"], "steps"),
        (
            "train-detector",
            ["--data", str(not_a_set), "--widths", "8", "8", "0", "8", "8"],
            "widths",
        ),
        ("demo", ["--detector-threshold", "1.5", "--out", out], "detector-threshold"),
        ("demo", ["--unconfirmed-frames", "-1", "--out", out], "unconfirmed-frames"),
        ("train-detector", ["--data", str(not_a_set), "--init", str(a_file)], "a_file"),
        (
            "eval",
            ["--model", str(corrupt), "--data", str(not_a_set), "--detector", str(tmp / "x")],
            "detector",
        ),
        ("export", ["--detector", str(tmp / "missing.pt")], "missing.pt"),
        ("bench", ["--detector", str(corrupt), "--frames", "2", "--no-torch"], "corrupt.onnx"),
    ]


def test_bad_input_exits_in_one_line(tmp_path):
    for prog, args, named in _cases(tmp_path):
        r = subprocess.run(
            [sys.executable, "-m", MODULES[prog], *args], capture_output=True, text=True
        )
        err = r.stderr.strip().splitlines()
        assert r.returncode != 0, (prog, args, r.stdout[-300:])
        assert "Traceback" not in r.stderr, (prog, args, r.stderr[-800:])
        assert err and named in err[-1], (prog, args, err[-1:])
