"""``make reproduce``: runs the numbered notebooks with papermill for a preset.

A preset (``presets/<name>.yaml``) lists stages; each stage is one notebook
run with parameters. Executed notebooks go to ``runs/<preset>/``, figures to
``figures/<preset>/`` (passed to every notebook as ``out_dir``).

A stage may expand over a list (``foreach: {objective: [l3, cmc]}`` → one
run per value, named ``02_pretraining-{objective}``) and may depend on
earlier stages (``needs: ["01_collection-*"]``, glob patterns).

Presets are validated before anything runs, and every problem is one line
naming the file, the stage and the key: YAML read strictly (a key given
twice, a tagged value such as ``!!set``, a date, ``.inf`` or a non-text key
is refused with its line), the schema (``stages`` a list of
mappings, ``foreach`` a mapping of non-empty lists, ``needs`` names or
patterns), parameter values typed against the notebook's defaults
(``steps: "ten"`` for ``steps = 200`` is refused; a ``None`` default takes
anything), and paths confined to the repository: a preset is a plain name
in ``presets/``, a notebook a file of ``notebooks/``, a stage name a plain
file name under ``runs/<preset>/``.

Stages are cached by content: a stage's key is the sha256 of its
components: the notebook's bytes, its parameters, the library's source
(:func:`cmtouch.source.library_digest`: every file of the ``cmtouch``
package, ``requirements.lock``, ``pyproject.toml``, ``policies/``), and the
keys of the stages it needs. A stage whose key matches its record in
``runs/<preset>/.stages/`` and whose outputs are as the record lists them is
skipped without starting a kernel. So a second run with nothing changed starts no
kernel; an interrupted run resumes at the first stage without a matching
record (and the stages themselves resume: collection and pretraining
continue from what is on disk); changing one objective's parameters reruns
that objective's pretraining and the stages that need it, nothing else;
editing the library reruns every stage (each resumes what it can).

Each record stores the component hashes (and the library's per-file
hashes), so ``--dry-run`` (``make reproduce DRY_RUN=1``) lists every stage
as ``cached`` or ``would run: <why>`` (never run, notebook / parameters /
library (naming the files) / upstream changed, executed notebook missing,
an output missing or changed) without starting a kernel.

A record also lists the stage's outputs, each with size, mtime and sha256:
the executed notebook and every file under ``figures/<preset>/`` and
``artifacts/<preset>/`` that the stage created or changed (see
:func:`stage_outputs`). A missing output, or one whose contents differ,
reruns the stage. When a stage starts, its record is removed and a
``.stages/<name>.running`` marker written; the record comes back only when
the stage succeeds, so an interrupted or failed rerun is never cached.

One pipeline at a time writes a runs directory (``.pipeline.lock``; a second
is refused with the holder's pid). SIGINT and SIGTERM end a run with one
line, "interrupted; rerun to resume …", after killing the stage's kernel and
removing its socket and connection files.

Every notebook that declares them receives ``preset``, ``artifacts_dir``
(``artifacts/<preset>``) and ``out_dir`` (``figures/<preset>``); a preset
may not set them.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import fnmatch
import hashlib
import itertools
import json
import math
import os
import re
import signal
import stat
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from cmtouch.files import atomic_write_json, os_error_hint, os_error_line, pid_alive, remove_stale_temps, sha256_file
from cmtouch.source import changed_files, library_digest, library_files

ROOT = Path(__file__).resolve().parent.parent
PRESETS = ROOT / "presets"
NOTEBOOKS = ROOT / "notebooks"
KERNEL = "cmtouch"
#: Parameters the pipeline passes itself (a preset setting one is an error).
INJECTED = ("preset", "artifacts_dir", "out_dir")
#: Version of the record / key layout (a record of another version is rerun).
KEY_FORMAT = 2
#: Version of the record's output list (a record without one is rerun: it cannot vouch for its outputs).
OUTPUTS_FORMAT = 1
#: Slack for the coarse file-system clock when an earlier, unfinished attempt's start decides what it wrote.
_MTIME_SLACK_NS = 50_000_000

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_+=-]*(\.[A-Za-z0-9_+=-]+)*$")
_PRESET_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
_NOTEBOOK_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*\.ipynb$")
_STAGE_KEYS = ("notebook", "name", "parameters", "foreach", "needs")


class PipelineError(RuntimeError):
    """A preset, parameter or stage problem, with a message naming it."""


@dataclass(frozen=True)
class Stage:
    """One papermill run.

    Attributes:
      name: the executed notebook's name under ``runs/<preset>/``.
      notebook: the source notebook (file name under ``notebooks/``).
      parameters: papermill parameters (``out_dir`` is added).
      needs: names of the earlier stages it depends on.
    """

    name: str
    notebook: str
    parameters: dict = field(default_factory=dict)
    needs: tuple[str, ...] = ()


@dataclass
class StagePlan:
    """What :func:`plan` decided for one stage.

    Attributes:
      stage: the stage, with the injected parameters.
      key: its content key.
      components: the key's parts (``notebook``, ``parameters``, ``library``
        hashes, ``upstream`` name → key, ``preset``, ``format``).
      cached: its record matches and its executed notebook exists.
      reasons: why it would run (empty when cached).
      out: the executed notebook's path.
      record: the stage record's path.
      library_files: the library's per-file hashes (shared by the plans of one call).
      claimed: output keys that other stages' records list (not this stage's to claim by time alone).
    """

    stage: Stage
    key: str
    components: dict[str, Any]
    cached: bool
    reasons: list[str]
    out: Path
    record: Path
    library_files: dict[str, str] = field(default_factory=dict, repr=False)
    claimed: frozenset[str] = field(default_factory=frozenset, repr=False)

    @property
    def marker(self) -> Path:
        """``.stages/<name>.running``: written when a run of the stage starts, removed when it succeeds."""
        return self.record.with_suffix(".running")

    @property
    def status(self) -> str:
        return "cached" if self.cached else "would run: " + "; ".join(self.reasons)


def available_presets() -> list[str]:
    """Names of the presets in ``presets/``."""
    return sorted(p.stem for p in PRESETS.glob("*.yaml"))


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


def _type_name(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def _type_problem(value: Any, default: Any) -> str | None:
    """Why ``value`` cannot replace ``default`` (None: it can)."""
    if default is None or default is _Any:
        return None
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, (list, tuple)):
        if not isinstance(value, list):
            return f"expected a list (the default is {default!r}), got {_type_name(value)} {value!r}"
        kinds = {type(d) for d in default}
        if len(kinds) == 1:
            for i, v in enumerate(value):
                problem = _type_problem(v, default[0])
                if problem:
                    return f"item {i}: {problem}"
        return None
    elif isinstance(default, dict):
        ok = isinstance(value, dict)
    else:
        return None
    if ok:
        return None
    want = "number" if isinstance(default, float) else _type_name(default)
    article = "an" if want == "int" else "a"
    return f"expected {article} {want} (the default is {default!r}), got {_type_name(value)} {value!r}"


class _PresetYAMLError(yaml.YAMLError):
    """A preset construct that is valid YAML but not plain data (the line is 1-based)."""

    def __init__(self, node: yaml.Node, problem: str) -> None:
        super().__init__(problem)
        self.where = _where(node)
        self.problem = problem


def _where(node: yaml.Node) -> str:
    return f"line {node.start_mark.line + 1}, column {node.start_mark.column + 1}"


class _StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` for presets: JSON data only, every key once.

    A repeated key would silently win over the first (a whole ``stages:`` list
    could vanish), and a tagged or non-JSON value (``!!set``, a date, ``.inf``,
    a non-text key) could not be passed to a notebook or hashed into a stage
    key, so both are refused with their line. Keys merged in with ``<<:`` may
    be overridden, as YAML intends.
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        first: dict[Any, str] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            if not isinstance(key, str):
                raise _PresetYAMLError(key_node, f"key {key!r} is {_type_name(key)}, not text (JSON keys are text)")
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


def _check_preset_name(name: Any) -> Path:
    if not isinstance(name, str) or not _PRESET_RE.match(name):
        raise PipelineError(f"invalid preset name {name!r}: a file name of presets/ without .yaml "
                            f"(letters, digits, '_', '-'); available: {', '.join(available_presets())}")
    path = PRESETS / f"{name}.yaml"
    if path.resolve().parent != PRESETS.resolve():
        raise PipelineError(f"preset {name!r} resolves outside {PRESETS} ({path.resolve()})")
    if not path.is_file():
        raise PipelineError(f"unknown preset {name!r}; available: {', '.join(available_presets())}")
    return path


def _notebook_path(where: str, notebook: Any) -> Path:
    if not isinstance(notebook, str):
        raise PipelineError(f"{where}: 'notebook' must be a file name of notebooks/, "
                            f"got {_type_name(notebook)} {notebook!r}")
    if not _NOTEBOOK_RE.match(notebook):
        raise PipelineError(f"{where}: notebook {notebook!r} is not a plain .ipynb file name of notebooks/")
    nb = NOTEBOOKS / notebook
    if nb.resolve().parent != NOTEBOOKS.resolve():
        raise PipelineError(f"{where}: notebook {notebook!r} resolves outside {NOTEBOOKS} ({nb.resolve()})")
    if not nb.is_file():
        raise PipelineError(f"{where}: notebook {notebook!r} not found in notebooks/")
    return nb


def _check_stage_name(where: str, name: str) -> None:
    if not _NAME_RE.match(name) or ".." in name:
        raise PipelineError(f"{where}: stage name {name!r} is not a plain file name (letters, digits, '_', '-', "
                            "'+', '=', inner dots; no '/', no leading dot): it names runs/<preset>/<name>.ipynb")


def load_preset(name: str) -> list[Stage]:
    """Reads, expands and validates a preset.

    Raises:
      PipelineError: unknown or invalid preset name, malformed file, a key of
        the wrong type, unknown notebook or parameter, a value whose type
        differs from the notebook's default, a path outside the repository's
        ``presets/``, ``notebooks/``, ``runs/<preset>/``, or a ``needs``
        that matches no earlier stage. The message names file, stage, key.
    """
    path = _check_preset_name(name)
    try:
        raw = yaml.load(path.read_text(), Loader=_StrictLoader)  # noqa: S506 (a SafeLoader, stricter)
    except _PresetYAMLError as err:
        raise PipelineError(f"{path}: {err.where}: {err.problem}") from None
    except yaml.YAMLError as err:
        raise PipelineError(f"{path}: not valid YAML: {' '.join(str(err).split())}") from err
    except (OSError, UnicodeDecodeError) as err:
        raise PipelineError(f"{path}: cannot read ({err})") from err
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise PipelineError(f"{path}: expected a mapping with 'stages', got {_type_name(raw)}")
    unknown = set(raw) - {"description", "stages"}
    if unknown:
        raise PipelineError(f"{path}: unknown top-level keys {sorted(map(str, unknown))}; valid: description, stages")
    if raw.get("description") is not None and not isinstance(raw["description"], str):
        raise PipelineError(f"{path}: 'description' must be text, got {_type_name(raw['description'])}")
    entries = raw.get("stages")
    if entries is None:
        entries = []
    if not isinstance(entries, list):
        raise PipelineError(f"{path}: 'stages' must be a list of stage mappings, got {_type_name(entries)} {entries!r}")
    stages: list[Stage] = []
    for i, entry in enumerate(entries):
        where = f"{path}: stage {i}"
        if not isinstance(entry, dict):
            raise PipelineError(f"{where}: expected a mapping with a 'notebook', got {_type_name(entry)} {entry!r}")
        if "notebook" not in entry:
            raise PipelineError(f"{where} needs a 'notebook'")
        bad = set(entry) - set(_STAGE_KEYS)
        if bad:
            raise PipelineError(f"{where}: unknown keys {sorted(map(str, bad))}; valid: {', '.join(_STAGE_KEYS)}")
        nb = _notebook_path(where, entry["notebook"])
        where = f"{where} ({entry['notebook']})"
        defaults = notebook_defaults(nb)
        base = entry.get("parameters")
        base = {} if base is None else base
        if not isinstance(base, dict):
            raise PipelineError(f"{where}: 'parameters' must be a mapping, got {_type_name(base)} {base!r}")
        foreach = entry.get("foreach")
        foreach = {} if foreach is None else foreach
        if not isinstance(foreach, dict):
            raise PipelineError(f"{where}: 'foreach' must be a mapping of parameter → list, "
                                f"got {_type_name(foreach)} {foreach!r}")
        for k, values in foreach.items():
            if not isinstance(values, list):
                hint = f"; for one value write [{values}]" if isinstance(values, (str, int, float)) else ""
                raise PipelineError(f"{where}: foreach.{k} must be a list of values, got {_type_name(values)} "
                                    f"{values!r}{hint}")
            if not values:
                raise PipelineError(f"{where}: foreach.{k} is an empty list (the stage would not run)")
        extra = (set(base) | set(foreach)) - set(defaults)
        if extra:
            raise PipelineError(f"{where}: unknown parameters {sorted(map(str, extra))}; "
                                f"the notebook takes: {', '.join(sorted(defaults))}")
        reserved = sorted((set(base) | set(foreach)) & set(INJECTED))
        if reserved:
            raise PipelineError(f"{where}: parameters {reserved} are set by the pipeline (preset, artifacts/<preset>, "
                                "figures/<preset>); remove them from the preset")
        for k, v in base.items():
            problem = _type_problem(v, defaults[k])
            if problem:
                raise PipelineError(f"{where}: parameters.{k}: {problem}")
        for k, values in foreach.items():
            for j, v in enumerate(values):
                problem = _type_problem(v, defaults[k])
                if problem:
                    raise PipelineError(f"{where}: foreach.{k}[{j}]: {problem}")
        template = entry.get("name")
        if template is None:
            template = nb.stem + "".join(f"-{{{k}}}" for k in foreach)
        elif not isinstance(template, str):
            raise PipelineError(f"{where}: 'name' must be text, got {_type_name(template)} {template!r}")
        needs = entry.get("needs")
        needs = [] if needs is None else [needs] if isinstance(needs, str) else needs
        if not isinstance(needs, list) or not all(isinstance(p, str) for p in needs):
            raise PipelineError(f"{where}: 'needs' must be a stage name or pattern, or a list of them, "
                                f"got {entry.get('needs')!r}")
        for pattern in needs:
            if not any(fnmatch.fnmatchcase(s.name, pattern) for s in stages):
                raise PipelineError(f"{where}: needs {pattern!r}, which matches no earlier stage")
        keys = list(foreach)
        upstream = tuple(s.name for s in stages if any(fnmatch.fnmatchcase(s.name, pat) for pat in needs))
        for values in itertools.product(*(foreach[k] for k in keys)) if keys else [()]:
            item = dict(zip(keys, values))
            try:
                stage_name = template.format(**item)
            except (KeyError, IndexError, ValueError, AttributeError) as err:
                raise PipelineError(f"{where}: name {template!r}: cannot fill it from foreach "
                                    f"{sorted(map(str, foreach))} ({type(err).__name__}: {err})") from None
            _check_stage_name(where, stage_name)
            stages.append(Stage(stage_name, entry["notebook"], {**base, **item}, upstream))
    if not stages:
        raise PipelineError(f"{path}: no stages")
    names = [s.name for s in stages]
    if len(set(names)) != len(names):
        raise PipelineError(f"{path}: duplicate stage names {sorted({n for n in names if names.count(n) > 1})}")
    return stages


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def stage_components(stage: Stage, preset: str, upstream: dict[str, str] | None = None,
                     library: str | None = None) -> dict[str, Any]:
    """The parts of a stage's key: notebook, parameters, library, upstream keys (each a hash)."""
    try:
        notebook = _sha((NOTEBOOKS / stage.notebook).read_bytes())
    except OSError as err:
        raise PipelineError(f"stage {stage.name}: cannot read {NOTEBOOKS / stage.notebook} ({err})") from err
    return {
        "format": KEY_FORMAT,
        "preset": preset,
        "notebook": notebook,
        "parameters": _sha(json.dumps(stage.parameters, sort_keys=True, default=str).encode()),
        "library": library if library is not None else library_digest(),
        "upstream": {name: (upstream or {})[name] for name in sorted(stage.needs)},
    }


