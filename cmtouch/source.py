"""The library's source as a hash: what a cached result must be invalidated by.

A stage of the pipeline (or a checkpoint, a feature cache) computed with
one version of the code must not be reused after the code changed: editing
``cmtouch/objectives/cmc.py`` or ``cmtouch/sim/env.py``, re-pinning
``requirements.lock``, or retraining the exploration policy changes
:func:`library_digest`. :func:`library_files` gives the per-file hashes, so
a record can name *which* file changed (:func:`changed_files`).

A pipeline stage is keyed by less than the whole library: by the part its
notebook can execute (:func:`stage_library_files`): the modules its code
cells import, followed through every import statement of the package
(function-level ones and module names written as strings included), the
library files those modules name as paths (a checkpoint hashes the training
code: ``"cmtouch/models"``), plus
what every stage depends on (the package's ``__init__``, the pipeline that
runs the kernel, every file that is not a module: assets, the lock file,
the policies). Editing a plotting module then reruns the stages that draw,
not the collection.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

from cmtouch.files import sha256_file

__all__ = ["LIBRARY_PARTS", "REPO_ROOT", "changed_files", "import_closure", "library_digest", "library_files",
           "notebook_imports", "stage_library_files"]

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


PACKAGE = "cmtouch"
#: Parts of the package every stage depends on whatever it imports: the package's ``__init__`` (run by
#: every import) and the pipeline that starts the kernel and passes its parameters.
EVERY_STAGE = ("cmtouch/__init__.py", "cmtouch/pipeline/")
#: A module named in a string (``"cmtouch.collect.mpo:MPOPolicy"``, ``-m cmtouch.train``): imported later
#: (a package named so may be run as ``python -m``: its ``__main__`` counts too).
_MODULE_STRING = re.compile(rf"^({PACKAGE}(?:\.[A-Za-z_]\w*)*)(?::[A-Za-z_]\w*)?$")
#: A library path in a string (``"cmtouch/models"``): the module reads those files (a checkpoint hashes
#: the training code), so the stage depends on all of them.
_PATH_STRING = re.compile(rf"^{PACKAGE}(?:/[\w.-]+)+/?$")


def _module_path(name: str, files: Mapping[str, str]) -> str | None:
    """The library file of module ``name`` (a package's ``__init__.py``), or None when it is not one."""
    base = name.replace(".", "/")
    for path in (f"{base}/__init__.py", f"{base}.py"):
        if path in files:
            return path
    return None


def _imported_names(tree: ast.AST, package: str) -> set[str]:
    """Package module names that ``tree`` imports anywhere (``package``: the module's own, for relative imports)."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: max(0, len(package.split(".")) - node.level + 1)]
                base = ".".join(parts + ([node.module] if node.module else []))
            names.add(base)
            names |= {f"{base}.{alias.name}" for alias in node.names}  # `from pkg import module`
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and (m := _MODULE_STRING.match(node.value)):
            names |= {m.group(1), m.group(1) + ".__main__"}
    return {n for n in names if n == PACKAGE or n.startswith(PACKAGE + ".")}


def _named_paths(tree: ast.AST) -> set[str]:
    """Library paths that ``tree`` names in strings (files or directories it reads)."""
    return {node.value.rstrip("/") for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and _PATH_STRING.match(node.value)}


@functools.lru_cache(maxsize=4096)
def _module_refs(root: str, path: str, digest: str) -> tuple[frozenset[str], frozenset[str]]:
    """(module names, library paths) that the module at ``path`` imports or names; parsed once per content
    (``digest`` keys the cache, so an edited file is parsed again): every stage's closure walks the same modules."""
    tree = ast.parse((Path(root) / path).read_text(), filename=path)
    module = path.removesuffix(".py").removesuffix("/__init__").replace("/", ".")
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    return frozenset(_imported_names(tree, package)), frozenset(_named_paths(tree))


def import_closure(names: Iterable[str], files: Mapping[str, str], root: str | os.PathLike[str] | None = None) -> set[str]:
    """Library files that importing ``names`` can execute or read: their modules, their parent packages,
    everything those import, transitively (statically: every import statement, wherever it is), and
    every library file under a path those modules name in a string (``"cmtouch/models"``).

    A name that is an attribute, not a module (``cmtouch.train.PretrainConfig``), counts as its module.
    ``files`` maps each library file to its content hash (:func:`library_files`): a module is parsed once
    per hash.

    Raises:
      SyntaxError: a module of the closure does not parse (the caller keys by the whole library).
    """
    root = Path(root) if root is not None else REPO_ROOT
    seen: set[str] = set()
    paths: set[str] = set()
    read: set[str] = set()
    todo = list(names)
    while todo:
        parts = todo.pop().split(".")
        module = next((".".join(parts[:k]) for k in range(len(parts), 0, -1)
                       if _module_path(".".join(parts[:k]), files)), None)
        if module is None or module in seen:
            continue
        seen.add(module)
        path = _module_path(module, files)
        assert path is not None
        paths.add(path)
        todo += [".".join(module.split(".")[:k]) for k in range(1, module.count(".") + 1)]  # parents run first
        imported, named = _module_refs(str(root), path, files[path])
        todo += imported
        read |= named
    return paths | {f for f in files if any(f == r or f.startswith(r + "/") for r in read)}


def notebook_imports(notebook: str | os.PathLike[str]) -> set[str]:
    """Package module names a notebook's code cells import (IPython magics and shell lines skipped).

    Raises:
      SyntaxError: a code cell does not parse as Python.
    """
    cells = json.loads(Path(notebook).read_text())["cells"]
    code = "\n".join("".join(c["source"]) for c in cells if c.get("cell_type") == "code")
    code = "\n".join("" if line.lstrip().startswith(("%", "!")) else line for line in code.split("\n"))
    return _imported_names(ast.parse(code, filename=str(notebook)), "")


def stage_library_files(notebook: str | os.PathLike[str], files: Mapping[str, str] | None = None,
                        root: str | os.PathLike[str] | None = None) -> dict[str, str]:
    """The part of :func:`library_files` (``files``) that a stage running ``notebook`` depends on.

    Every file that is not a package module (assets, the lock file, the packaging metadata, the
    policies), :data:`EVERY_STAGE`, and the :func:`import_closure` of the notebook's imports. A
    notebook or module that does not parse gives the whole library: never less than it can run.
    """
    files = library_files(root) if files is None else files
    try:
        closure = import_closure(notebook_imports(notebook), files, root)
    except SyntaxError:
        return dict(files)
    def needed(path: str) -> bool:
        return (not (path.startswith(PACKAGE + "/") and path.endswith(".py")) or path in closure
                or any(path == p or (p.endswith("/") and path.startswith(p)) for p in EVERY_STAGE))
    return {path: digest for path, digest in files.items() if needed(path)}
