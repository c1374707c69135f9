"""Atomic file writes, shared by every stage.

A file is written to a temporary name in its own directory
(``.<name>.tmp-<pid>-<random>``, the pattern the collector cleans up after a
crash), flushed and fsynced, renamed over the final name, and the directory
is fsynced: no reader (and no resumed job) ever sees a partial file under its
final name, and a completed rename survives a power cut.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import secrets
from pathlib import Path
from typing import Any, BinaryIO, Iterator


def temp_name(path: str | os.PathLike[str]) -> Path:
    """The temporary name :func:`atomic_writer` writes ``path`` under."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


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
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    try:
        with open(tmp, "xb") as f:  # created with the usual (umask) permissions
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Writes ``data`` to ``path`` atomically; returns the path."""
    with atomic_writer(path) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Writes UTF-8 text atomically; returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_npz(path: str | os.PathLike[str], arrays: "dict[str, Any]") -> Path:
    """Writes ``np.savez(**arrays)`` atomically; returns the path."""
    import numpy as np

    with atomic_writer(path) as f:
        np.savez(f, **arrays)
    return Path(path)


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Writes indented JSON atomically; returns the path."""
    return atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True, default=str) + "\n")


def save_figure(fig, stem: str | os.PathLike[str], dpi: int = 150, close: bool = True) -> list[Path]:
    """Saves a matplotlib figure as ``<stem>.png`` and ``<stem>.pdf``, atomically.

    Args:
      fig: the figure.
      stem: path without extension.
      dpi: PNG resolution.
      close: close the figure afterwards (frees memory in long notebooks).

    Returns:
      The two paths.
    """
    stem = Path(stem)
    paths = []
    for fmt in ("png", "pdf"):
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt, dpi=dpi, bbox_inches="tight")
        paths.append(atomic_write_bytes(stem.with_name(f"{stem.name}.{fmt}"), buf.getvalue()))
    if close:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return paths
