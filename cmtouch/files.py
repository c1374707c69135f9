"""Atomic file writes and file digests, shared by every stage.

A file is written to a temporary name in its own directory
(``.<name>.tmp-<pid>-<random>``, the pattern the collector cleans up after a
crash), flushed and fsynced, renamed over the final name, and the directory
is fsynced: no reader (and no resumed job) ever sees a partial file under its
final name, and a completed rename survives a power cut.
A writer killed mid-write (SIGKILL, OOM) leaves its temporary behind;
:func:`remove_stale_temps` removes such leftovers (every atomic write does
it for its own file name).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import os
import re
import secrets
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO


def temp_name(path: str | os.PathLike[str]) -> Path:
    """The temporary name :func:`atomic_writer` writes ``path`` under."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


#: ``.<name>.tmp-<pid>-<hex>``: the temporary names of :func:`temp_name` (and ``RecordWriter``).
TEMP_RE = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)-[0-9a-f]+$")
#: Temporaries younger than this are never removed (a writer on another host of a shared file system).
STALE_TEMP_MIN_AGE = 60.0
#: Temporaries older than this are removed even when their pid is alive (pid reuse).
STALE_TEMP_MAX_AGE = 24 * 3600.0


def pid_alive(pid: int) -> bool:
    """Whether ``pid`` may be a live process here (this one, someone else's, or an impossible pid: True)."""
    return _pid_alive(pid)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # Someone else's process (or an impossible pid: keep, the age rule decides).
    return True


def remove_stale_temps(directory: str | os.PathLike[str], name: str | None = None, *,
                       min_age: float = STALE_TEMP_MIN_AGE, max_age: float = STALE_TEMP_MAX_AGE) -> list[Path]:
    """Removes temporaries left in ``directory`` by interrupted atomic writes.

    A temporary (``.<name>.tmp-<pid>-<hex>``, see :func:`temp_name`) is stale
    when it is at least ``min_age`` seconds old and its writer's pid is not a
    live process here, or when it is older than ``max_age`` whatever the pid.
    A live writer's file (this process included) is never touched; a killed
    one's (SIGKILL, OOM, power cut) is removed on the next write of the same
    name, or by a stage calling this on its output directory.

    Args:
      directory: the directory (missing: nothing to do).
      name: only the temporaries of this final file name (None: all).
      min_age: seconds; younger temporaries are kept.
      max_age: seconds; older temporaries are removed even with a live pid.

    Returns:
      The removed paths.
    """
    removed: list[Path] = []
    now = time.time()
    try:
        entries = list(os.scandir(directory))
    except (FileNotFoundError, NotADirectoryError):
        return removed
    for entry in entries:
        m = TEMP_RE.match(entry.name)
        if m is None or (name is not None and m["name"] != name):
            continue
        try:
            if not entry.is_file(follow_symlinks=False):
                continue
            age = now - entry.stat(follow_symlinks=False).st_mtime
        except FileNotFoundError:
            continue
        if age < min_age or (age <= max_age and _pid_alive(int(m["pid"]))):
            continue
        try:
            os.unlink(entry.path)
        except FileNotFoundError:
            continue
        removed.append(Path(entry.path))
    return removed


def fsync_dir(directory: str | os.PathLike[str]) -> None:
    """Fsyncs a directory so that renames in it are durable (best effort)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """A binary file that appears at ``path`` only once the block completes.

    Example::

        with atomic_writer("ckpt.pt") as f:
            torch.save(state, f)

    On an exception the temporary file is removed and ``path`` is untouched.
    Stale temporaries of ``path`` from killed writers are removed first
    (:func:`remove_stale_temps`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path.parent, path.name)  # a killed earlier write of this file
    tmp = temp_name(path)
    try:
        with open(tmp, "xb") as f:  # created with the usual (umask) permissions
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(err, OSError) and (err.filename is None or str(err.filename) == str(tmp)):
            # A failed write(2) names no file, a failed open names the temporary: name the file meant.
            raise OSError(err.errno, err.strerror or str(err), str(path)) from err
        raise
    fsync_dir(path.parent)


