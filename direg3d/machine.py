"""The host a figure was measured on: CPU model, cores and the instruction sets int8 depends on.

Latency and training-speed figures are only comparable on the same kind of CPU, and int8
settings depend on it: without VNNI, onnxruntime's u8s8 products can saturate unless weights
use ``reduce_range`` (docs/ARCHITECTURE.md, "int8 and QNN").
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

#: instruction-set flags (as /proc/cpuinfo names them) that decide int8 and fp32 speed
ISA_FLAGS = (
    "avx2",
    "fma",
    "avx512f",
    "avx512_vnni",
    "avx_vnni",
    "amx_int8",
    "avx512_bf16",
    "amx_bf16",
)


def cpu_description(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    """``{"cpu": model name, "cores": logical CPUs, "isa": [flags of ISA_FLAGS it has]}``.

    Where ``cpuinfo`` cannot be read (not Linux), ``cpu`` falls back to
    :func:`platform.processor` or the architecture and ``isa`` is empty.
    """
    model, flags = "", set()
    try:
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and not model:
                model = value.strip()
            elif key == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    return {
        "cpu": model or platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "isa": [f for f in ISA_FLAGS if f in flags],
    }


#: flags whose presence makes onnxruntime's x86 u8s8 kernels use VNNI dot products (32-bit
#: accumulation, no saturation), so 8-bit weights without ``reduce_range`` are safe
VNNI_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8")


def has_vnni(description: dict | None = None) -> bool:
    """Whether the host (``description`` as :func:`cpu_description` gives it; None: this host)
    has a VNNI instruction set, i.e. whether the int8 model built without ``reduce_range`` is the
    accurate one here. AVX2-only and AVX-512 CPUs without VNNI (AMD Zen 1-3, Intel Skylake) and
    non-x86 hosts give False: on the x86 ones 8-bit u8s8 products can saturate."""
    isa = (description or cpu_description())["isa"]
    return any(f in isa for f in VNNI_FLAGS)


#: flags with which oneDNN runs bf16 convolutions and matmuls natively (else it emulates them,
#: slower than fp32)
BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def has_bf16(description: dict | None = None) -> bool:
    """Whether the host (or ``description``, as :func:`cpu_description` gives it) computes bf16
    natively: where it does, ``direg3d-train`` runs the backbone under bf16 autocast."""
    isa = (description or cpu_description())["isa"]
    return any(f in isa for f in BF16_FLAGS)
