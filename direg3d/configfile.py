"""Settings files: a JSON (or YAML) mapping of a config dataclass's fields, read with checks, so a
command keeps the flags a user needs and the rest lives in files (``direg3d-train --recipe``,
``direg3d-export --settings``)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path


def load_fields(path: Path, config: type, kind: str, paths: tuple[str, ...] = ()) -> dict:
    """The fields of dataclass ``config`` in file ``path`` (``kind`` names the file in errors);
    the fields named in ``paths`` become ``Path``. Unknown fields are refused, by name."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{kind}: no such file {path}")
    import yaml

    try:
        text = path.read_text()
        data = yaml.safe_load(text) if path.suffix in (".yaml", ".yml") else json.loads(text)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise ValueError(f"{kind} {path}: not readable ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{kind} {path}: expected a mapping of {config.__name__} fields")
    fields = {f.name for f in dataclasses.fields(config)}
    unknown = set(data) - fields
    if unknown:
        raise ValueError(
            f"{kind} {path}: unknown fields {sorted(unknown)} ({config.__name__}'s: {sorted(fields)})"
        )
    return {k: Path(v) if k in paths and v is not None else v for k, v in data.items()}


def from_namespace(config: type, args, **overrides):
    """``config`` from an argparse namespace: every field the namespace has by the same name,
    then ``overrides`` (fields whose flag is spelt otherwise, e.g. ``--no-torch``)."""
    names = {f.name for f in dataclasses.fields(config)}
    given = {k: v for k, v in vars(args).items() if k in names}
    return config(**{**given, **overrides})