def stage_key(stage: Stage, preset: str, upstream: dict[str, str] | None = None, library: str | None = None) -> str:
    """Content hash of a stage: notebook bytes, parameters, library source, upstream keys."""
    components = stage_components(stage, preset, upstream, library)
    return _sha(json.dumps(components, sort_keys=True).encode())


def _read_record(path: Path) -> tuple[dict | None, str | None]:
    if not path.is_file():
        return None, None
    try:
        record = json.loads(path.read_text())
        if not isinstance(record, dict):
            raise ValueError("not a mapping")
        return record, None
    except (OSError, ValueError) as err:
        return None, f"unreadable record {path} ({err})"


def _reasons(record: dict | None, problem: str | None, components: dict, key: str, out: Path,
             library: dict[str, str], params: dict, unfinished: bool = False) -> list[str]:
    if problem:
        return [problem]
    if record is None:
        return ["the last run of it did not finish (no record)" if unfinished else "never run (no record)"]
    reasons = []
    if record.get("key") != key:
        old = record.get("components")
        if not isinstance(old, dict) or old.get("format") != KEY_FORMAT:
            reasons.append("record from an older pipeline (no component hashes)")
        else:
            if old.get("notebook") != components["notebook"]:
                reasons.append("notebook changed")
            if old.get("parameters") != components["parameters"]:
                before = record.get("parameters") if isinstance(record.get("parameters"), dict) else {}
                diff = sorted(k for k in set(before) | set(params) if before.get(k) != params.get(k))
                reasons.append(f"parameters changed ({', '.join(diff)})" if diff else "parameters changed")
            if old.get("library") != components["library"]:
                files = changed_files(record.get("library_files") or {}, library) if record.get("library_files") else []
                shown = ", ".join(files[:3]) + (f", +{len(files) - 3} more" if len(files) > 3 else "")
                reasons.append(f"library changed ({shown})" if files else "library changed")
            old_up = old.get("upstream") or {}
            ups = sorted(n for n in set(old_up) | set(components["upstream"])
                         if old_up.get(n) != components["upstream"].get(n))
            if ups:
                shown = ", ".join(ups[:3]) + (f", +{len(ups) - 3} more" if len(ups) > 3 else "")
                reasons.append(f"upstream changed ({shown})")
            if old.get("preset") != components["preset"]:
                reasons.append("preset name changed")
            if not reasons:
                reasons.append("key changed")
    if not out.is_file():
        reasons.append(f"executed notebook {out} missing")
    return reasons


