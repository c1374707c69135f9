"""A run's directory: checked writable, locked by one pretraining process, and an old run moved aside.

Nothing is ever deleted: a run of another config, data or code (or one restarted with
``resume=False``) is renamed to ``<out_dir>.replaced-<n>``. A failed run that created its directory
and left nothing in it but its lock removes the directory again.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cmtouch.train.checkpoint import check_compatible, checkpoint_path, list_checkpoints, load_checkpoint, run_identity
from cmtouch.train.config import PretrainConfig

if TYPE_CHECKING:
    from cmtouch.locks import DirectoryLock


@dataclass(frozen=True)
class RunDir:
    """A locked run directory and where its run stands.

    Attributes:
      path: the directory (``config.out_dir``).
      identity: what its checkpoints are bound to (:func:`cmtouch.train.checkpoint.run_identity`).
      final: the checkpoint of ``config.steps``.
      latest: the newest checkpoint to resume from (None: train from step 0).
      finished: ``final`` exists and belongs to this run: nothing to train.
    """

    path: Path
    identity: Mapping[str, Any]
    final: Path
    latest: Path | None
    finished: bool


@contextlib.contextmanager
def locked_run_dir(config: PretrainConfig, *, resume: bool, on_config_change: str, verify: bool) -> Iterator[RunDir]:
    """Holds ``config.out_dir`` for one run (rank 0 locks it and readies it; see ``pretrain`` for the arguments).

    The data resolves and the directory proves writable before anything in it is touched. When the block
    fails and the directory was created here, it is removed again if nothing but the lock is in it.
    """
    out = Path(config.out_dir)
    main_rank = int(os.environ.get("RANK", "0")) == 0
    identity = run_identity(config, verify)
    created = not out.exists()
    _check_writable(out)
    lock = _out_dir_lock(out).acquire() if main_rank else None
    try:
        if lock is not None:
            lock = _prepare_out_dir(lock, out, config, identity, resume=resume, on_config_change=on_config_change)
        yield _resume_point(out, config, identity, resume)
    except BaseException:
        if lock is not None and created:
            lock.release()
            _remove_if_only_lock(out, lock.path.name)
        raise
    finally:
        if lock is not None:
            lock.release()


def _resume_point(out: Path, config: PretrainConfig, identity: Mapping[str, Any], resume: bool) -> RunDir:
    """Where the run in ``out`` stands; a finished one is checked against this run."""
    final = checkpoint_path(out, config.steps)
    existing = [(s, p) for s, p in (list_checkpoints(out) if resume else []) if s <= config.steps]
    finished = bool(existing) and existing[-1][0] == config.steps
    if finished:
        check_compatible(load_checkpoint(final), config, final, identity)
    return RunDir(out, identity, final, existing[-1][1] if existing else None, finished)


def _check_writable(out: Path) -> None:
    """Fails before any work when ``out`` cannot be written (the message names it)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"pretrain: cannot write to {out}: {e.strerror or e}") from None


def _remove_if_only_lock(out: Path, lock_name: str) -> None:
    """Removes ``out`` when this failed run created it and left nothing but its lock file
    (data that fails only when decoded, a divergence before the first checkpoint): no empty run directory."""
    try:
        if {p.name for p in out.iterdir()} <= {lock_name}:
            (out / lock_name).unlink(missing_ok=True)
            out.rmdir()
    except OSError:
        pass  # someone else's file appeared, or it went: leave what is there


def _out_dir_lock(out: Path) -> DirectoryLock:
    from cmtouch.locks import DirectoryLock

    return DirectoryLock(out, name=".pretrain.lock", what="pretraining run")


def _prepare_out_dir(lock: DirectoryLock, out: Path, config: PretrainConfig, identity: Mapping[str, Any], *,
                     resume: bool, on_config_change: str) -> DirectoryLock:
    """Readies the locked ``out`` (rank 0): stale temporaries go, and an old run is moved aside (never
    deleted) when ``resume`` is False or, with ``on_config_change="replace"``, its config, data or code differ.

    Returns:
      The lock held on ``out``: ``lock``, or a new one on the fresh directory when the old one moved.
    """
    from cmtouch.files import remove_stale_temps

    remove_stale_temps(out, min_age=0)
    if not resume and list_checkpoints(out):
        lock.release()
        _move_aside(out, "held checkpoints and --no-resume was given")
    elif resume and on_config_change == "replace" and _move_aside_if_incompatible(out, config, identity):
        lock.release()
    else:
        return lock
    _check_writable(out)
    return _out_dir_lock(out).acquire()


def _move_aside(out: Path, why: str) -> Path:
    """Renames ``out`` to the first free ``<out>.replaced-<n>`` and says so (``why``); returns the new name."""
    n = 1
    while out.with_name(f"{out.name}.replaced-{n}").exists():
        n += 1
    target = out.with_name(f"{out.name}.replaced-{n}")
    out.rename(target)
    print(f"pretrain: {out} {why}; moved it to {target} (nothing deleted)")
    return target


def _move_aside_if_incompatible(out: Path, config: PretrainConfig, identity: Mapping[str, Any] | None = None) -> Path | None:
    """Renames ``out`` to ``out.replaced-<n>`` if its newest checkpoint has another config, data or code."""
    found = list_checkpoints(out)
    if not found:
        return None
    try:
        check_compatible(load_checkpoint(found[-1][1]), config, found[-1][1], identity)
        return None
    except ValueError:
        return _move_aside(out, "held a run of another config, data or code")
