"""A notebook's parameters: the names and defaults of its ``parameters`` cell, and values typed against them."""

from __future__ import annotations

import ast
import json
from pathlib import Path
from typing import Any

from cmtouch.pipeline.stage import PipelineError


class _Any:
    """A default that is not a literal (any value accepted)."""


def _parameter_cell(path: Path) -> ast.Module:
    try:
        nb = json.loads(path.read_text())
        cells = nb["cells"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise PipelineError(f"{path}: not a readable notebook ({err})") from err
    for cell in cells:
        if "parameters" in cell.get("metadata", {}).get("tags", []):
            source = cell["source"] if isinstance(cell["source"], str) else "".join(cell["source"])
            try:
                return ast.parse(source)
            except SyntaxError as err:
                raise PipelineError(f"{path}: the parameters cell is not valid Python ({err})") from err
    raise PipelineError(f"{path} has no cell tagged 'parameters'")


def notebook_defaults(path: Path) -> dict[str, Any]:
    """Name → default value of a notebook's ``parameters``-tagged cell (non-literals: any type)."""
    out: dict[str, Any] = {}
    for node in _parameter_cell(path).body:
        if isinstance(node, ast.Assign):
            try:
                value = ast.literal_eval(node.value)
            except (ValueError, SyntaxError, TypeError):
                value = _Any
            for t in node.targets:
                if isinstance(t, ast.Name):
                    out[t.id] = value
    return out


def notebook_parameters(path: Path) -> set[str]:
    """Names assigned in a notebook's ``parameters``-tagged cell."""
    return set(notebook_defaults(path))


def type_name(value: Any) -> str:
    """A value's type as a preset's author knows it (``null`` for None)."""
    return "null" if value is None else type(value).__name__


def type_problem(value: Any, default: Any) -> str | None:
    """Why ``value`` cannot replace ``default`` (None: it can)."""
    if default is None or default is _Any:
        return None
    if isinstance(default, (list, tuple)):
        return _list_problem(value, default)
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, dict):
        ok = isinstance(value, dict)
    else:
        return None
    if ok:
        return None
    want = "number" if isinstance(default, float) else type_name(default)
    article = "an" if want == "int" else "a"
    return f"expected {article} {want} (the default is {default!r}), got {type_name(value)} {value!r}"


def _list_problem(value: Any, default: list | tuple) -> str | None:
    """A list for a list default; its items typed against the default's when those share one type."""
    if not isinstance(value, list):
        return f"expected a list (the default is {default!r}), got {type_name(value)} {value!r}"
    if len({type(d) for d in default}) == 1:
        for i, v in enumerate(value):
            problem = type_problem(v, default[0])
            if problem:
                return f"item {i}: {problem}"
    return None