# --------------------------------------------------------------------------
# Stage outputs: what a stage wrote under figures/, artifacts/ and runs/, with digests.
#
# A record lists the files its stage created or changed (found by comparing the
# directories before and after the run, by size and mtime; for an earlier attempt
# that did not finish, by mtime since it started) and the executed notebook, each
# with size, mtime and sha256. A listed file that is missing, or whose contents
# differ, makes the stage run again. A file that a later stage rewrote (a shared
# cache) is checked against the latest record that lists it only, so two stages
# never rerun each other in turn. Dot-files (locks, temporaries, caches), run
# directories moved aside (``*.replaced-<n>``) and the pipeline's own record export
# (figures/<preset>/notebooks/) are not outputs.


#: A run directory that pretraining moved aside (``<out>.replaced-<n>``, never deleted): kept, not an output.
_REPLACED_RE = re.compile(r"\.replaced-\d+$")


def _roots(ctx: Context) -> dict[str, Path]:
    return {"figures": ctx.figures_dir, "artifacts": ctx.artifacts_dir, "runs": ctx.runs_dir}


def _output_path(ctx: Context, key: str) -> Path:
    root, _, rel = key.partition("/")
    return _roots(ctx)[root] / rel


def snapshot(ctx: Context) -> dict[str, tuple[int, int]]:
    """Output key (``figures/<rel>``, ``artifacts/<rel>``) → (size, mtime_ns) of every file a stage may write.

    Symlinks count as themselves (``lstat``: a link into a release is not followed).
    """
    roots = {name: path for name, path in _roots(ctx).items() if name != "runs"}
    skip = {os.path.realpath(p) for p in (ctx.runs_dir, ctx.figures_dir / "notebooks")}
    resolved = {name: os.path.realpath(p) for name, p in roots.items()}
    out: dict[str, tuple[int, int]] = {}
    for name, root in roots.items():
        others = {r for n, r in resolved.items() if n != name} | skip
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and not _REPLACED_RE.search(d)
                                 and os.path.realpath(os.path.join(dirpath, d)) not in others)
            for fname in filenames:
                if fname.startswith("."):
                    continue
                full = os.path.join(dirpath, fname)
                try:
                    st = os.lstat(full)
                except FileNotFoundError:
                    continue
                out[f"{name}/{os.path.relpath(full, root)}"] = (st.st_size, st.st_mtime_ns)
    return out


