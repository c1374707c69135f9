"""TFRecord files: atomic writing, streaming CRC-checked reading.

A TFRecord file is a sequence of records, each framed as::

    uint64 length        (little-endian)
    uint32 masked_crc32c(length bytes)
    byte   data[length]
    uint32 masked_crc32c(data)

(the format TensorFlow writes; the official CMTouch release uses it with one
``tf.train.Example`` per episode). The reader verifies both checksums of
every record it returns, reports a truncated file, and rejects a declared
length larger than what is left in the file before reading or allocating it.
Every error names the file and the 0-based record index.

GZIP-compressed files (``TFRecordOptions(compression_type="GZIP")``) are
detected by their magic bytes and read transparently; a record's buffer
grows chunk by chunk with the data, up to its declared length (≤
``max_record_bytes``), so a small compressed file cannot make the reader
hold more than about the cap.

The frame and its checksums are in :mod:`cmtouch.data.tfrecord_format`,
atomic writing in :mod:`cmtouch.data.tfrecord_writer`; this module reads,
and holds the names of all three.
"""

from __future__ import annotations

import dataclasses
import gzip
import os
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, BinaryIO

import numpy as np

from cmtouch.data import schema
from cmtouch.data.schema import CorruptRecordError
from cmtouch.data.tfrecord_format import (
    CRC32C_BACKEND,
    HEADER,
    crc32c,
    crc32c_python,
    frame_record,
    masked_crc32c,
    unpack_crc,
)
from cmtouch.data.tfrecord_writer import RecordWriter, write_episodes, write_records

__all__ = [
    "CRC32C_BACKEND",
    "ChecksumError",
    "CorruptRecordError",
    "FileStats",
    "ReadStats",
    "RecordWriter",
    "TruncatedRecordError",
    "crc32c",
    "crc32c_python",
    "expand_paths",
    "frame_record",
    "iter_episodes",
    "iter_records",
    "masked_crc32c",
    "read_episodes",
    "write_episodes",
    "write_records",
]

# Refuse records above this size even when the file is that long: an episode
# of 200 steps at 64×64×3 is about 2.5 MB.
DEFAULT_MAX_RECORD_BYTES = 1 << 30
_CHUNK = 1 << 20
_GZIP_MAGIC = b"\x1f\x8b"


class TruncatedRecordError(CorruptRecordError):
    """The file ends inside a record (header, data or data checksum)."""


class ChecksumError(CorruptRecordError):
    """A stored masked CRC32C does not match the bytes it covers."""


@dataclasses.dataclass
class FileStats:
    """What was read from one file.

    Attributes:
      path: the file.
      records: records returned (valid).
      skipped: corrupt records skipped (``skip_corrupt=True``).
      stopped_at: when a corrupt length or a truncation made the rest of the
        file unreadable, the index of that record; otherwise None.
    """

    path: str
    records: int = 0
    skipped: int = 0
    stopped_at: int | None = None


@dataclasses.dataclass
class ReadStats:
    """Counts of a read over one or several files.

    Attributes:
      files: per-file counts, in read order.
      errors: the message of every skipped record (file and index included).
    """

    files: dict[str, FileStats] = dataclasses.field(default_factory=dict)
    errors: list[str] = dataclasses.field(default_factory=list)

    @property
    def records(self) -> int:
        """Valid records returned over all files."""
        return sum(f.records for f in self.files.values())

    @property
    def skipped(self) -> int:
        """Corrupt records skipped over all files."""
        return sum(f.skipped for f in self.files.values())

    def file(self, path: str) -> FileStats:
        """The (new or existing) counts of ``path``."""
        if path not in self.files:
            self.files[path] = FileStats(path)
        return self.files[path]


