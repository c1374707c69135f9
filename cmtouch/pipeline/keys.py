"""A stage's content key, its record, and why a record does not match.

A stage's key is the sha256 of its components: the notebook's bytes, its
parameters (but not :data:`EXECUTION_ONLY` ones), the part of the library's source it depends on (the modules its
notebook imports, transitively, and what every stage depends on:
:func:`cmtouch.source.stage_library_files`), the preset's name, the keys of
the stages it needs, and the content of the committed files its ``reads``
parameter names (another preset's tables). Its record
(``runs/<preset>/.stages/<name>.json``) stores the components and that part's
per-file hashes, so a mismatch can be named: notebook, parameters (which),
library (which files), upstream (which stages) changed.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from cmtouch.files import sha256_file
from cmtouch.paths import resolve
from cmtouch.pipeline.notebook import notebook_defaults
from cmtouch.pipeline.stage import PipelineError, Stage
from cmtouch.source import changed_files, library_digest, stage_library_files

#: Version of the record / key layout (a record of another version is rerun). 3: the library component
#: is the stage's part of the library (2: all of it). 4: execution-only parameters left out.
KEY_FORMAT = 4

#: Parameters that say how a stage spreads its work over processes, never what it writes: every
#: notebook's ``workers`` writes the same files as one process (collection: tests/test_collect_runner.py,
#: pretraining: tests/test_pretrain_plan.py and tests/test_scaling.py, few-shot and scaling scores:
#: tests/test_evaluate_workers.py and tests/test_scaling.py). They are left out of the key, so moving a
#: preset to a machine with more cores reruns nothing. ``num_threads`` stays in: a torch op's thread
#: count can change its float summation order.
EXECUTION_ONLY: frozenset[str] = frozenset({"workers"})


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


#: The notebook parameter that lists committed files the notebook reads and no stage of its preset writes
#: (repo-relative, e.g. the scaling study's tables that 04_tables cites): the key holds their content.
READS = "reads"
MISSING = "missing"


def read_digests(stage: Stage, notebooks: Path) -> dict[str, str]:
    """Path → sha256 (or ``"missing"``) of the files the stage's ``reads`` parameter (or its notebook's
    default) names; empty when it names none."""
    value = stage.parameters[READS] if READS in stage.parameters else \
        notebook_defaults(notebooks / stage.notebook).get(READS, [])
    if not isinstance(value, (list, tuple)) or not all(isinstance(p, str) for p in value):
        raise PipelineError(f"stage {stage.name}: '{READS}' must be a list of file paths, got {value!r}")
    files = {p: resolve(p) for p in value}
    return {p: sha256_file(f) if f.is_file() else MISSING for p, f in files.items()}


def stage_components(stage: Stage, preset: str, notebooks: Path, upstream: dict[str, str] | None = None,
                     library: str | None = None) -> dict[str, Any]:
    """The parts of a stage's key: notebook, parameters, library, upstream keys (each a hash).

    Args:
      stage: the stage, with the parameters the pipeline passes.
      preset: the preset's name.
      notebooks: the directory of the stage's notebook.
      upstream: stage name → key, for the stages it needs.
      library: :func:`cmtouch.source.library_digest` of the stage's
        :func:`cmtouch.source.stage_library_files` (computed when not given).
    """
    try:
        notebook = sha((notebooks / stage.notebook).read_bytes())
    except OSError as err:
        raise PipelineError(f"stage {stage.name}: cannot read {notebooks / stage.notebook} ({err})") from err
    components = {
        "format": KEY_FORMAT,
        "preset": preset,
        "notebook": notebook,
        "parameters": sha(json.dumps({k: v for k, v in stage.parameters.items() if k not in EXECUTION_ONLY},
                                     sort_keys=True, default=str).encode()),
        "library": library if library is not None else library_digest(stage_library_files(notebooks / stage.notebook)),
        "upstream": {name: (upstream or {})[name] for name in sorted(stage.needs)},
    }
    reads = read_digests(stage, notebooks)
    return {**components, READS: reads} if reads else components  # no reads: the key of a stage without them


def components_key(components: dict[str, Any]) -> str:
    """The key of :func:`stage_components`."""
    return sha(json.dumps(components, sort_keys=True).encode())


def stage_key(stage: Stage, preset: str, notebooks: Path, upstream: dict[str, str] | None = None,
              library: str | None = None) -> str:
    """Content hash of a stage: notebook bytes, parameters, library source, upstream keys."""
    return components_key(stage_components(stage, preset, notebooks, upstream, library))


def read_record(path: Path) -> tuple[dict | None, str | None]:
    """A stage's record (None when there is none) and why it cannot be read (None when it can)."""
    if not path.is_file():
        return None, None
    try:
        record = json.loads(path.read_text())
        if not isinstance(record, dict):
            raise ValueError("not a mapping")
        return record, None
    except (OSError, ValueError) as err:
        return None, f"unreadable record {path} ({err})"