def _digest(path: Path) -> dict[str, Any]:
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        return {"link": os.readlink(path), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns}
    return {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha256_file(path)}


def _output_state(path: Path, want: dict[str, Any]) -> str | None:
    """None when ``path`` still holds what ``want`` (a record's digest) says, else ``missing`` / ``changed``."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return "missing"
    if "link" in want:
        return None if stat.S_ISLNK(st.st_mode) and os.readlink(path) == want["link"] else "changed"
    if stat.S_ISLNK(st.st_mode) or st.st_size != want.get("bytes"):
        return "changed"
    if st.st_mtime_ns == want.get("mtime_ns"):
        return None
    return None if sha256_file(path) == want.get("sha256") else "changed"  # touched, perhaps not changed


def _listed(what: str, paths: list[str]) -> str:
    shown = ", ".join(paths[:3]) + (f", +{len(paths) - 3} more" if len(paths) > 3 else "")
    return f"{what} {shown}"


def _output_reasons(ctx: Context, name: str, record: dict, latest: dict[str, str], out: Path) -> list[str]:
    """Why the outputs ``record`` lists no longer vouch for the stage (empty: they do)."""
    outputs = record.get("outputs")
    components = record.get("components")
    if not isinstance(components, dict) or components.get("format") != KEY_FORMAT:
        return []  # named already: "record from an older pipeline (no component hashes)"
    if record.get("outputs_format") != OUTPUTS_FORMAT or not isinstance(outputs, dict):
        return ["record from an older pipeline (lists no outputs)"]
    missing, changed = [], []
    for key, want in sorted(outputs.items()):
        path = _output_path(ctx, key)
        if path == out and not out.is_file():
            continue  # named already: "executed notebook … missing"
        state = _output_state(path, want if isinstance(want, dict) else {})
        if state == "missing":
            missing.append(str(path))
        elif state == "changed" and latest.get(key, name) == name:
            changed.append(str(path))
    reasons = []
    if missing:
        reasons.append(_listed("output missing:" if len(missing) == 1 else "outputs missing:", missing))
    if changed:
        reasons.append(_listed("output changed:" if len(changed) == 1 else "outputs changed:", changed))
    return reasons


def _latest_claims(records: dict[str, dict | None]) -> dict[str, str]:
    """Output key → the stage whose record lists it and finished last."""
    best: dict[str, tuple[float, str]] = {}
    for name, record in records.items():
        outputs = record.get("outputs") if record else None
        if not isinstance(outputs, dict):
            continue
        finished = float(record.get("finished") or 0.0) if record else 0.0
        for key in outputs:
            if key not in best or finished >= best[key][0]:
                best[key] = (finished, name)
    return {key: name for key, (_, name) in best.items()}


def stage_outputs(ctx: Context, before: dict[str, tuple[int, int]], out: Path, since_ns: int | None = None,
                  claimed: frozenset[str] = frozenset()) -> dict[str, dict[str, Any]]:
    """The outputs of a stage that just succeeded, with their digests.

    Args:
      ctx: the run's directories.
      before: :func:`snapshot` taken before the stage ran.
      out: the executed notebook.
      since_ns: when an earlier attempt of the stage started that did not finish: files changed since then
        count too (its shards, its checkpoints), unless another stage's record lists them.
      claimed: output keys other stages' records list.

    Returns:
      Output key → digest.
    """
    after = snapshot(ctx)
    keys = {k for k, v in after.items() if before.get(k) != v}
    if since_ns is not None:
        keys |= {k for k, (_, mtime) in after.items() if mtime >= since_ns - _MTIME_SLACK_NS and k not in claimed}
    keys.add(f"runs/{os.path.relpath(out, ctx.runs_dir)}")
    found = {}
    for key in sorted(keys):
        try:
            found[key] = _digest(_output_path(ctx, key))
        except FileNotFoundError:
            continue  # removed again by the stage itself
    return found


@dataclass
class Context:
    """Where a preset's run reads and writes (see :func:`run`)."""

    preset: str
    runs_dir: Path
    figures_dir: Path
    artifacts_dir: Path

    @property
    def records(self) -> Path:
        return self.runs_dir / ".stages"


