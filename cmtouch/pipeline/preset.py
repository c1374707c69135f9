"""Reading a preset: its file, each key's check, and the stages it expands to.

Every problem is one line naming the file, the stage and the key. The file is
read strictly (:mod:`cmtouch.pipeline.strict_yaml`); the schema is checked key
by key (``stages`` a list of mappings, ``foreach`` a mapping of non-empty
lists, ``needs`` names or patterns); parameter values are typed against the
notebook's defaults (``steps: "ten"`` for ``steps = 200`` is refused; a
``None`` default takes anything); and paths stay in the repository: a preset
is a plain name in ``presets/``, a notebook a file of ``notebooks/``, a stage
name a plain file name under ``runs/<preset>/``.
"""

from __future__ import annotations

import fnmatch
import itertools
import re
from pathlib import Path
from typing import Any

from cmtouch.pipeline.notebook import notebook_defaults, type_name, type_problem
from cmtouch.pipeline.stage import PipelineError, Stage
from cmtouch.pipeline.strict_yaml import read_strict_yaml

#: Parameters the pipeline passes itself (a preset setting one is an error).
INJECTED = ("preset", "artifacts_dir", "out_dir")

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_+=-]*(\.[A-Za-z0-9_+=-]+)*$")
_PRESET_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
_NOTEBOOK_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*\.ipynb$")
_TOP_KEYS = ("description", "stages")
_STAGE_KEYS = ("notebook", "name", "parameters", "foreach", "needs")


def preset_names(presets: Path) -> list[str]:
    """Names of the presets in ``presets``."""
    return sorted(p.stem for p in presets.glob("*.yaml"))


def preset_path(name: Any, presets: Path) -> Path:
    """The file of preset ``name``: a plain name of a ``.yaml`` file in ``presets``."""
    if not isinstance(name, str) or not _PRESET_RE.match(name):
        raise PipelineError(f"invalid preset name {name!r}: a file name of presets/ without .yaml "
                            f"(letters, digits, '_', '-'); available: {', '.join(preset_names(presets))}")
    path = presets / f"{name}.yaml"
    if path.resolve().parent != presets.resolve():
        raise PipelineError(f"preset {name!r} resolves outside {presets} ({path.resolve()})")
    if not path.is_file():
        raise PipelineError(f"unknown preset {name!r}; available: {', '.join(preset_names(presets))}")
    return path


def read_preset(path: Path, notebooks: Path) -> list[Stage]:
    """Reads, validates and expands the preset file ``path`` (its notebooks in ``notebooks``).

    Raises:
      PipelineError: malformed file, a key of the wrong type, unknown notebook
        or parameter, a value whose type differs from the notebook's default, a
        path outside ``notebooks/`` or ``runs/<preset>/``, or a ``needs`` that
        matches no earlier stage. The message names file, stage, key.
    """
    raw = _document(path, read_strict_yaml(path))
    _top_keys(path, raw)
    _description(path, raw)
    stages: list[Stage] = []
    for i, entry in enumerate(_stage_list(path, raw)):
        stages += _stage(f"{path}: stage {i}", entry, notebooks, stages)
    _stage_names_unique(path, stages)
    return stages


# The document's top level.

def _document(path: Path, raw: Any) -> dict:
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise PipelineError(f"{path}: expected a mapping with 'stages', got {type_name(raw)}")
    return raw


def _top_keys(path: Path, raw: dict) -> None:
    unknown = set(raw) - set(_TOP_KEYS)
    if unknown:
        raise PipelineError(f"{path}: unknown top-level keys {sorted(map(str, unknown))}; valid: {', '.join(_TOP_KEYS)}")


def _description(path: Path, raw: dict) -> None:
    if raw.get("description") is not None and not isinstance(raw["description"], str):
        raise PipelineError(f"{path}: 'description' must be text, got {type_name(raw['description'])}")


def _stage_list(path: Path, raw: dict) -> list:
    entries = raw.get("stages")
    entries = [] if entries is None else entries
    if not isinstance(entries, list):
        raise PipelineError(f"{path}: 'stages' must be a list of stage mappings, got {type_name(entries)} {entries!r}")
    return entries


def _stage_names_unique(path: Path, stages: list[Stage]) -> None:
    if not stages:
        raise PipelineError(f"{path}: no stages")
    names = [s.name for s in stages]
    if len(set(names)) != len(names):
        raise PipelineError(f"{path}: duplicate stage names {sorted({n for n in names if names.count(n) > 1})}")


# One stage entry: its keys, in the order their problems are reported.

def _stage(where: str, entry: Any, notebooks: Path, earlier: list[Stage]) -> list[Stage]:
    """The stages one entry expands to (one per combination of its ``foreach`` values)."""
    _stage_keys(where, entry)
    nb = _notebook(where, entry["notebook"], notebooks)
    where = f"{where} ({entry['notebook']})"
    defaults = notebook_defaults(nb)
    base = _parameters(where, entry)
    foreach = _foreach(where, entry)
    _parameter_names(where, set(base) | set(foreach), defaults)
    _parameter_types(where, base, foreach, defaults)
    template = _name(where, entry, nb, foreach)
    upstream = _needs(where, entry, earlier)
    return _expand(where, template, entry["notebook"], base, foreach, upstream)