def expand_paths(paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]) -> list[str]:
    """Resolves files and directories to a list of TFRecord files.

    Args:
      paths: one path or several; a directory stands for its
        ``*.tfrecord*`` files (sorted, not recursive).

    Returns:
      The files, in the given order (directories expanded in place).

    Raises:
      FileNotFoundError: a path does not exist, or a directory holds no
        TFRecord file.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[str] = []
    for p in paths:
        p = os.fspath(p)
        if os.path.isdir(p):
            found = sorted(
                os.path.join(p, n)
                for n in os.listdir(p)
                if ".tfrecord" in n and not n.startswith(".") and os.path.isfile(os.path.join(p, n))
            )
            if not found:
                raise FileNotFoundError(f"no *.tfrecord* file in directory {p!r}")
            out += found
        elif os.path.isfile(p):
            out.append(p)
        else:
            raise FileNotFoundError(f"no such file or directory: {p!r}")
    return out


class _Source:
    """A file opened for reading records: plain (size known) or gzip."""

    def __init__(self, path: str):
        self.path = path
        self._raw = open(path, "rb")
        magic = self._raw.read(2)
        self._raw.seek(0)
        if magic == _GZIP_MAGIC:
            self.f: BinaryIO = gzip.GzipFile(fileobj=self._raw, mode="rb")  # type: ignore[assignment]
            self.size: int | None = None
        else:
            self.f = self._raw
            self.size = os.fstat(self._raw.fileno()).st_size

    def read(self, n: int) -> bytes:
        """Reads up to n bytes (fewer only at the end of the data)."""
        try:
            if self.size is not None:
                return self.f.read(n)
            parts, left = [], n  # Chunked: a lying length never allocates more than exists.
            while left:
                part = self.f.read(min(left, _CHUNK))
                if not part:
                    break
                parts.append(part)
                left -= len(part)
            return b"".join(parts)
        except (EOFError, zlib.error, gzip.BadGzipFile) as e:
            raise CorruptRecordError(f"corrupt gzip stream ({e})") from None

    def read_into(self, n: int) -> bytearray | memoryview:
        """Reads n bytes into a new writable buffer (no extra copy).

        Plain files: one ``np.empty(n)`` (it skips the zero-fill of
        ``bytearray(n)``, which costs as much as the read); ``n`` was checked
        against the file's size. Gzip (size unknown): a buffer grown chunk by
        chunk as data arrives, so it holds at most what the stream really has
        and never more than the declared length (itself ≤
        ``max_record_bytes``) plus the growth slack (≤ 1/8) and one chunk:
        a small file inflating to a huge record (a decompression bomb) can no
        longer make the reader hold 2× the cap (chunks + their join + a copy).
        """
        if self.size is not None:
            buf = memoryview(np.empty(n, np.uint8))
            got = self.f.readinto(buf)
            return buf if got == n else buf[:got]
        out = bytearray()
        try:
            while len(out) < n:
                part = self.f.read(min(n - len(out), _CHUNK))
                if not part:
                    break
                out += part  # realloc in place (mremap for large buffers): no transient copy of the record
        except (EOFError, zlib.error, gzip.BadGzipFile) as e:
            raise CorruptRecordError(f"corrupt gzip stream ({e})") from None
        return out

    def skip(self, n: int) -> None:
        """Skips n bytes."""
        if self.size is not None:
            self.f.seek(n, os.SEEK_CUR)
        else:
            while n:
                got = len(self.read(min(n, _CHUNK)))
                if not got:
                    return
                n -= got

    def close(self) -> None:
        if self.f is not self._raw:
            self.f.close()
        self._raw.close()


class _Stop(Exception):
    """Internal: the rest of the file cannot be framed."""


def _scan_file(
    path: str,
    *,
    skip_corrupt: bool,
    stats: ReadStats,
    max_record_bytes: int,
    select: Callable[[str, int], bool] | None,
    decode: Callable[[bytearray], Any] | None,
) -> Iterator[tuple[int, Any]]:
    """Yields (index, record or decoded record) of one file; see iter_records."""
    fstats = stats.file(path)
    src = _Source(path)
    try:
        index, pos = 0, 0
        while True:
            resumable = False
            try:
                header = src.read(HEADER.size)
                if not header:
                    return
                if len(header) < HEADER.size:
                    raise TruncatedRecordError(
                        f"file ends inside a record header (byte {pos}: {len(header)} of 12 bytes)"
                    )
                length, length_crc = HEADER.unpack(header)
                if masked_crc32c(header[:8]) != length_crc:
                    raise ChecksumError(f"length checksum mismatch at byte {pos} (corrupt length field)")
                if length > max_record_bytes:
                    raise CorruptRecordError(
                        f"record at byte {pos} declares {length} bytes, above the limit {max_record_bytes}"
                    )
                if src.size is not None and length + 4 > src.size - pos - HEADER.size:
                    raise TruncatedRecordError(
                        f"record at byte {pos} declares {length} bytes + 4 checksum bytes, "
                        f"but only {src.size - pos - HEADER.size} remain (truncated file)"
                    )
                if select is not None and not select(path, index):
                    src.skip(length + 4)
                    index += 1
                    pos += HEADER.size + length + 4
                    continue
                data = src.read_into(length)
                crc = src.read(4)
                if len(data) < length or len(crc) < 4:
                    raise TruncatedRecordError(f"file ends inside the record at byte {pos} (truncated file)")
                resumable = True  # Framing is sound from here on: a bad record can be stepped over.
                if masked_crc32c(data) != unpack_crc(crc):
                    raise ChecksumError(f"data checksum mismatch in the record at byte {pos}")
                item = data if decode is None else decode(data)
            except CorruptRecordError as e:
                err = e.located(path, index)
                if not skip_corrupt:
                    raise err from None
                fstats.skipped += 1
                if not resumable:
                    fstats.stopped_at = index
                    stats.errors.append(f"{err} (rest of the file unreadable)")
                    return
                stats.errors.append(str(err))
            else:
                fstats.records += 1
                yield index, item
            index += 1
            pos += HEADER.size + length + 4
    finally:
        src.close()


def iter_records(
    paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    skip_corrupt: bool = False,
    stats: ReadStats | None = None,
    max_record_bytes: int = DEFAULT_MAX_RECORD_BYTES,
    select: Callable[[str, int], bool] | None = None,
) -> Iterator[tuple[str, int, bytearray | memoryview]]:
    """Streams the records of one or several TFRecord files, CRC-checked.

    Args:
      paths: files or directories (see :func:`expand_paths`).
      skip_corrupt: skip corrupt records (counted in ``stats``) instead of
        raising. A bad data checksum skips one record; a bad length checksum
        or a truncation makes the rest of that file unreadable (there is no
        trustworthy boundary to resume from), which counts as one skip and
        is noted in ``stats.errors``.
      stats: filled with per-file counts and the skipped records' messages.
      max_record_bytes: refuse larger records.
      select: ``select(path, index) -> bool``; records not selected are
        skipped unread (seeked over, their data checksum not verified).

    Yields:
      (path, record index in that file, payload as a writable bytes-like
      buffer: a memoryview or bytearray; ``bytes(payload)`` copies it).

    Raises:
      FileNotFoundError: a path does not exist.
      CorruptRecordError: (``ChecksumError``, ``TruncatedRecordError``) a
        corrupt record, with ``skip_corrupt=False``; it names file and index.
    """
    stats = ReadStats() if stats is None else stats
    for path in expand_paths(paths):
        for index, data in _scan_file(
            path,
            skip_corrupt=skip_corrupt,
            stats=stats,
            max_record_bytes=max_record_bytes,
            select=select,
            decode=None,
        ):
            yield path, index, data


def iter_episodes(
    paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    skip_corrupt: bool = False,
    keys: Iterable[str] | None = None,
    check_dims: bool = True,
    stats: ReadStats | None = None,
    max_record_bytes: int = DEFAULT_MAX_RECORD_BYTES,
    select: Callable[[str, int], bool] | None = None,
    with_location: bool = False,
) -> Iterator[Any]:
    """Streams decoded episodes of one or several official-format files.

    Args:
      paths: files or directories (see :func:`expand_paths`).
      skip_corrupt: skip records that fail framing, checksum or schema
        checks (counted in ``stats``) instead of raising.
      keys: arrays to decode (e.g. everything but ``"camera"`` for speed);
        None for all. Labels are always decoded.
      check_dims: require the contract's widths (24/24/15/20, 64×64×3).
      stats: filled with per-file counts and skipped records' messages.
      max_record_bytes: refuse larger records.
      select: ``select(path, index) -> bool`` picks records (others are
        skipped unread), e.g. to shard one file across workers.
      with_location: yield ``(path, index, episode)`` instead of episodes.

    Yields:
      Episode dicts (see ``schema.decode_episode``), or (path, index, episode).

    Raises:
      FileNotFoundError: a path does not exist.
      CorruptRecordError: a corrupt record (``SchemaError`` for a schema
        violation), with ``skip_corrupt=False``; it names file and index.
    """
    key_list = None if keys is None else list(keys)
    if key_list is not None:
        bad = sorted(set(key_list) - set(schema.SELECTABLE_KEYS) - set(schema.EPISODE_KEYS))
        if bad:
            raise ValueError(f"unknown episode key(s) {bad}; selectable: {list(schema.SELECTABLE_KEYS)}")

    def decode(data: bytearray) -> dict[str, Any]:
        return schema.decode_episode(data, keys=key_list, check_dims=check_dims)

    stats = ReadStats() if stats is None else stats
    for path in expand_paths(paths):
        for index, episode in _scan_file(
            path,
            skip_corrupt=skip_corrupt,
            stats=stats,
            max_record_bytes=max_record_bytes,
            select=select,
            decode=decode,
        ):
            yield (path, index, episode) if with_location else episode


def read_episodes(
    paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    **kwargs: Any,
) -> list[dict[str, Any]]:
    """Reads all episodes into a list; same arguments as :func:`iter_episodes`.

    Args:
      paths: files or directories.
      **kwargs: passed to :func:`iter_episodes`.

    Returns:
      The episodes, in file and record order.
    """
    return list(iter_episodes(paths, **kwargs))