def make_context(preset: str, runs_dir: Path | None = None, figures_dir: Path | None = None,
                 artifacts_dir: Path | None = None) -> Context:
    """Default directories of a preset (``runs/<preset>``, ``figures/<preset>``, ``artifacts/<preset>``)."""
    from cmtouch.paths import artifacts_dir as default_artifacts

    _check_preset_name(preset)
    return Context(preset, Path(runs_dir or ROOT / "runs" / preset), Path(figures_dir or ROOT / "figures" / preset),
                   Path(artifacts_dir) if artifacts_dir else Path(default_artifacts(preset)))


def plan(ctx: Context, force: bool = False, stages: list[Stage] | None = None) -> list[StagePlan]:
    """Decides, for every stage, cached or would run and why; starts no kernel, writes nothing."""
    stages = load_preset(ctx.preset) if stages is None else stages
    files = library_files()
    library = library_digest(files)
    keys: dict[str, str] = {}
    out_plans = []
    read = {stage.name: _read_record(ctx.records / f"{stage.name}.json") for stage in stages}
    latest = _latest_claims({name: record for name, (record, _) in read.items()})
    for stage in stages:
        declared = notebook_parameters(NOTEBOOKS / stage.notebook)
        injected = {"preset": ctx.preset, "artifacts_dir": str(ctx.artifacts_dir), "out_dir": str(ctx.figures_dir)}
        params = {**stage.parameters, **{k: v for k, v in injected.items() if k in declared}}
        full = Stage(stage.name, stage.notebook, params, stage.needs)
        components = stage_components(full, ctx.preset, keys, library)
        key = _sha(json.dumps(components, sort_keys=True).encode())
        keys[stage.name] = key
        out = ctx.runs_dir / f"{stage.name}.ipynb"
        record_path = ctx.records / f"{stage.name}.json"
        record, problem = read[stage.name]
        unfinished = record_path.with_suffix(".running").is_file()
        reasons = _reasons(record, problem, components, key, out, files, params, unfinished)
        if record is not None and not problem:
            reasons += _output_reasons(ctx, stage.name, record, latest, out)
        if force:
            reasons = ["forced (--force)"] + reasons
        claimed = frozenset(k for k, owner in latest.items() if owner != stage.name)
        out_plans.append(StagePlan(full, key, components, not reasons, reasons, out, record_path, files, claimed))
    return out_plans


