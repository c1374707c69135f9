"""The library's source as a hash: what a cached result must be invalidated by.

A stage of the pipeline (or a checkpoint, a feature cache) computed with
one version of the code must not be reused after the code changed: editing
``cmtouch/objectives/cmc.py`` or ``cmtouch/sim/env.py``, re-pinning
``requirements.lock``, or retraining the exploration policy changes
:func:`library_digest`. :func:`library_files` gives the per-file hashes, so
a record can name *which* file changed (:func:`changed_files`).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path

from cmtouch.files import sha256_file

__all__ = ["LIBRARY_PARTS", "REPO_ROOT", "changed_files", "library_digest", "library_files"]

REPO_ROOT = Path(__file__).resolve().parent.parent
#: What the library is, relative to the repository: the package (code and assets), the pinned
#: environment, the packaging metadata, the trained exploration policy.
LIBRARY_PARTS = ("cmtouch", "requirements.lock", "pyproject.toml", "policies")
_SKIP_SUFFIXES = (".pyc", ".pyo")


def library_files(root: str | os.PathLike[str] | None = None,
                  parts: tuple[str, ...] = LIBRARY_PARTS) -> dict[str, str]:
    """sha256 of every file of the library, by path relative to the repository.

    Hidden files and directories, ``__pycache__`` and compiled files are left
    out (they change without the source changing).

    Args:
      root: the repository (default: the one this package lives in).
      parts: files or directories under ``root`` (missing ones are skipped).

    Returns:
      relative POSIX path → hex sha256, sorted by path.
    """
    root = Path(root) if root is not None else REPO_ROOT
    out: dict[str, str] = {}
    for part in parts:
        top = root / part
        if top.is_file():
            candidates = [top]
        elif top.is_dir():
            candidates = []
            for dirpath, dirnames, filenames in os.walk(top):
                dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d != "__pycache__"
                                     and not d.endswith(".egg-info"))
                candidates += [Path(dirpath) / f for f in sorted(filenames)
                               if not f.startswith(".") and not f.endswith(_SKIP_SUFFIXES)]
        else:
            continue
        for path in candidates:
            out[path.relative_to(root).as_posix()] = sha256_file(path)
    return dict(sorted(out.items()))


def library_digest(files: Mapping[str, str] | None = None) -> str:
    """One hex sha256 over :func:`library_files` (or the given per-file hashes)."""
    files = library_files() if files is None else files
    return hashlib.sha256(json.dumps(dict(sorted(files.items())), separators=(",", ":")).encode()).hexdigest()


def changed_files(old: Mapping[str, str], new: Mapping[str, str]) -> list[str]:
    """Paths added, removed or modified between two :func:`library_files` results, sorted."""
    return sorted(p for p in set(old) | set(new) if old.get(p) != new.get(p))
