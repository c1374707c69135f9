"""Training batches: the run's episodes, the batch of a step, and a thread that assembles them ahead.

Everything random in step ``s`` (which episodes, which window, which vision steps, which negative
pairs) is drawn from generators seeded by ``SeedSequence([seed, stream, rank, s])`` (the flat form of
``cmtouch.seeding``), so a batch is a pure function of its step number and a run resumed from a
checkpoint replays exactly the batches the uninterrupted run would have seen.

Touch arrays are held in memory; a dataset directory's frames stay on disk in its frame cache
(:mod:`cmtouch.data.framecache`) and only the K sampled frames of a window are read. Data loading is off
the critical path: a background thread (:func:`prefetched`) writes the next batches into a ring of reused
(pinned, for a GPU) buffers while the model trains on the current one.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from cmtouch.data.schema import CAMERA, EPISODE_INDEX, OBJECT_ID, TOUCH_INPUT_KEYS, touch_input
from cmtouch.seeding import derive_rng, derive_seed
from cmtouch.train.config import PretrainConfig

if TYPE_CHECKING:
    from cmtouch.data.dataset import DatasetFiles

# The run's random streams: a step's batch, a step's negative pairs, the shuffled-pairs derangement.
_STREAM_BATCH, _STREAM_PAIRS, _STREAM_DERANGEMENT = 1, 2, 3


def load_train_episodes(
    data_dir: str | os.PathLike[str],
    classes: Sequence[int] | None = None,
    test_per_class: int = 0,
    split_seed: int = 0,
    *,
    verify: bool = True,
    allow_incomplete: bool = False,
) -> list[dict[str, Any]]:
    """Reads the training episodes of a dataset directory (through ``cmtouch.data.dataset``), frames and all, into memory.

    With a ``manifest.json`` exactly its shards are read (sha256-checked
    unless ``verify=False``) and its held-out episodes are left out; without
    one (the official release) the file-name rules hold (``val``/``test``
    files held out). ``test_per_class`` > 0 additionally drops the held-out
    episodes of ``cmtouch.data.splits.train_test_split`` for data whose files
    do not separate them (manifest-less data only). :func:`cached_train_episodes`
    is the same selection with the frames left on disk.

    Args:
      data_dir: dataset directory.
      classes: keep only episodes with these ``object_id`` (None: all).
      test_per_class: see above (0: none; with a manifest it must be 0 or the manifest's own count).
      split_seed: seed of that split (must be the one evaluation uses).
      verify: check shard sha256s against the manifest.
      allow_incomplete: accept a collection whose manifest says ``complete: false``.

    Returns:
      List of episode dicts (data contract), all in memory.

    Raises:
      FileNotFoundError: no such directory or no training file in it.
      ValueError: a bad dataset (``DatasetError``, naming the file), or no episode of the requested classes.
    """
    files = _train_files(data_dir, verify, allow_incomplete)
    episodes = list(files.iter_episodes("train", keys=(CAMERA, *TOUCH_INPUT_KEYS)))
    return select_train(episodes, files, classes, test_per_class, split_seed)


def cached_train_episodes(
    data_dir: str | os.PathLike[str],
    cache_dir: str | os.PathLike[str],
    classes: Sequence[int] | None = None,
    test_per_class: int = 0,
    split_seed: int = 0,
    verify: bool = True,
) -> list[dict[str, Any]]:
    """The episodes of :func:`load_train_episodes`, in the same order, with their frames in the dataset's frame cache
    (:mod:`cmtouch.data.framecache`, under ``cache_dir``; built on first use) instead of in memory.

    Each episode's ``camera`` is a :class:`~cmtouch.data.framecache.CachedCamera`; the touch arrays are in memory.
    """
    from cmtouch.data.framecache import open_frame_cache

    files = _train_files(data_dir, verify, False)
    episodes = open_frame_cache(files, cache_dir).episodes()
    return select_train(episodes, files, classes, test_per_class, split_seed)


def _train_files(data_dir: str | os.PathLike[str], verify: bool, allow_incomplete: bool) -> DatasetFiles:
    from cmtouch.data.dataset import resolve_dataset

    files = resolve_dataset(Path(data_dir), verify=verify, allow_incomplete=allow_incomplete)
    if not files.train_paths:
        raise FileNotFoundError(f"load_train_episodes: no training *.tfrecord* files under {data_dir}")
    return files


def select_train(episodes: list[dict[str, Any]], files: DatasetFiles, classes: Sequence[int] | None,
                 test_per_class: int, split_seed: int) -> list[dict[str, Any]]:
    """The episodes of ``files``' train split that pretraining uses (see :func:`load_train_episodes`)."""
    from cmtouch.data import splits

    root = files.root
    if test_per_class > 0 and files.manifest is not None:
        if test_per_class != files.test_per_class:
            raise ValueError(f"load_train_episodes: test_per_class={test_per_class} but {files.manifest} holds out "
                             f"{files.test_per_class} per class; pass 0 (the manifest's split is used)")
    elif test_per_class > 0:
        labels = [int(ep[OBJECT_ID]) for ep in episodes]
        ids = [int(ep.get(EPISODE_INDEX, i)) if int(ep.get(EPISODE_INDEX, -1)) >= 0 else i
               for i, ep in enumerate(episodes)]
        if len(set(ids)) != len(ids):
            raise ValueError(f"load_train_episodes: duplicate episode_index values under {root}; cannot split")
        train_ids = set(splits.train_test_split(labels, test_per_class, split_seed, ids).train.tolist())
        episodes = [ep for ep, i in zip(episodes, ids) if i in train_ids]
    wanted = None if classes is None else {int(c) for c in classes}
    if wanted is not None:
        episodes = [ep for ep in episodes if int(ep[OBJECT_ID]) in wanted]
    if not episodes:
        raise ValueError(f"load_train_episodes: no episodes of classes {sorted(wanted or [])} under {root}")
    return episodes


@dataclass(frozen=True)
class HostBatch:
    """One batch on the host.

    Attributes:
      touch: float32 [B, T, D] raw (un-normalised) touch input.
      v_steps: int64 [B, K] sampled vision steps (sorted, distinct per row).
      frames: uint8 [B, K, H, W, 3] the frames at ``v_steps``.
      episodes: int64 [B] which episode each sequence came from.
    """

    touch: torch.Tensor
    v_steps: torch.Tensor
    frames: torch.Tensor
    episodes: torch.Tensor


def _rng(seed: int, stream: int, rank: int, step: int) -> np.random.Generator:
    return derive_rng(seed, stream, rank, step, form="flat")


class EpisodeBatches:
    """Random-access batches from episodes: ``batch(step)`` (and ``fill(step, buffers)``) is a pure function of ``step``.

    Touch windows are cut from arrays in memory; frames come from each episode's ``camera``: an array in memory
    or a :class:`~cmtouch.data.framecache.CachedCamera` (frames on disk, read when drawn).

    Args:
      episodes: episode dicts; each needs ``camera`` and ``config.touch_keys``, length ≥ ``config.seq_len``.
      config: the run; only its batch fields are read: ``batch_size`` (B), ``seq_len`` (T: a random window of T
        steps is cut from each drawn episode), ``k`` (K vision steps), ``seed`` (the root seed), ``touch_keys`` and
        ``shuffled_pairs`` (the control of the cross-modal claim: episode ``e``'s window takes its frames from
        episode ``derangement[e]``, :func:`derangement` fixed by ``seed``, same steps, so no touch step meets its
        own frame).
      rank: distributed rank (a separate stream per rank).
    """

    def __init__(self, episodes: Sequence[Mapping[str, Any]], config: PretrainConfig, rank: int = 0) -> None:
        if not episodes:
            raise ValueError("EpisodeBatches: no episodes")
        self.batch_size, self.seq_len, self.k = config.batch_size, config.seq_len, config.k
        self.seed, self.rank = config.seed, int(rank)
        self.touch: list[np.ndarray] = []
        self.camera: list[Any] = []  # uint8 [T, H, W, 3] arrays or CachedCameras
        for i, ep in enumerate(episodes):
            t, cam = _checked_episode(i, ep, config.touch_keys, self.seq_len)
            self.touch.append(t)
            self.camera.append(cam)
        self.frame_shape = tuple(self.camera[0].shape[1:])
        if any(tuple(c.shape[1:]) != self.frame_shape for c in self.camera):
            raise ValueError("EpisodeBatches: episodes disagree on the frame shape")
        if len({t.dtype for t in self.touch}) != 1:
            raise ValueError("EpisodeBatches: episodes disagree on the touch input's dtype")
        self.frame_source = np.arange(len(self.camera))
        if config.shuffled_pairs:
            lengths = {len(c) for c in self.camera}
            if len(self.camera) < 2 or len(lengths) != 1:
                raise ValueError("EpisodeBatches: shuffled_pairs needs >= 2 episodes of one length, got "
                                 f"{len(self.camera)} of lengths {sorted(lengths)}")
            self.frame_source = derangement(len(self.camera), derive_rng(self.seed, _STREAM_DERANGEMENT, form="flat"))

    def __len__(self) -> int:
        return len(self.touch)

    def draw(self, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What step ``step`` samples: episodes [B], window starts [B] and vision steps [B, K] (int64, sorted rows)."""
        rng = _rng(self.seed, _STREAM_BATCH, self.rank, step)
        B, T, K = self.batch_size, self.seq_len, self.k
        eps = rng.integers(0, len(self.touch), size=B)
        starts = np.array([rng.integers(0, len(self.touch[e]) - T + 1) for e in eps])
        if K == T:
            steps = np.broadcast_to(np.arange(T), (B, T)).copy()
        else:
            steps = np.sort(np.argsort(rng.random((B, T)), axis=1)[:, :K], axis=1)
        return eps.astype(np.int64), starts.astype(np.int64), steps.astype(np.int64)

    def batch(self, step: int) -> HostBatch:
        """The batch of optimizer step ``step``, in newly allocated tensors."""
        eps, starts, steps = self.draw(step)
        T = self.seq_len
        touch = np.stack([self.touch[e][s : s + T] for e, s in zip(eps, starts)])
        frames = np.stack([self.camera[self.frame_source[e]][s + st] for e, s, st in zip(eps, starts, steps)])
        return HostBatch(touch=torch.from_numpy(touch), v_steps=torch.from_numpy(steps),
                         frames=torch.from_numpy(frames), episodes=torch.from_numpy(eps))

    def fill(self, step: int, buffers: BatchBuffers) -> HostBatch:
        """The batch of ``step`` (the same values as :meth:`batch`) written into ``buffers``' reused tensors.

        Each window is copied straight into place (a slice of the touch array; the K frames by ``np.take`` from
        memory or by ``pread`` from the frame cache): no per-batch allocation, no stack, no second copy to pin.
        """
        eps, starts, steps = self.draw(step)
        T = self.seq_len
        touch, frames = buffers.touch.numpy(), buffers.frames.numpy()
        for b, (e, s) in enumerate(zip(eps.tolist(), starts.tolist())):
            touch[b] = self.touch[e][s : s + T]
            camera = self.camera[self.frame_source[e]]
            if isinstance(camera, np.ndarray):  # mode "clip" writes out unbuffered; the rows are in range by construction
                np.take(camera, s + steps[b], axis=0, out=frames[b], mode="clip")
            else:
                camera.read_into(frames[b], s + steps[b])
        return HostBatch(touch=buffers.touch, v_steps=torch.from_numpy(steps), frames=buffers.frames,
                         episodes=torch.from_numpy(eps))


def _checked_episode(i: int, ep: Mapping[str, Any], touch_keys: Sequence[str], seq_len: int) -> tuple[np.ndarray, Any]:
    """Episode ``i``'s touch input and camera, checked (finite touch, uint8 [T, H, W, 3] frames, T ≥ ``seq_len``)."""
    t = touch_input(ep, touch_keys)
    if not np.all(np.isfinite(t)):
        where = f"episode_index {int(ep[EPISODE_INDEX])}" if EPISODE_INDEX in ep else f"episode {i}"
        raise ValueError(f"EpisodeBatches: {where} (object {int(np.asarray(ep[OBJECT_ID]).ravel()[0])}) "
                         f"has NaN/Inf in its touch input {list(touch_keys)}")
    if CAMERA not in ep:
        raise ValueError(f"EpisodeBatches: episode {i} has no {CAMERA!r}")
    cam = ep[CAMERA]
    if not hasattr(cam, "read_into"):  # a CachedCamera stays on disk
        cam = np.asarray(cam)
    if cam.dtype != np.uint8 or cam.ndim != 4 or cam.shape[-1] != 3 or cam.shape[0] != t.shape[0]:
        raise ValueError(f"EpisodeBatches: episode {i} camera must be uint8 [T={t.shape[0]}, H, W, 3], got {cam.dtype} {cam.shape}")
    if t.shape[0] < seq_len:
        raise ValueError(f"EpisodeBatches: episode {i} has {t.shape[0]} steps < seq_len {seq_len}")
    return t, cam


class BatchBuffers:
    """The reused host tensors one batch is written into (:meth:`EpisodeBatches.fill`).

    Pinned (page-locked) when ``pin``, so that a copy to the GPU runs asynchronously; ``copied`` is then a CUDA
    event recorded after the consumer issued those copies, and the buffers are written again only once it has passed.

    Args:
      source: the batches (B, T, K, the touch width and dtype, the frame shape).
      pin: page-locked memory and a copy event (only where CUDA is available).
    """

    def __init__(self, source: EpisodeBatches, pin: bool) -> None:
        width, dtype = source.touch[0].shape[1], torch.from_numpy(source.touch[0][:0]).dtype
        self.touch = torch.empty((source.batch_size, source.seq_len, width), dtype=dtype, pin_memory=pin)
        self.frames = torch.empty((source.batch_size, source.k, *source.frame_shape), dtype=torch.uint8, pin_memory=pin)
        self.copied = torch.cuda.Event() if pin else None

    def reusable(self) -> None:
        """Waits until the consumer's copies of the last batch in these buffers have run (no-op without CUDA)."""
        if self.copied is not None:
            self.copied.synchronize()

    def handed_back(self) -> None:
        """Called once the consumer has issued all its work on the batch: marks where its copies end."""
        if self.copied is not None:
            self.copied.record()


def derangement(n: int, rng: np.random.Generator) -> np.ndarray:
    """A uniformly drawn permutation of ``range(n)`` with no fixed point (rejection sampling; ~e draws), n >= 2."""
    if n < 2:
        raise ValueError(f"derangement: need n >= 2, got {n}")
    while True:
        perm = rng.permutation(n)
        if not np.any(perm == np.arange(n)):
            return perm


def prefetched(source: EpisodeBatches, first: int, last: int, depth: int, pin: bool) -> Iterator[tuple[int, HostBatch]]:
    """Yields (step, batch) for steps first..last, assembled ``depth`` ahead in a daemon thread (0: inline).

    The batches are written into a ring of ``depth + 2`` :class:`BatchBuffers` (the one the consumer holds,
    ``depth`` queued, one being filled), so a yielded batch's ``touch`` and ``frames`` are valid until the
    next one is asked for: clone them to keep them longer. ``pin`` puts the ring in page-locked memory.
    """
    ring = [BatchBuffers(source, pin) for _ in range(depth + 2 if depth > 0 else 1 + int(pin))]

    def make(s: int) -> tuple[BatchBuffers, HostBatch]:
        buffers = ring[(s - first) % len(ring)]
        buffers.reusable()
        return buffers, source.fill(s, buffers)

    if depth <= 0:
        for s in range(first, last + 1):
            buffers, b = make(s)
            yield s, b
            buffers.handed_back()
        return
    q: queue.Queue[Any] = queue.Queue(maxsize=depth)
    stop = threading.Event()
    thread = threading.Thread(target=_produce, args=(make, range(first, last + 1), q, stop), daemon=True,
                              name="cmtouch-batches")
    thread.start()
    try:
        for _ in range(first, last + 1):
            item = q.get()
            if isinstance(item, BaseException):
                raise item
            s, buffers, b = item
            yield s, b
            buffers.handed_back()
    finally:
        stop.set()
        thread.join(timeout=5)


def _produce(make: Any, steps: range, q: queue.Queue[Any], stop: threading.Event) -> None:
    """The prefetch thread: puts (step, buffers, batch) for ``steps`` into ``q`` until done or ``stop``; an error
    is put instead, for the consumer to raise."""
    try:
        for s in steps:
            buffers, b = make(s)
            while not stop.is_set():
                try:
                    q.put((s, buffers, b), timeout=0.1)
                    break
                except queue.Full:
                    continue
            if stop.is_set():
                return
    except BaseException as e:  # surfaced in the consumer
        q.put(e)


def pair_generator(seed: int, rank: int, step: int) -> torch.Generator:
    """The generator of step ``step``'s negative pairs (CPU): a pure function of the step, like its batch."""
    g = torch.Generator()
    g.manual_seed(derive_seed(seed, _STREAM_PAIRS, rank, step, bits=64, form="flat") >> 1)
    return g


def training_episodes(config: PretrainConfig, episodes: Sequence[Mapping[str, Any]] | None,
                      verify: bool) -> Sequence[Mapping[str, Any]]:
    """The run's episodes: ``episodes`` kept to ``config.classes``, or ``config.data_dir``'s train split with its frames
    in the dataset's frame cache (:func:`cached_train_episodes`; built once, shared by every rank and run).

    Reading ``data_dir`` always goes through the cache, whatever the dataset's size: it is the one path whose host
    memory does not grow with the data (touch arrays only, ~250 bytes a step, against 12 KB a step of frames), the
    one every run tests, and it costs a decoded copy of the frames on disk, written once per dataset contents.
    """
    if episodes is None:
        assert config.data_dir is not None
        return cached_train_episodes(config.data_dir, frame_cache_dir(config), config.classes, config.test_per_class,
                                     config.split_seed, verify)
    if config.classes is not None:
        wanted = set(config.classes)
        return [ep for ep in episodes if int(ep[OBJECT_ID]) in wanted]
    return episodes


def frame_cache_dir(config: PretrainConfig) -> Path:
    """Where the run's frame caches live: ``config.frame_cache``, else ``<data_dir>/.frame-cache`` (a hidden name:
    no dataset reader and no pipeline snapshot looks inside it)."""
    if config.frame_cache is not None:
        return Path(config.frame_cache)
    assert config.data_dir is not None
    return Path(config.data_dir) / ".frame-cache"


def batch_source(config: PretrainConfig, episodes: Sequence[Mapping[str, Any]], rank: int) -> EpisodeBatches:
    """The run's batches of ``episodes`` (:func:`training_episodes`) for ``rank``; the frames must be ``config.image_size``."""
    source = EpisodeBatches(episodes, config, rank)
    if source.frame_shape != (config.image_size, config.image_size, 3):
        raise ValueError(f"pretrain: frames are {source.frame_shape}, config.image_size is {config.image_size}")
    return source
