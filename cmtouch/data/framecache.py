"""A dataset's training frames on disk, built once and shared by every reader: host memory stays bounded.

Decoded camera frames are what makes a dataset large (64×64×3 bytes a step, 2.5 MB an episode of 200 steps: the
paper preset's are more than a host holds, and every torchrun rank held its own copy). A frame cache is a directory
``frames-<key>/`` holding

- ``frames.u8``: every training episode's frames, uint8, back to back in the train split's order: a raw
  C-ordered array [total steps, H, W, 3] (``np.memmap`` opens it as one, :attr:`FrameCache.frames`);
- ``index.npz``: where each episode starts (``offsets``), its labels and its touch arrays (small: ~250 B a step).

``<key>`` is a digest of what the contents depend on (:func:`cache_key`: the dataset's content digest, its
held-out rule, its train files, the keys read), so edited data gets a new cache and never reads an old one.
A cache is built to a temporary directory and renamed into place: a reader sees a complete cache or
none. Builders of one key take an ``flock`` first, so of several ranks one decodes and the others wait
and reuse its cache; where ``flock`` does not reach (two hosts of a shared file system) both build
and the loser of the rename reuses the winner's.

Episodes read from a cache (:meth:`FrameCache.episodes`) hold their touch arrays in memory and their
frames as a :class:`CachedCamera`: a window of the file that copies only the frames asked for, with
``pread`` into the caller's buffer. Reading through the mapping would do as well but counts every
touched page in the process's resident set (file-backed, reclaimable, yet shown as RSS) until the
kernel drops it; ``pread`` copies from the page cache, which every rank shares, into the loader's
(pinned) buffer, one sequential read per window (:meth:`FrameCache.read_rows`).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import threading
import time
import weakref
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cmtouch.data.schema import CAMERA, EPISODE_INDEX, OBJECT_ID, ORIENTATION_ID, TOUCH_INPUT_KEYS
from cmtouch.files import STALE_TEMP_MAX_AGE, STALE_TEMP_MIN_AGE, TEMP_RE, fsync_dir, pid_alive, temp_name

if TYPE_CHECKING:
    from cmtouch.data.dataset import DatasetFiles

__all__ = ["CACHE_FORMAT", "CachedCamera", "FrameCache", "build_frame_cache", "cache_key", "open_frame_cache"]

CACHE_FORMAT = "cmtouch.framecache/1"
FRAMES_NAME, INDEX_NAME = "frames.u8", "index.npz"
#: The most frames one read spans (12 MB of 64×64 frames); rows spread wider are read run by run.
MAX_SPAN = 1024
# The arrays a training episode needs besides its frames (what ``load_train_episodes`` decodes).
CACHED_KEYS: tuple[str, ...] = TOUCH_INPUT_KEYS


class CachedCamera:
    """One episode's frames in a :class:`FrameCache`: array-like uint8 [T, H, W, 3], read on demand.

    Args:
      cache: the cache.
      first: the episode's first row in ``cache.frames``.
      length: its number of steps T.
    """

    dtype = np.dtype(np.uint8)
    ndim = 4

    def __init__(self, cache: FrameCache, first: int, length: int) -> None:
        self.cache, self.first, self.length = cache, int(first), int(length)

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.length, *self.cache.frame_shape)

    def __len__(self) -> int:
        return self.length

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        """The frames as a read-only memory-mapped view (pages are read when touched)."""
        view = self.cache.frames[self.first : self.first + self.length]
        return view.astype(dtype or np.uint8) if copy or (dtype is not None and dtype != np.uint8) else view

    def __getitem__(self, rows: Any) -> np.ndarray:
        """Frames at ``rows`` (an int array or an int), copied into a new array like ndarray indexing."""
        index = np.asarray(rows, dtype=np.int64)
        out = np.empty((*index.shape, *self.cache.frame_shape), np.uint8)
        self.read_into(out.reshape(-1, *self.cache.frame_shape), index.reshape(-1))
        return out

    def read_into(self, out: np.ndarray, rows: np.ndarray) -> None:
        """Copies the frames at steps ``rows`` into the C-contiguous uint8 ``out`` [len(rows), H, W, 3]."""
        if np.any(rows < 0) or np.any(rows >= self.length):
            raise IndexError(f"frame rows {rows.min()}..{rows.max()} outside the episode's {self.length} steps")
        self.cache.read_rows(out, self.first + rows)


class FrameCache:
    """A complete frame cache directory, opened read-only (see the module doc).

    Args:
      directory: ``frames-<key>/`` as :func:`build_frame_cache` leaves it.

    Raises:
      ValueError: not a complete cache of this format, or its frames file has the wrong size.
    """

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)
        try:
            with np.load(self.directory / INDEX_NAME, allow_pickle=False) as index:
                arrays = {k: index[k] for k in index.files}
        except (OSError, ValueError) as e:
            raise ValueError(f"frame cache {self.directory}: unreadable index ({e}); delete the directory to rebuild it") from None
        if str(arrays.get("format", "")) != CACHE_FORMAT:
            raise ValueError(f"frame cache {self.directory}: not a {CACHE_FORMAT} cache; delete it to rebuild it")
        self.offsets = arrays["offsets"].astype(np.int64)
        self.frame_shape = tuple(int(d) for d in arrays["frame_shape"])
        self.labels = {k: arrays[k] for k in (OBJECT_ID, ORIENTATION_ID, EPISODE_INDEX)}
        self.arrays = {str(k): arrays[f"array_{i}"] for i, k in enumerate(arrays["keys"])}
        path = self.directory / FRAMES_NAME
        expected = int(self.offsets[-1]) * int(np.prod(self.frame_shape))
        if not path.is_file() or path.stat().st_size != expected:
            raise ValueError(f"frame cache {self.directory}: {FRAMES_NAME} is not the {expected} bytes its index says; "
                             "delete the directory to rebuild it")
        self.frames = np.memmap(path, np.uint8, "r", shape=(int(self.offsets[-1]), *self.frame_shape))
        self._fd = os.open(path, os.O_RDONLY)
        weakref.finalize(self, os.close, self._fd)
        self._frame_bytes = int(np.prod(self.frame_shape))
        self._local = threading.local()

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def nbytes(self) -> int:
        """Bytes of frames in the cache."""
        return int(self.offsets[-1]) * self._frame_bytes

    def episodes(self) -> list[dict[str, Any]]:
        """The cached episodes in train-split order: touch arrays and labels in memory, frames a :class:`CachedCamera`."""
        out = []
        for i, (a, b) in enumerate(zip(self.offsets[:-1].tolist(), self.offsets[1:].tolist())):
            ep: dict[str, Any] = {k: v[a:b] for k, v in self.arrays.items()}
            ep[CAMERA] = CachedCamera(self, a, b - a)
            ep[OBJECT_ID] = int(self.labels[OBJECT_ID][i])
            ep[ORIENTATION_ID] = int(self.labels[ORIENTATION_ID][i])
            if int(self.labels[EPISODE_INDEX][i]) >= 0:  # -1: the record stores none
                ep[EPISODE_INDEX] = int(self.labels[EPISODE_INDEX][i])
            out.append(ep)
        return out

    def read_rows(self, out: np.ndarray, rows: np.ndarray) -> None:
        """Copies ``frames[rows]`` into ``out`` (C-contiguous uint8) with one ``pread`` where the rows span at most
        :data:`MAX_SPAN` frames: consecutive rows straight into ``out``, others (K < T vision steps) as their whole
        span into a per-thread scratch buffer and gathered from there. One sequential read instead of K small
        ones is what a cold page cache needs (a random read costs the disk's latency), and about as fast warm."""
        if not out.flags.c_contiguous or out.dtype != np.uint8 or out.shape != (len(rows), *self.frame_shape):
            raise ValueError(f"read_rows: out must be C-contiguous uint8 {(len(rows), *self.frame_shape)}, "
                             f"got {out.dtype} {out.shape}")
        if len(rows) == 0:
            return
        lo, hi = int(rows.min()), int(rows.max()) + 1
        if hi - lo == len(rows) and bool(np.all(np.diff(rows) == 1)):
            _pread_exactly(self._fd, out.data.cast("B"), lo * self._frame_bytes, self.directory)
        elif hi - lo <= MAX_SPAN:
            span = self._scratch(hi - lo)
            _pread_exactly(self._fd, span.data.cast("B"), lo * self._frame_bytes, self.directory)
            np.take(span, rows - lo, axis=0, out=out, mode="clip")  # "clip" writes out unbuffered; rows are in the span
        else:
            cuts = np.flatnonzero(np.diff(rows) != 1) + 1
            starts, ends = np.concatenate(([0], cuts)).tolist(), np.concatenate((cuts, [len(rows)])).tolist()
            for a, b in zip(starts, ends):
                _pread_exactly(self._fd, out[a:b].data.cast("B"), int(rows[a]) * self._frame_bytes, self.directory)

    def _scratch(self, n: int) -> np.ndarray:
        """This thread's scratch buffer of at least ``n`` frames (grown, never shrunk), its first ``n``."""
        buf = getattr(self._local, "span", None)
        if buf is None or len(buf) < n:
            buf = np.empty((n, *self.frame_shape), np.uint8)
            self._local.span = buf
        return buf[:n]


def _pread_exactly(fd: int, view: memoryview, offset: int, where: Path) -> None:
    """Fills ``view`` from ``fd`` at ``offset`` (a short read only at the end of a truncated file)."""
    done = 0
    while done < len(view):
        n = os.preadv(fd, [view[done:]], offset + done)
        if n == 0:
            raise OSError(f"frame cache {where}: {FRAMES_NAME} ends early (truncated?); delete the directory to rebuild it")
        done += n


def cache_key(files: DatasetFiles) -> str:
    """What a cache of ``files``' train split depends on, as a short digest: the contents, the split and the keys."""
    what = {"format": CACHE_FORMAT, "digest": files.digest, "held_out_rule": files.held_out_rule,
            "test_per_class": files.test_per_class, "keys": [CAMERA, *CACHED_KEYS],
            "train": [os.path.relpath(p, files.root) for p in files.train_paths]}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:24]


