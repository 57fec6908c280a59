"""direg3d-bench on the shipped int8 build, kept short: per-stage timings, budget share, the
crops it ran, and no file written unless asked."""

from pathlib import Path

import pytest

from direg3d.bench import BenchConfig, _models, run


def test_bench_reports_stages_and_writes_only_where_asked(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = run(BenchConfig(crops=4, frames=5, warmup=1, models=("int8",), torch_eager=False))
    assert out["crops"] == 4 and out["frames"] == 5 and out["scene"] == "rendered"
    assert set(out["stages_ms"]) >= {"preprocess", "inference", "postprocess"}
    assert 0.0 <= out["within_budget"] <= 1.0 and out["end_to_end_ms"]["p50"] > 0
    # the rendered sequence's hands, both in both cameras, given their true boxes: four crops
    assert sum(out["crops_per_frame"].values()) == 5 and out["crops_per_frame"].get("4", 0) >= 3
    assert out["histogram"] is None and not list(Path(tmp_path).rglob("*"))
    assert _models(BenchConfig())[0] == "int8"  # fp32 beside it only where installed


def test_bench_detector_on_noise_frames_adds_the_verifiers_worst_case(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = BenchConfig(
        crops=2, frames=4, warmup=1, models=("int8",), torch_eager=False, detector=True,
        scene="noise", pace_ms=1.0,
    )  # fmt: skip
    out = run(cfg)
    det = out["detector"]
    assert det["every_frame"] and det["verifier"]["worst_case_in_end_to_end"]
    assert out["crops_per_frame"] == {"2": 4}
    stages = out["stages_ms"]
    assert stages["detector"]["p50"] >= stages["verifier_worst_case"]["p50"] > 0


def test_bench_renders_through_a_given_rig(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    quest = Path(__file__).parent / "fixtures" / "quest3-like-rig-1280x1024.json"
    cfg = BenchConfig(
        crops=4, frames=3, warmup=1, scene_frames=4, models=("int8",), torch_eager=False,
        detector=True, rig=quest,
    )  # fmt: skip
    out = run(cfg)
    assert out["rig"]["cameras"] == {"left": [1280, 1024], "right": [1280, 1024]}
    assert sum(out["crops_per_frame"].values()) == 3 and out["stages_ms"]["detector"]["p50"] > 0


@pytest.mark.parametrize(
    "bad",
    [{"scene": "video"}, {"scene_frames": 1}, {"pace_ms": -1.0}, {"rig": Path("r.json")}],
)
def test_bench_config_names_the_bad_argument(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        BenchConfig(**({"scene": "noise"} if "rig" in bad else {}), **bad)