def _writable(path: Path, what: str) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise PipelineError(f"cannot create {what} {path}: {err.strerror or err}") from err


#: Set by SIGINT / SIGTERM (see :func:`interruptible`): kernels are then killed, not asked to shut down.
_INTERRUPTED: list[int] = []
#: Kernel managers of this process whose kernels may still run (see :func:`_stop_kernels`).
_KERNEL_MANAGERS: list[Any] = []
_SOCKET_RE = re.compile(r"^cmtouch-kernel-(?P<pid>\d+)-\d+$")


def _socket_kernel_manager() -> type:
    """A kernel manager whose kernels talk over Unix sockets, not TCP.

    With TCP the kernel opens ports on the machine that any local user can reach, and
    ipykernel ≥ 7 prints a warning about it into the log of every stage. The socket files
    go to the temporary directory (short paths: a socket path is limited to ~100 bytes)
    and are removed by jupyter_client when the kernel stops, and by :func:`_stop_kernels`
    when it is killed. After an interrupt the kernel is killed at once: asked to shut down
    while a cell runs, it would print a ``ZMQError`` traceback on the way out.
    """
    from jupyter_client.manager import AsyncKernelManager

    class SocketKernelManager(AsyncKernelManager):
        def __init__(self, **kwargs: Any) -> None:
            kwargs.setdefault("transport", "ipc")
            kwargs.setdefault("ip", os.path.join(tempfile.gettempdir(), f"cmtouch-kernel-{os.getpid()}"))
            super().__init__(**kwargs)
            _KERNEL_MANAGERS.append(self)

        async def shutdown_kernel(self, now: bool = False, restart: bool = False) -> None:  # type: ignore[override]
            await super().shutdown_kernel(now=now or bool(_INTERRUPTED), restart=restart)

    return SocketKernelManager


