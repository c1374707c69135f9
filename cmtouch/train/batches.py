"""Training batches: episodes in memory, the batch of a step, and a thread that assembles them ahead.

Everything random in step ``s`` (which episodes, which window, which vision steps, which negative
pairs) is drawn from generators seeded by ``SeedSequence([seed, stream, rank, s])`` (the flat form of
``cmtouch.seeding``), so a batch is a pure function of its step number and a run resumed from a
checkpoint replays exactly the batches the uninterrupted run would have seen.

Data loading is off the critical path: a background thread (:func:`prefetched`) assembles the next
batches (numpy slicing and the gather of the K sampled frames) while the model trains on the current one.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cmtouch.data.schema import CAMERA, EPISODE_INDEX, OBJECT_ID, TOUCH_INPUT_KEYS, touch_input
from cmtouch.seeding import derive_rng, derive_seed
from cmtouch.train.config import PretrainConfig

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
    """Reads the training episodes of a dataset directory (through ``cmtouch.data.dataset``).

    With a ``manifest.json`` exactly its shards are read (sha256-checked
    unless ``verify=False``) and its held-out episodes are left out; without
    one (the official release) the file-name rules hold (``val``/``test``
    files held out). ``test_per_class`` > 0 additionally drops the held-out
    episodes of ``cmtouch.data.splits.train_test_split`` for data whose files
    do not separate them (manifest-less data only).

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
    from cmtouch.data import splits
    from cmtouch.data.dataset import resolve_dataset

    root = Path(data_dir)
    files = resolve_dataset(root, verify=verify, allow_incomplete=allow_incomplete)
    if not files.train_paths:
        raise FileNotFoundError(f"load_train_episodes: no training *.tfrecord* files under {root}")
    episodes = list(files.iter_episodes("train", keys=(CAMERA, *TOUCH_INPUT_KEYS)))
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
    """Random-access batches from in-memory episodes: ``batch(step)`` is a pure function of ``step``.

    Args:
      episodes: episode dicts; each needs ``camera`` and the touch keys, length ≥ ``seq_len``.
      batch_size: B.
      seq_len: T; a random window of T steps is cut from each drawn episode.
      vision_steps: K (0 = T).
      seed: root seed.
      rank: distributed rank (a separate stream per rank).
      touch_keys: keys of the touch input.
      shuffled_pairs: the control of the cross-modal claim: episode ``e``'s window takes its frames from episode
        ``derangement[e]`` (:func:`derangement`, fixed by ``seed``; same steps), so no touch step meets its own frame.
    """

    def __init__(
        self,
        episodes: Sequence[Mapping[str, Any]],
        batch_size: int,
        seq_len: int,
        vision_steps: int = 0,
        seed: int = 0,
        rank: int = 0,
        touch_keys: Sequence[str] = TOUCH_INPUT_KEYS,
        shuffled_pairs: bool = False,
    ) -> None:
        if not episodes:
            raise ValueError("EpisodeBatches: no episodes")
        self.batch_size, self.seq_len = int(batch_size), int(seq_len)
        self.k = int(vision_steps) or self.seq_len
        if not 1 <= self.k <= self.seq_len:
            raise ValueError(f"EpisodeBatches: vision_steps must be in [0, {self.seq_len}], got {vision_steps}")
        self.seed, self.rank = int(seed), int(rank)
        self.touch: list[np.ndarray] = []
        self.camera: list[np.ndarray] = []
        for i, ep in enumerate(episodes):
            t = touch_input(ep, touch_keys)
            if not np.all(np.isfinite(t)):
                where = f"episode_index {int(ep[EPISODE_INDEX])}" if EPISODE_INDEX in ep else f"episode {i}"
                raise ValueError(f"EpisodeBatches: {where} (object {int(np.asarray(ep[OBJECT_ID]).ravel()[0])}) "
                                 f"has NaN/Inf in its touch input {list(touch_keys)}")
            if CAMERA not in ep:
                raise ValueError(f"EpisodeBatches: episode {i} has no {CAMERA!r}")
            cam = np.asarray(ep[CAMERA])
            if cam.dtype != np.uint8 or cam.ndim != 4 or cam.shape[-1] != 3 or cam.shape[0] != t.shape[0]:
                raise ValueError(f"EpisodeBatches: episode {i} camera must be uint8 [T={t.shape[0]}, H, W, 3], got {cam.dtype} {cam.shape}")
            if t.shape[0] < self.seq_len:
                raise ValueError(f"EpisodeBatches: episode {i} has {t.shape[0]} steps < seq_len {self.seq_len}")
            self.touch.append(t)
            self.camera.append(cam)
        self.frame_shape = self.camera[0].shape[1:]
        if any(c.shape[1:] != self.frame_shape for c in self.camera):
            raise ValueError("EpisodeBatches: episodes disagree on the frame shape")
        self.frame_source = np.arange(len(self.camera))
        if shuffled_pairs:
            lengths = {len(c) for c in self.camera}
            if len(self.camera) < 2 or len(lengths) != 1:
                raise ValueError("EpisodeBatches: shuffled_pairs needs >= 2 episodes of one length, got "
                                 f"{len(self.camera)} of lengths {sorted(lengths)}")
            self.frame_source = derangement(len(self.camera), derive_rng(self.seed, _STREAM_DERANGEMENT, form="flat"))

    def __len__(self) -> int:
        return len(self.touch)

    def batch(self, step: int) -> HostBatch:
        """The batch of optimizer step ``step``."""
        rng = _rng(self.seed, _STREAM_BATCH, self.rank, step)
        B, T, K = self.batch_size, self.seq_len, self.k
        eps = rng.integers(0, len(self.touch), size=B)
        starts = np.array([rng.integers(0, len(self.touch[e]) - T + 1) for e in eps])
        if K == T:
            steps = np.broadcast_to(np.arange(T), (B, T)).copy()
        else:
            steps = np.sort(np.argsort(rng.random((B, T)), axis=1)[:, :K], axis=1)
        touch = np.stack([self.touch[e][s : s + T] for e, s in zip(eps, starts)])
        frames = np.stack([self.camera[self.frame_source[e]][s + st] for e, s, st in zip(eps, starts, steps)])
        return HostBatch(
            touch=torch.from_numpy(touch),
            v_steps=torch.from_numpy(steps.astype(np.int64)),
            frames=torch.from_numpy(frames),
            episodes=torch.from_numpy(eps.astype(np.int64)),
        )


