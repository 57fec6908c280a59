"""The host description that latency and training figures carry."""

from __future__ import annotations

from direg3d.assets import DEFAULT_INT8, DEFAULT_INT8_VNNI, shipped_int8_model
from direg3d.machine import cpu_description, has_vnni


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


def test_int8_build_follows_vnni():
    """8-bit weights only where VNNI makes u8s8 products safe; every other host (AVX2 only,
    AVX-512 without VNNI, non-x86) gets the reduce_range build."""
    zen1 = {"cpu": "AMD EPYC 7551", "cores": 2, "isa": ["avx2", "fma"]}
    skylake = {"cpu": "Intel Xeon Gold 6148", "cores": 2, "isa": ["avx2", "fma", "avx512f"]}
    cascade = {"cpu": "Intel Xeon", "cores": 2, "isa": ["avx2", "fma", "avx512f", "avx512_vnni"]}
    alder = {"cpu": "Intel Core i7-12700", "cores": 2, "isa": ["avx2", "fma", "avx_vnni"]}
    arm = {"cpu": "aarch64", "cores": 2, "isa": []}
    assert [has_vnni(c) for c in (zen1, skylake, cascade, alder, arm)] == [
        False,
        False,
        True,
        True,
        False,
    ]
    for cpu in (zen1, skylake, arm):
        assert shipped_int8_model(cpu) == DEFAULT_INT8
    assert DEFAULT_INT8_VNNI.exists()  # shipped next to the reduce_range build
    assert shipped_int8_model(cascade) == shipped_int8_model(alder) == DEFAULT_INT8_VNNI
