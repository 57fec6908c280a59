"""The lean packages import where torch cannot be imported at all."""

import subprocess
import sys

import pytest

LEAN = ["direg3d.geometry", "direg3d.handmodel", "direg3d.runtime"]


@pytest.mark.parametrize("module", LEAN)
def test_imports_without_torch(module):
    try:
        __import__(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            pytest.skip(f"{module} does not exist yet")
        raise
    code = (
        "import sys\n"
        "sys.modules['torch'] = None  # any 'import torch' now raises ImportError\n"
        f"import {module}\n"
        "assert 'torch' not in [m.split('.')[0] for m in sys.modules if sys.modules[m]]\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
