"""JSON reports of the benchmarks: one way to print them and save them."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path


def emit_report(report: dict, path: Path | None = None) -> str:
    """Print ``report`` as indented JSON and, with ``path``, write it there too (its folder made
    as needed). Returns the text."""
    text = json.dumps(report, indent=1)
    print(text)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
    return text


def report_or_exit(prog: str, compute: Callable[[], dict], path: Path | None = None) -> dict:
    """``compute()``'s report, emitted (:func:`emit_report`); a ValueError (bad input, named in
    its message) exits with ``prog: message`` instead of a traceback."""
    try:
        report = compute()
    except ValueError as exc:
        raise SystemExit(f"{prog}: {exc}") from None
    emit_report(report, path)
    return report
