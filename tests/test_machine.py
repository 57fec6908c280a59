"""The host description that latency and training figures carry."""

from __future__ import annotations

from direg3d.machine import cpu_description


def test_cpu_description_reads_model_and_int8_flags(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(
        "processor\t: 0\nmodel name\t: AMD EPYC 7551 32-Core Processor\n"
        "flags\t\t: fpu sse2 avx avx2 fma\n\n"
        "processor\t: 1\nmodel name\t: AMD EPYC 7551 32-Core Processor\n"
        "flags\t\t: fpu sse2 avx avx2 fma\n"
    )
    d = cpu_description(info)
    assert d["cpu"] == "AMD EPYC 7551 32-Core Processor"
    assert d["isa"] == ["avx2", "fma"]  # no VNNI: int8 weights need reduce_range here
    assert d["cores"] >= 1


def test_cpu_description_without_cpuinfo_still_names_the_architecture(tmp_path):
    d = cpu_description(tmp_path / "missing")
    assert d["cpu"] and d["isa"] == []