def shortlist(names: list[str]) -> str:
    """The first three names, comma-separated (``+n more`` for the rest)."""
    return ", ".join(names[:3]) + (f", +{len(names) - 3} more" if len(names) > 3 else "")


def record_reasons(record: dict | None, problem: str | None, components: dict, key: str, out: Path,
                   library: dict[str, str], params: dict, unfinished: bool = False) -> list[str]:
    """Why ``record`` does not vouch for a stage of this key (empty: it does, outputs aside).

    Args:
      record, problem: what :func:`read_record` returned.
      components, key: the stage's :func:`stage_components` and key now.
      out: the executed notebook.
      library: per-file hashes of the stage's part of the library now.
      params: the stage's parameters now.
      unfinished: a run of the stage started and did not finish (its ``.running`` marker).
    """
    if problem:
        return [problem]
    if record is None:
        return ["the last run of it did not finish (no record)" if unfinished else "never run (no record)"]
    reasons = []
    if record.get("key") != key:
        old = record.get("components")
        if not isinstance(old, dict) or "format" not in old:
            reasons.append("record from an older pipeline (no component hashes)")
        elif old.get("format") != KEY_FORMAT:
            reasons.append(f"record from an older pipeline (key format {old.get('format')}, now {KEY_FORMAT})")
        else:
            reasons += _changed_components(record, old, components, library, params) or ["key changed"]
    if not out.is_file():
        reasons.append(f"executed notebook {out} missing")
    return reasons


def _changed_components(record: dict, old: dict, components: dict, library: dict[str, str],
                        params: dict) -> list[str]:
    """The components of the record's key (``old``) that differ from ``components``, each named."""
    reasons = []
    if old.get("notebook") != components["notebook"]:
        reasons.append("notebook changed")
    if old.get("parameters") != components["parameters"]:
        before = record.get("parameters")
        before = before if isinstance(before, dict) else {}
        diff = sorted(k for k in set(before) | set(params)
                      if before.get(k) != params.get(k) and k not in EXECUTION_ONLY)
        reasons.append(f"parameters changed ({', '.join(diff)})" if diff else "parameters changed")
    if old.get("library") != components["library"]:
        files = changed_files(record.get("library_files") or {}, library) if record.get("library_files") else []
        reasons.append(f"library changed ({shortlist(files)})" if files else "library changed")
    old_up = old.get("upstream") or {}
    ups = sorted(n for n in set(old_up) | set(components["upstream"])
                 if old_up.get(n) != components["upstream"].get(n))
    if ups:
        reasons.append(f"upstream changed ({shortlist(ups)})")
    old_reads, reads = old.get(READS) or {}, components.get(READS) or {}
    changed = sorted(p for p in set(old_reads) | set(reads) if old_reads.get(p) != reads.get(p))
    if changed:
        reasons.append(f"read files changed ({shortlist(changed)})")
    if old.get("preset") != components["preset"]:
        reasons.append("preset name changed")
    return reasons