def _stage_keys(where: str, entry: Any) -> None:
    if not isinstance(entry, dict):
        raise PipelineError(f"{where}: expected a mapping with a 'notebook', got {type_name(entry)} {entry!r}")
    if "notebook" not in entry:
        raise PipelineError(f"{where} needs a 'notebook'")
    bad = set(entry) - set(_STAGE_KEYS)
    if bad:
        raise PipelineError(f"{where}: unknown keys {sorted(map(str, bad))}; valid: {', '.join(_STAGE_KEYS)}")


def _notebook(where: str, notebook: Any, notebooks: Path) -> Path:
    if not isinstance(notebook, str):
        raise PipelineError(f"{where}: 'notebook' must be a file name of notebooks/, "
                            f"got {type_name(notebook)} {notebook!r}")
    if not _NOTEBOOK_RE.match(notebook):
        raise PipelineError(f"{where}: notebook {notebook!r} is not a plain .ipynb file name of notebooks/")
    nb = notebooks / notebook
    if nb.resolve().parent != notebooks.resolve():
        raise PipelineError(f"{where}: notebook {notebook!r} resolves outside {notebooks} ({nb.resolve()})")
    if not nb.is_file():
        raise PipelineError(f"{where}: notebook {notebook!r} not found in notebooks/")
    return nb


def _parameters(where: str, entry: dict) -> dict:
    base = entry.get("parameters")
    base = {} if base is None else base
    if not isinstance(base, dict):
        raise PipelineError(f"{where}: 'parameters' must be a mapping, got {type_name(base)} {base!r}")
    return base


def _foreach(where: str, entry: dict) -> dict[str, list]:
    foreach = entry.get("foreach")
    foreach = {} if foreach is None else foreach
    if not isinstance(foreach, dict):
        raise PipelineError(f"{where}: 'foreach' must be a mapping of parameter → list, "
                            f"got {type_name(foreach)} {foreach!r}")
    for k, values in foreach.items():
        if not isinstance(values, list):
            hint = f"; for one value write [{values}]" if isinstance(values, (str, int, float)) else ""
            raise PipelineError(f"{where}: foreach.{k} must be a list of values, got {type_name(values)} "
                                f"{values!r}{hint}")
        if not values:
            raise PipelineError(f"{where}: foreach.{k} is an empty list (the stage would not run)")
    return foreach


def _parameter_names(where: str, names: set[str], defaults: dict[str, Any]) -> None:
    """Every name set is one the notebook takes, and none is one the pipeline passes itself."""
    extra = names - set(defaults)
    if extra:
        raise PipelineError(f"{where}: unknown parameters {sorted(map(str, extra))}; "
                            f"the notebook takes: {', '.join(sorted(defaults))}")
    reserved = sorted(names & set(INJECTED))
    if reserved:
        raise PipelineError(f"{where}: parameters {reserved} are set by the pipeline (preset, artifacts/<preset>, "
                            "figures/<preset>); remove them from the preset")


def _parameter_types(where: str, base: dict, foreach: dict[str, list], defaults: dict[str, Any]) -> None:
    for k, v in base.items():
        problem = type_problem(v, defaults[k])
        if problem:
            raise PipelineError(f"{where}: parameters.{k}: {problem}")
    for k, values in foreach.items():
        for j, v in enumerate(values):
            problem = type_problem(v, defaults[k])
            if problem:
                raise PipelineError(f"{where}: foreach.{k}[{j}]: {problem}")


def _name(where: str, entry: dict, nb: Path, foreach: dict[str, list]) -> str:
    """The stage name's template: given, or the notebook's name with ``-{key}`` per ``foreach`` key."""
    template = entry.get("name")
    if template is None:
        return nb.stem + "".join(f"-{{{k}}}" for k in foreach)
    if not isinstance(template, str):
        raise PipelineError(f"{where}: 'name' must be text, got {type_name(template)} {template!r}")
    return template


def _needs(where: str, entry: dict, earlier: list[Stage]) -> tuple[str, ...]:
    """The earlier stages that ``needs`` names; each pattern must match one."""
    needs = entry.get("needs")
    needs = [] if needs is None else [needs] if isinstance(needs, str) else needs
    if not isinstance(needs, list) or not all(isinstance(p, str) for p in needs):
        raise PipelineError(f"{where}: 'needs' must be a stage name or pattern, or a list of them, "
                            f"got {entry.get('needs')!r}")
    for pattern in needs:
        if not any(fnmatch.fnmatchcase(s.name, pattern) for s in earlier):
            raise PipelineError(f"{where}: needs {pattern!r}, which matches no earlier stage")
    return tuple(s.name for s in earlier if any(fnmatch.fnmatchcase(s.name, pat) for pat in needs))


def _expand(where: str, template: str, notebook: str, base: dict, foreach: dict[str, list],
            upstream: tuple[str, ...]) -> list[Stage]:
    keys = list(foreach)
    stages = []
    for values in itertools.product(*(foreach[k] for k in keys)) if keys else [()]:
        item = dict(zip(keys, values))
        try:
            stage_name = template.format(**item)
        except (KeyError, IndexError, ValueError, AttributeError) as err:
            raise PipelineError(f"{where}: name {template!r}: cannot fill it from foreach "
                                f"{sorted(map(str, foreach))} ({type(err).__name__}: {err})") from None
        _stage_name(where, stage_name)
        stages.append(Stage(stage_name, notebook, {**base, **item}, upstream))
    return stages


def _stage_name(where: str, name: str) -> None:
    if not _NAME_RE.match(name) or ".." in name:
        raise PipelineError(f"{where}: stage name {name!r} is not a plain file name (letters, digits, '_', '-', "
                            "'+', '=', inner dots; no '/', no leading dot): it names runs/<preset>/<name>.ipynb")
