"""Writing TFRecord files atomically: a temporary file, fsynced and renamed into place."""

from __future__ import annotations

import contextlib
import hashlib
import os
import secrets
from collections.abc import Iterable, Iterator, Mapping
from typing import Any, BinaryIO

from cmtouch.data import schema
from cmtouch.data.schema import CorruptRecordError
from cmtouch.data.tfrecord_format import frame_parts
from cmtouch.files import fsync_dir

__all__ = ["RecordWriter", "write_episodes", "write_records"]


class RecordWriter:
    """Writes a TFRecord file atomically.

    Records go to a temporary file in the destination's directory; ``close``
    flushes, fsyncs and renames it over ``path`` (``os.replace``), so readers
    never see a half-written file. Leaving the ``with`` block on an exception
    deletes the temporary file and leaves ``path`` untouched.

    Attributes:
      path: the destination.
      sha256: hex digest of the file, set by ``close``.
      count: records written so far.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = os.fspath(path)
        directory = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(directory):
            raise FileNotFoundError(f"directory of {self.path!r} does not exist")
        base = os.path.basename(self.path)
        self._tmp = os.path.join(directory, f".{base}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
        try:
            self._file: BinaryIO | None = open(self._tmp, "xb")
        except OSError as e:
            raise self._named(e) from e
        self._hash = hashlib.sha256()
        self.sha256: str | None = None
        self.count = 0

    def write(self, data: bytes | bytearray | memoryview) -> None:
        """Appends one record.

        Args:
          data: the record payload (e.g. a serialized Example).
        """
        if self._file is None:
            raise ValueError(f"writer for {self.path!r} is closed")
        try:
            for chunk in frame_parts(bytes(data)):
                self._file.write(chunk)
                self._hash.update(chunk)
        except OSError as e:
            raise self._named(e) from e
        self.count += 1

    def _named(self, err: OSError) -> OSError:
        """``err`` naming the destination (a failed write(2) names no file; the temporary means nothing)."""
        return OSError(err.errno, err.strerror or str(err), self.path)

    def close(self) -> str:
        """Commits the file: flush, fsync, rename over ``path``.

        Returns:
          The sha256 hex digest of the written file.
        """
        if self._file is None:
            if self.sha256 is None:
                raise ValueError(f"writer for {self.path!r} was aborted")
            return self.sha256
        f, self._file = self._file, None
        try:
            try:
                f.flush()
                os.fsync(f.fileno())
            finally:
                f.close()
        except OSError as e:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._tmp)
            raise self._named(e) from e
        os.replace(self._tmp, self.path)
        fsync_dir(os.path.dirname(os.path.abspath(self.path)))
        self.sha256 = self._hash.hexdigest()
        return self.sha256

    def abort(self) -> None:
        """Discards everything written; ``path`` is left as it was."""
        if self._file is not None:
            f, self._file = self._file, None
            with contextlib.suppress(OSError):  # closing flushes: on a full disk that fails again
                f.close()
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._tmp)

    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_records(path: str | os.PathLike[str], records: Iterable[bytes]) -> str:
    """Writes raw records to one TFRecord file, atomically.

    Args:
      path: the destination file.
      records: the payloads, streamed.

    Returns:
      The sha256 hex digest of the file.
    """
    with RecordWriter(path) as w:
        for r in records:
            w.write(r)
    assert w.sha256 is not None
    return w.sha256


def write_episodes(
    path: str | os.PathLike[str],
    episodes: Iterable[Mapping[str, Any]],
    *,
    check_dims: bool = True,
) -> str:
    """Writes episodes as official-format Examples, one per record, atomically.

    Args:
      path: the destination file.
      episodes: episode dicts (data contract), streamed.
      check_dims: require the contract's widths (see ``schema.encode_episode``).

    Returns:
      The sha256 hex digest of the file.

    Raises:
      SchemaError: an episode violates the contract (nothing is written); the
        message gives the episode's position in ``episodes``.
    """

    def encoded() -> Iterator[bytes]:
        for i, ep in enumerate(episodes):
            try:
                yield schema.encode_episode(ep, check_dims=check_dims)
            except CorruptRecordError as e:
                raise e.located(os.fspath(path), i) from None

    return write_records(path, encoded())
