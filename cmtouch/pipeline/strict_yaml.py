"""Presets read as plain data: YAML that is JSON data only, every key once.

A repeated key would silently win over the first (a whole ``stages:`` list
could vanish), and a tagged or non-JSON value (``!!set``, a date, ``.inf``,
a non-text key) could not be passed to a notebook or hashed into a stage
key, so both are refused with their line. Keys merged in with ``<<:`` may
be overridden, as YAML intends.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

from cmtouch.pipeline.notebook import type_name
from cmtouch.pipeline.stage import PipelineError


class _PresetYAMLError(yaml.YAMLError):
    """A preset construct that is valid YAML but not plain data (the line is 1-based)."""

    def __init__(self, node: yaml.Node, problem: str) -> None:
        super().__init__(problem)
        self.where = _where(node)
        self.problem = problem


def _where(node: yaml.Node) -> str:
    return f"line {node.start_mark.line + 1}, column {node.start_mark.column + 1}"


class _StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` for presets: JSON data only, every key once (see the module's docstring)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        first: dict[Any, str] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            if not isinstance(key, str):
                raise _PresetYAMLError(key_node, f"key {key!r} is {type_name(key)}, not text (JSON keys are text)")
            if key in first:
                raise _PresetYAMLError(key_node, f"duplicate key {key!r} (first at {first[key]}); "
                                                 "a YAML mapping takes each key once")
            first[key] = _where(key_node)
        return super().construct_mapping(node, deep=deep)

    def construct_finite_float(self, node: yaml.ScalarNode) -> float:
        value = self.construct_yaml_float(node)
        if not math.isfinite(value):
            raise _PresetYAMLError(node, f"{node.value!r} is not a finite number (JSON has no inf or nan)")
        return value

    def refuse_tag(self, node: yaml.Node) -> Any:
        what = {"tag:yaml.org,2002:timestamp": "a date or time (quote it to pass text)"}.get(node.tag, "not JSON data")
        raise _PresetYAMLError(node, f"a value tagged {node.tag.replace('tag:yaml.org,2002:', '!!')} is {what}; "
                                     "presets hold text, numbers, true/false, null, lists and mappings")


_StrictLoader.add_constructor("tag:yaml.org,2002:float", _StrictLoader.construct_finite_float)
for _tag in ("set", "binary", "timestamp", "omap", "pairs"):
    _StrictLoader.add_constructor(f"tag:yaml.org,2002:{_tag}", _StrictLoader.refuse_tag)
_StrictLoader.add_constructor(None, _StrictLoader.refuse_tag)  # any other tag


def read_strict_yaml(path: Path) -> Any:
    """The data of the YAML file ``path``, read strictly.

    Raises:
      PipelineError: unreadable file, invalid YAML, or a construct that is not
        plain data, naming the file (and the line).
    """
    try:
        return yaml.load(path.read_text(), Loader=_StrictLoader)  # noqa: S506 (a SafeLoader, stricter)
    except _PresetYAMLError as err:
        raise PipelineError(f"{path}: {err.where}: {err.problem}") from None
    except yaml.YAMLError as err:
        raise PipelineError(f"{path}: not valid YAML: {' '.join(str(err).split())}") from err
    except (OSError, UnicodeDecodeError) as err:
        raise PipelineError(f"{path}: cannot read ({err})") from err
