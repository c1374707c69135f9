"""An exclusive lock on an output directory (pretraining, features, a stage).

The collector locks its dataset directory with ``flock`` on
``.collect.lock`` (:mod:`cmtouch.collect.runner`); :class:`DirectoryLock` is
the same mechanism for any other writer: ``flock`` on a lock file inside the
directory, non-blocking, released when the holder exits (SIGKILL included),
so there is never a stale lock to clean. The holder writes its pid and host
into the file, and a refused second writer is told who holds it.

Example::

    with DirectoryLock(out_dir, what="pretraining"):
        ...  # write checkpoints
"""

from __future__ import annotations

import fcntl
import os
import socket
from pathlib import Path

__all__ = ["DirectoryLock", "LockedError"]


class LockedError(RuntimeError):
    """Another process holds the directory's lock (the message names both)."""


class DirectoryLock:
    """``flock`` on ``<directory>/<name>``; a context manager, not reentrant.

    Args:
      directory: the directory (created if missing).
      name: the lock file's name.
      what: the kind of writer, for the message ("pretraining").
    """

    def __init__(self, directory: str | os.PathLike[str], name: str = ".lock", what: str = "writer"):
        self.directory = Path(directory)
        self.path = self.directory / name
        self.what = what
        self._fd: int | None = None

    def acquire(self) -> DirectoryLock:
        """Takes the lock.

        Raises:
          LockedError: another process (or another open of it here) holds it.
        """
        if self._fd is not None:
            raise RuntimeError(f"{self.path}: already held by this DirectoryLock")
        self.directory.mkdir(parents=True, exist_ok=True)
        # O_NOFOLLOW: a symlink planted as the lock file never has the holder's note written outside.
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "unknown"
            except OSError:
                holder = "unknown"
            os.close(fd)
            raise LockedError(f"another {self.what} is writing to {self.directory} (lock {self.path} held by "
                              f"{holder}); wait for it to finish or use another output directory") from None
        except BaseException:
            os.close(fd)
            raise
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        except OSError:
            pass  # the lock holds without the note
        self._fd = fd
        return self

    def release(self) -> None:
        """Releases the lock (the file stays: removing it would race a waiting writer)."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> DirectoryLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
