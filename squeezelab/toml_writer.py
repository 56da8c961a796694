"""A small TOML writer for ``squeezelab config show`` (``tomllib`` only reads).

Writes what :meth:`squeezelab.config.Config.model_dump` gives (``mode="json"``):
tables, scalars, lists and inline tables; ``None`` (an unset setting) is left out.
``comments`` maps a table's dotted name to a line written above it (``# ...``).
"""

from __future__ import annotations

import json
import math
from typing import Any


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else json.dumps(k)


def dump_toml(data: dict[str, Any], prefix: str = "", comments: dict[str, str] | None = None) -> str:
    comments = comments or {}
    lines: list[str] = []
    tables: list[tuple[str, dict]] = []
    for k, v in data.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    out = "\n".join(lines)
    for k, v in tables:
        name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
        body = dump_toml(v, name, comments)
        scalars = any(not isinstance(x, dict) for x in v.values() if x is not None)
        head = f"[{name}]\n" if scalars or not v else ""
        if name in comments:
            head = f"# {comments[name]}\n" + head
        out += ("\n\n" if out else "") + head + body
    return out.strip("\n") + "\n" if prefix == "" else out
