"""direg3d-bench on the shipped int8 build, kept short: per-stage timings, budget share, and no
file written unless asked."""

from pathlib import Path

from direg3d.bench import BenchConfig, _models, run


def test_bench_reports_stages_and_writes_only_where_asked(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = run(BenchConfig(crops=4, frames=5, warmup=1, models=("int8",), torch_eager=False))
    assert out["crops"] == 4 and out["frames"] == 5
    assert set(out["stages_ms"]) >= {"preprocess", "inference", "postprocess"}
    assert 0.0 <= out["within_budget"] <= 1.0 and out["end_to_end_ms"]["p50"] > 0
    assert out["histogram"] is None and not list(Path(tmp_path).rglob("*"))
    assert _models(BenchConfig())[0] == "int8"  # fp32 beside it only where installed