def open_frame_cache(files: DatasetFiles, directory: str | os.PathLike[str]) -> FrameCache:
    """The frame cache of ``files``' train split under ``directory``, built first if there is none.

    The first caller of a key builds it (holding ``.frames-<key>.lock``); concurrent callers wait for
    it and open its result. A successful build removes caches of other keys in ``directory`` (older
    contents of the same dataset directory; a process still reading one keeps its open file).

    Raises:
      ValueError: ``directory`` cannot be written (the message says which flag moves it), or no training episode.
    """
    root = Path(directory)
    final = root / f"frames-{cache_key(files)}"
    if (final / INDEX_NAME).is_file():
        return FrameCache(final)
    try:
        root.mkdir(parents=True, exist_ok=True)
        lock = os.open(root / f".{final.name}.lock", os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as e:
        raise ValueError(f"frame cache: cannot write to {root} ({e.strerror or e}); give a writable directory "
                         "with --frame-cache (PretrainConfig.frame_cache)") from None
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)  # blocks while another process builds this key
        if not (final / INDEX_NAME).is_file():
            _remove_stale_builds(root)
            build_frame_cache(files.iter_episodes("train", keys=(CAMERA, *CACHED_KEYS)), final)
            _remove_other_caches(root, final.name)
    finally:
        os.close(lock)
    return FrameCache(final)