def derangement(n: int, rng: np.random.Generator) -> np.ndarray:
    """A uniformly drawn permutation of ``range(n)`` with no fixed point (rejection sampling; ~e draws), n >= 2."""
    if n < 2:
        raise ValueError(f"derangement: need n >= 2, got {n}")
    while True:
        perm = rng.permutation(n)
        if not np.any(perm == np.arange(n)):
            return perm


def prefetched(source: EpisodeBatches, first: int, last: int, depth: int, pin: bool) -> Iterator[tuple[int, HostBatch]]:
    """Yields (step, batch) for steps first..last, assembled ``depth`` ahead in a daemon thread."""
    if depth <= 0:
        for s in range(first, last + 1):
            yield s, source.batch(s)
        return
    q: queue.Queue[Any] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def work() -> None:
        try:
            for s in range(first, last + 1):
                b = source.batch(s)
                if pin:
                    b = HostBatch(b.touch.pin_memory(), b.v_steps, b.frames.pin_memory(), b.episodes)
                while not stop.is_set():
                    try:
                        q.put((s, b), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
        except BaseException as e:  # surfaced in the consumer
            q.put(e)

    thread = threading.Thread(target=work, daemon=True, name="cmtouch-batches")
    thread.start()
    try:
        for _ in range(first, last + 1):
            item = q.get()
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)


def pair_generator(seed: int, rank: int, step: int) -> torch.Generator:
    """The generator of step ``step``'s negative pairs (CPU): a pure function of the step, like its batch."""
    g = torch.Generator()
    g.manual_seed(derive_seed(seed, _STREAM_PAIRS, rank, step, bits=64, form="flat") >> 1)
    return g


def batch_source(config: PretrainConfig, episodes: Sequence[Mapping[str, Any]] | None, rank: int,
                 verify: bool) -> EpisodeBatches:
    """The run's batches: of ``episodes`` (kept to ``config.classes``), or of ``config.data_dir``'s train split."""
    if episodes is None:
        assert config.data_dir is not None
        episodes = load_train_episodes(config.data_dir, config.classes, config.test_per_class, config.split_seed,
                                       verify=verify)
    elif config.classes is not None:
        wanted = set(config.classes)
        episodes = [ep for ep in episodes if int(ep[OBJECT_ID]) in wanted]
    source = EpisodeBatches(episodes, config.batch_size, config.seq_len, config.vision_steps,
                            config.seed, rank, config.touch_keys, config.shuffled_pairs)
    if source.frame_shape != (config.image_size, config.image_size, 3):
        raise ValueError(f"pretrain: frames are {source.frame_shape}, config.image_size is {config.image_size}")
    return source