#: errno values of a full disk or a file-size limit (``ulimit -f``).
NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})
#: errno values of a directory or file that may not be written.
NO_PERMISSION_ERRNOS = frozenset({errno.EACCES, errno.EPERM, errno.EROFS})


def os_error_hint(err: OSError, resume: str = "rerun to resume") -> str | None:
    """What to do about a failed write: free space, or make the path writable (None: no hint)."""
    if err.errno in NO_SPACE_ERRNOS:
        return f"free space or raise the limit, then {resume}"
    if err.errno in NO_PERMISSION_ERRNOS:
        return f"make it writable or choose another directory, then {resume}"
    return None


def os_error_line(err: OSError, resume: str = "rerun to resume") -> str:
    """One line for a failed file operation: the path, the cause and what to do.

    Args:
      err: the error (``filename`` names the path when known).
      resume: what a rerun does, for the hint ("rerun the same command to resume").

    Returns:
      E.g. ``cannot write /d/ckpt-5.pt: File too large (the disk is full or a file-size limit is
      reached); free space or raise the limit, then rerun to resume``.
    """
    where = f" {err.filename}" if err.filename else ""
    cause = err.strerror or str(err)
    hint = os_error_hint(err, resume)
    if err.errno in NO_SPACE_ERRNOS:
        return f"cannot write{where}: {cause} (the disk is full or a file-size limit is reached); {hint}"
    if hint:
        return f"cannot write{where}: {cause}; {hint}"
    return f"cannot access{where}: {cause}"


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes, streamed (4 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Writes ``data`` to ``path`` atomically; returns the path."""
    with atomic_writer(path) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Writes UTF-8 text atomically; returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_npz(path: str | os.PathLike[str], arrays: dict[str, Any]) -> Path:
    """Writes ``np.savez(**arrays)`` atomically; returns the path."""
    import numpy as np

    with atomic_writer(path) as f:
        np.savez(f, **arrays)
    return Path(path)


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Writes indented JSON atomically; returns the path."""
    return atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True, default=str) + "\n")


def save_figure(fig, stem: str | os.PathLike[str], dpi: int = 150, close: bool = True,
                show: bool | None = None) -> list[Path]:
    """Saves a matplotlib figure as ``<stem>.png`` and ``<stem>.pdf``, atomically, and shows it in a notebook.

    Inside a Jupyter kernel (JupyterLab or papermill) the saved PNG is also
    displayed inline, so every figure a notebook saves is in the notebook (and
    in its executed copy); elsewhere nothing is displayed. A displayed figure
    is detached from pyplot, so a ``plt.show()`` after this call does not show
    it a second time (the ``Figure`` object stays usable).

    Args:
      fig: the figure.
      stem: path without extension.
      dpi: PNG resolution.
      close: close the figure afterwards (frees memory in long notebooks).
      show: display it inline; None: inside a kernel, unless turned off by
        :func:`cmtouch.display.figure_display` or ``$CMTOUCH_SHOW_FIGURES=0``.

    Returns:
      The two paths.
    """
    from cmtouch import display as _display

    stem = Path(stem)
    paths = []
    png = b""
    for fmt in ("png", "pdf"):
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt, dpi=dpi, bbox_inches="tight")
        if fmt == "png":
            png = buf.getvalue()
        paths.append(atomic_write_bytes(stem.with_name(f"{stem.name}.{fmt}"), buf.getvalue()))
    _display.setup()  # a notebook that imports only cmtouch.files still gets its bars and pictures
    shown = (_display.showing_figures() if show is None else show) and _display.kernel() is not None
    if shown:
        _display.show_png(png, dpi=dpi)
    if close or shown:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return paths