def build_frame_cache(episodes: Iterable[Mapping[str, Any]], final: str | os.PathLike[str]) -> Path:
    """Writes ``episodes`` (streamed: one in memory at a time) as the cache ``final``, atomically.

    Built in a temporary sibling directory and renamed into place; if ``final`` appeared meanwhile (another
    host's builder won the race), the temporary is removed and ``final`` kept.

    Raises:
      ValueError: no episode, frames that are not uint8 [T, H, W, 3], or episodes of different frame shapes.
    """
    final = Path(final)
    tmp = temp_name(final)
    tmp.mkdir(parents=True)
    try:
        index = _write_frames(episodes, tmp / FRAMES_NAME)
        with open(tmp / INDEX_NAME, "xb") as f:
            np.savez(f, **index)  # type: ignore[arg-type]  # numpy's stub types **kwds as allow_pickle
            f.flush()
            os.fsync(f.fileno())
        try:
            os.rename(tmp, final)
        except OSError:
            if not (final / INDEX_NAME).is_file():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # another builder's complete cache is already in place
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(final.parent)
    return final


def _write_frames(episodes: Iterable[Mapping[str, Any]], path: Path) -> dict[str, np.ndarray]:
    """Appends each episode's frames to ``path`` and returns the index (offsets, labels, touch arrays)."""
    offsets = [0]
    labels: dict[str, list[int]] = {OBJECT_ID: [], ORIENTATION_ID: [], EPISODE_INDEX: []}
    arrays: dict[str, list[np.ndarray]] = {k: [] for k in CACHED_KEYS}
    shape: tuple[int, ...] | None = None
    with open(path, "xb") as f:
        for i, ep in enumerate(episodes):
            cam = np.ascontiguousarray(ep[CAMERA])
            if cam.dtype != np.uint8 or cam.ndim != 4 or cam.shape[-1] != 3:
                raise ValueError(f"frame cache: episode {i} camera must be uint8 [T, H, W, 3], got {cam.dtype} {cam.shape}")
            if shape is not None and cam.shape[1:] != shape:
                raise ValueError(f"frame cache: episode {i} has frames {cam.shape[1:]}, the others {shape}")
            shape = cam.shape[1:]
            f.write(cam.data.cast("B"))
            offsets.append(offsets[-1] + cam.shape[0])
            for k in CACHED_KEYS:
                arrays[k].append(np.asarray(ep[k]))
            labels[OBJECT_ID].append(int(np.asarray(ep[OBJECT_ID]).ravel()[0]))
            labels[ORIENTATION_ID].append(int(ep.get(ORIENTATION_ID, -1)))
            labels[EPISODE_INDEX].append(int(ep.get(EPISODE_INDEX, -1)))
        f.flush()
        os.fsync(f.fileno())
    if shape is None:
        raise ValueError("frame cache: no training episodes to cache")
    index: dict[str, np.ndarray] = {"format": np.array(CACHE_FORMAT), "offsets": np.array(offsets, np.int64),
                                    "frame_shape": np.array(shape, np.int64), "keys": np.array(CACHED_KEYS)}
    index.update({k: np.array(v, np.int64) for k, v in labels.items()})
    index.update({f"array_{i}": np.concatenate(arrays[k]) for i, k in enumerate(CACHED_KEYS)})
    return index


def _remove_stale_builds(root: Path) -> None:
    """Removes temporary build directories of killed builders (pid gone; or older than a day) under ``root``."""
    now = time.time()
    for entry in _entries(root):
        m = TEMP_RE.match(entry.name)
        if m is None or not m["name"].startswith("frames-") or not entry.is_dir(follow_symlinks=False):
            continue
        age = now - entry.stat(follow_symlinks=False).st_mtime
        if age >= STALE_TEMP_MIN_AGE and (age > STALE_TEMP_MAX_AGE or not pid_alive(int(m["pid"]))):
            shutil.rmtree(entry.path, ignore_errors=True)


def _remove_other_caches(root: Path, keep: str) -> None:
    """Removes complete caches other than ``keep`` (an open reader keeps its file until it closes it)."""
    for entry in _entries(root):
        if entry.name.startswith("frames-") and entry.name != keep and entry.is_dir(follow_symlinks=False):
            shutil.rmtree(entry.path, ignore_errors=True)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(root / f".{entry.name}.lock")


def _entries(root: Path) -> Iterator[os.DirEntry[str]]:
    try:
        yield from os.scandir(root)
    except FileNotFoundError:
        return