def _stop_kernels() -> None:
    """Kills the kernels this process started that still run and removes their files (connection file,
    sockets): after a stage, and above all after an interrupt, which may leave papermill no time to."""
    while _KERNEL_MANAGERS:
        km = _KERNEL_MANAGERS.pop()
        proc = getattr(getattr(km, "provisioner", None), "process", None)
        if proc is not None and proc.poll() is None:
            proc.kill()
            with contextlib.suppress(Exception):
                proc.wait(timeout=10)
        for cleanup in ("cleanup_connection_file", "cleanup_ipc_files"):
            with contextlib.suppress(Exception):
                getattr(km, cleanup)()
    remove_kernel_sockets()


def remove_kernel_sockets() -> list[Path]:
    """Removes the kernel socket files (``cmtouch-kernel-<pid>-<n>`` in the temporary directory) of this
    process, and those of pipelines no longer alive (killed with SIGKILL); returns what it removed.

    Another pipeline's socket is removed only when its pid is gone and nothing listens on it (a pid
    namespace that shares the temporary directory hides live pids)."""
    removed = []
    tmp = Path(tempfile.gettempdir())
    for path in tmp.glob("cmtouch-kernel-*-*"):
        m = _SOCKET_RE.match(path.name)
        if m is None:
            continue
        pid = int(m["pid"])
        try:
            if not stat.S_ISSOCK(path.lstat().st_mode):
                continue
            if pid != os.getpid() and (pid_alive(pid) or _listening(path)):
                continue
            path.unlink()
        except OSError:
            continue
        removed.append(path)
    return removed


def _listening(path: Path) -> bool:
    """Whether a process accepts connections on the Unix socket ``path``."""
    import socket

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        try:
            s.connect(str(path))
        except OSError:
            return False
        return True


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """SIGINT and SIGTERM raise ``KeyboardInterrupt`` in the main thread, once; the kernels are then killed.

    Without it SIGTERM ends the process at once, leaving its kernel's sockets behind. A second
    signal during the clean-up is ignored (it would interrupt the clean-up). ``_INTERRUPTED`` holds the
    signal's number, for the exit status (128 + n).
    """
    _INTERRUPTED.clear()

    def quiet(signum: int, frame: Any) -> None:
        pass

    def handler(signum: int, frame: Any) -> None:
        _INTERRUPTED.append(signum)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, quiet)
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def execute_stage(ctx: Context, p: StagePlan, label: str) -> None:
    """Runs one planned stage with papermill and writes its record.

    Raises:
      PipelineError: a failing cell (naming the executed notebook), or a
        write that failed (full disk, permissions), naming the path.
    """
    import papermill as pm

    stage = p.stage
    print(f"{label} {stage.name}: running {stage.notebook} ({'; '.join(p.reasons)})", flush=True)
    start = time.time()
    since_ns = _invalidate(p)
    before = snapshot(ctx)
    try:
        pm.execute_notebook(str(NOTEBOOKS / stage.notebook), str(p.out), parameters=stage.parameters,
                            kernel_name=KERNEL, cwd=str(ROOT), progress_bar=False,
                            kernel_manager_class=_socket_kernel_manager())
    except pm.PapermillExecutionError as err:
        raise PipelineError(f"stage {stage.name} failed; executed notebook: {p.out}\n{err}") from err
    except OSError as err:
        err.filename = err.filename or str(p.out)
        raise PipelineError(f"stage {stage.name}: {os_error_line(err)} (executed notebook: {p.out})") from err
    finally:
        _stop_kernels()
    outputs = stage_outputs(ctx, before, p.out, since_ns, p.claimed)
    try:
        atomic_write_json(p.record, {"key": p.key, "components": p.components, "library_files": p.library_files,
                                     "seconds": round(time.time() - start, 1), "parameters": stage.parameters,
                                     "needs": list(stage.needs), "finished": time.time(),
                                     "outputs_format": OUTPUTS_FORMAT, "outputs": outputs})
    except OSError as err:
        err.filename = str(p.record)
        hint = os_error_hint(err) or "rerun to resume"
        raise PipelineError(f"stage {stage.name}: cannot write its record {p.record}: {err.strerror or err}; "
                            f"{hint}") from err
    p.marker.unlink(missing_ok=True)
    print(f"{label} {stage.name}: done in {time.time() - start:.0f} s", flush=True)


def _invalidate(p: StagePlan) -> int | None:
    """Marks the stage as running and removes its record, before anything of it runs: an interrupted or
    failed rerun then leaves no record that could call it cached.

    Returns:
      When an earlier attempt that did not finish started (ns), or None (its files count as outputs too).
    """
    earlier = None
    try:
        earlier = int(json.loads(p.marker.read_text())["started_ns"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    try:
        atomic_write_json(p.marker, {"started_ns": earlier if earlier is not None else time.time_ns(),
                                     "pid": os.getpid()})
        p.record.unlink(missing_ok=True)
    except OSError as err:
        err.filename = err.filename or str(p.record)
        raise PipelineError(f"stage {p.stage.name}: {os_error_line(err)}") from err
    return earlier


def dry_run(preset: str, runs_dir: Path | None = None, figures_dir: Path | None = None, force: bool = False,
            artifacts_dir: Path | None = None, file=None) -> list[StagePlan]:
    """Prints every stage as ``cached`` or ``would run: <why>``; starts no kernel, writes nothing.

    Returns:
      The plans (``StagePlan.cached``, ``.reasons``).
    """
    ctx = make_context(preset, runs_dir, figures_dir, artifacts_dir)
    plans = plan(ctx, force)
    file = sys.stdout if file is None else file
    for number, p in enumerate(plans, 1):
        print(f"[{preset} {number}/{len(plans)}] {p.stage.name}: {p.status}", file=file)
    n = sum(not p.cached for p in plans)
    print(f"[{preset}] dry run: {n} of {len(plans)} stage(s) would run", file=file)
    return plans


def run(preset: str, runs_dir: Path | None = None, figures_dir: Path | None = None, force: bool = False,
        artifacts_dir: Path | None = None) -> list[str]:
    """Runs (or skips) every stage of a preset.

    Args:
      preset: preset name.
      runs_dir: where executed notebooks go (default ``runs/<preset>``).
      figures_dir: where figures go (default ``figures/<preset>``).
      force: rerun cached stages too.
      artifacts_dir: datasets, checkpoints, results (default
        ``artifacts/<preset>``, or ``$CMTOUCH_HOME/<preset>``).

    Returns:
      The names of the stages that were executed (not skipped).

    Raises:
      PipelineError: a bad preset, a failing cell (with the executed
        notebook's path), or a failed write (naming the path).
    """
    from cmtouch.locks import DirectoryLock

    ctx = make_context(preset, runs_dir, figures_dir, artifacts_dir)
    stages = load_preset(preset)  # a bad preset is refused before anything is created
    _writable(ctx.records, "the stage records directory")
    # One pipeline at a time in a runs directory (a second `make reproduce` is told the holder's pid).
    with DirectoryLock(ctx.runs_dir, name=".pipeline.lock", what="pipeline run"):
        return _run_locked(ctx, stages, force)


def _run_locked(ctx: Context, stages: list[Stage], force: bool) -> list[str]:
    preset = ctx.preset
    plans = plan(ctx, force, stages)
    _writable(ctx.figures_dir, "the figures directory")
    for d in (ctx.runs_dir, ctx.records):
        remove_stale_temps(d)  # left by a pipeline killed mid-write
    remove_kernel_sockets()  # left by a pipeline killed with SIGKILL
    executed = []
    for number, p in enumerate(plans, 1):
        label = f"[{preset} {number}/{len(plans)}]"
        if p.cached:
            print(f"{label} {p.stage.name}: cached, skipped")
            continue
        execute_stage(ctx, p, label)
        executed.append(p.stage.name)
    if executed or not (ctx.figures_dir / "notebooks" / "index.md").is_file():
        # The readable record: the executed notebooks, cleaned, under figures/<preset>/notebooks/.
        from cmtouch.report.notebook_record import export_record

        export_record(preset, ctx.runs_dir, ctx.figures_dir / "notebooks")
        print(f"[{preset}] executed notebooks → {ctx.figures_dir / 'notebooks'}")
    return executed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cmtouch.pipeline", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", help=f"one of: {', '.join(available_presets())}")
    parser.add_argument("--runs-dir", type=Path)
    parser.add_argument("--figures-dir", type=Path)
    parser.add_argument("--artifacts-dir", type=Path)
    parser.add_argument("--force", action="store_true", help="rerun cached stages")
    parser.add_argument("--dry-run", action="store_true",
                        help="list each stage as cached or 'would run: <why>'; start no kernel, write nothing")
    args = parser.parse_args(argv)
    from cmtouch.locks import LockedError

    try:
        with interruptible():
            return _main(args)
    except LockedError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # a signal after the run's own handling (during the clean-up)
        print("interrupted; rerun to resume at the first stage without a record", file=sys.stderr)
        return 128 + (_INTERRUPTED[0] if _INTERRUPTED else signal.SIGINT)


def _main(args: argparse.Namespace) -> int:
    try:
        if args.dry_run:
            dry_run(args.preset, args.runs_dir, args.figures_dir, args.force, args.artifacts_dir)
        else:
            run(args.preset, args.runs_dir, args.figures_dir, args.force, args.artifacts_dir)
    except PipelineError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except OSError as err:
        print(f"error: {os_error_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted; rerun to resume at the first stage without a record", file=sys.stderr)
        return 128 + (_INTERRUPTED[0] if _INTERRUPTED else signal.SIGINT)
    return 0


if __name__ == "__main__":
    sys.exit(main())
