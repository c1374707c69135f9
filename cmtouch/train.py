"""Cross-modal pretraining: the loop, checkpoints, and the ``cmtouch pretrain`` CLI.

One step: draw B sequences of T steps from the training episodes, encode
touch at every step and vision at K sampled steps per sequence (K = T is the
paper), evaluate the objective, take an Adam step (paper: B = 16, T = 200,
300 000 steps, lr 1e-3 for CM-GEN and 1e-4 otherwise).

Determinism and exact resume. Everything random in step ``s`` (which
episodes, which window, which vision steps, which negative pairs) is drawn
from generators seeded by ``SeedSequence([seed, stream, rank, s])`` (the flat
form of ``cmtouch.seeding``), so a batch is a pure function of its step number
and a run resumed from a checkpoint replays exactly the batches the
uninterrupted run would have seen.
Checkpoints also carry the model, the optimizer state and the global torch /
numpy / python RNG states, and load with ``torch.load(weights_only=True)``
(tensors and primitive containers only).

Multi-GPU. Under ``torchrun`` (``WORLD_SIZE`` > 1) every rank joins the
process group (NCCL on CUDA, gloo on CPU), wraps the model in
DistributedDataParallel and draws its own batches (``rank`` is part of the
seed: i.i.d. sampling with replacement, the counterpart of a
DistributedSampler for a sampler that never runs out); the effective batch is
B × world_size sequences. Rank 0 writes checkpoints and the loss curve (its
own local loss). Only world_size = 1 with gloo is tested here.

Data loading is off the critical path: a background thread assembles the
next batches (numpy slicing and the gather of the K sampled frames) while
the model trains on the current one.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import io
import math
import os
import queue
import random
import re
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from cmtouch.data.schema import CAMERA, EPISODE_INDEX, OBJECT_ID, TOUCH_INPUT_KEYS, touch_input
from cmtouch.files import atomic_write_bytes
from cmtouch.models.decoder import PAPER_CHANNELS as DECODER_CHANNELS
from cmtouch.models.runtime import configure_cpu
from cmtouch.models.touch import PAPER_HIDDEN, Normalizer, TouchEncoder
from cmtouch.models.vision import PAPER_CHANNELS as VISION_CHANNELS
from cmtouch.models.vision import VisionEncoder
from cmtouch.objectives.base import LatentBatch, Objective
from cmtouch.objectives.registry import canonical_name, get_objective, learning_rate
from cmtouch.seeding import derive_rng, derive_seed

if TYPE_CHECKING:
    from cmtouch.locks import DirectoryLock

CHECKPOINT_FORMAT = "cmtouch.pretrain/1"
# Config fields that may differ between a run and its resumption.
_RESUMABLE_CHANGES = frozenset({"steps", "ckpt_every", "device", "num_threads", "prefetch", "out_dir", "data_dir",
                                "keep_checkpoints", "keep_steps"})
_STREAM_BATCH, _STREAM_PAIRS, _STREAM_DERANGEMENT = 1, 2, 3


class DivergedError(FloatingPointError):
    """Training produced a non-finite loss or non-finite weights; nothing of it was checkpointed.

    The message names the step and the last good checkpoint, which stays the resume point.
    """


def _f(default: Any, help_: str) -> Any:
    """A dataclass field whose help text the CLI and the docs reuse."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable default")
    return field(default=default, metadata={"help": help_})


@dataclass(frozen=True)
class PretrainConfig:
    """Everything that defines a pretraining run (each field's ``metadata['help']`` says what it is).

    Defaults are the paper's setting except ``steps`` and ``ckpt_every``.
    """

    objective: str = _f("cmc", "objective: l3, cmdc, tcn, cmc, cpc, cpc_h, gen (paper spellings accepted)")
    out_dir: str = _f("artifacts/pretrain", "directory for ckpt-*.pt, loss.csv and loss.png")
    steps: int = _f(1000, "number of optimizer steps (paper: 300000)")
    data_dir: str | None = _f(None, "dataset directory of TFRecord shards (None: episodes passed in memory)")
    test_per_class: int = _f(0, "held-out episodes per class dropped from data_dir (cmtouch.data.splits; 0: none)")
    split_seed: int = _f(0, "seed of the train/test split (the one evaluation uses)")
    classes: tuple[int, ...] | None = _f(None, "object ids to pretrain on, e.g. Set1 (None: all)")
    seed: int = _f(0, "root seed: model init, batches, pairs")
    batch_size: int = _f(16, "sequences per batch B (paper: 16)")
    seq_len: int = _f(200, "steps per sequence T (paper: 200, the whole episode)")
    vision_steps: int = _f(0, "vision steps K sampled per sequence; 0 = all T (paper). Pairs use sampled steps only")
    ckpt_every: int = _f(1000, "checkpoint every N steps (0: only at the end)")
    keep_checkpoints: int = _f(2, "how many periodic checkpoints to keep besides the final one")
    keep_steps: tuple[int, ...] = _f((), "steps whose checkpoints are written and kept (the compute curve; 0 = the untrained init)")
    device: str = _f("auto", "auto (CUDA when present, else CPU), cpu, cuda or cuda:N")
    lr: float | None = _f(None, "Adam learning rate (None: paper's, 1e-3 for gen, 1e-4 otherwise)")
    latent_dim: int = _f(128, "size of vision and touch latents")
    vision_channels: tuple[int, ...] = _f(VISION_CHANNELS, "vision residual block widths")
    touch_hidden: tuple[int, ...] = _f(PAPER_HIDDEN, "touch MLP widths (last = LSTM size = latent_dim)")
    head_hidden: int = _f(256, "hidden width of the L3/CMDC heads")
    decoder_channels: tuple[int, ...] = _f(DECODER_CHANNELS, "CM-GEN decoder conv widths")
    image_size: int = _f(64, "camera frame side (64 in the paper; must match the data)")
    touch_keys: tuple[str, ...] = _f(TOUCH_INPUT_KEYS, "episode keys concatenated into the touch input")
    channels_last: bool = _f(True, "channels_last memory format for the convs (faster, same math)")
    precision: str = _f("fp32", "fp32, bf16 (autocast; faster on CPUs with AMX / on GPUs, not bit-identical), or auto "
                                "(bf16 where the device runs it natively, else fp32; the choice is recorded in the checkpoint)")
    num_threads: int = _f(0, "torch intra-op threads (0: torch's default)")
    prefetch: int = _f(2, "batches assembled ahead by a background thread (0: inline)")
    shuffled_pairs: bool = _f(False, "control: each window's frames come from another episode (a fixed derangement "
                                     "of the episodes, same steps), so touch and vision are no longer paired")

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass normalisation)
        set_("objective", canonical_name(self.objective))
        for name in ("vision_channels", "touch_hidden", "decoder_channels"):
            set_(name, tuple(int(c) for c in getattr(self, name)))
        set_("keep_steps", tuple(sorted({int(s) for s in self.keep_steps})))
        set_("touch_keys", tuple(str(k) for k in self.touch_keys))
        if self.classes is not None:
            set_("classes", tuple(int(c) for c in self.classes))
        checks = [
            (self.steps >= 1, f"steps must be >= 1, got {self.steps}"),
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.seq_len >= 2, f"seq_len must be >= 2, got {self.seq_len}"),
            (0 <= self.vision_steps <= self.seq_len, f"vision_steps must be in [0, seq_len={self.seq_len}], got {self.vision_steps}"),
            (self.test_per_class >= 0, f"test_per_class must be >= 0, got {self.test_per_class}"),
            (self.ckpt_every >= 0, f"ckpt_every must be >= 0, got {self.ckpt_every}"),
            (self.keep_checkpoints >= 0, f"keep_checkpoints must be >= 0, got {self.keep_checkpoints}"),
            (all(0 <= s <= self.steps for s in self.keep_steps), f"keep_steps must lie in [0, steps={self.steps}], got {self.keep_steps}"),
            (self.precision in ("fp32", "bf16", "auto"), f"precision must be fp32, bf16 or auto, got {self.precision!r}"),
            (re.fullmatch(r"auto|cpu|cuda(:\d+)?", self.device) is not None, f"device must be auto, cpu, cuda or cuda:N, got {self.device!r}"),
            (self.touch_hidden[-1] == self.latent_dim if self.touch_hidden else False,
             f"touch_hidden must end with latent_dim={self.latent_dim}, got {self.touch_hidden}"),
            (self.lr is None or (math.isfinite(self.lr) and self.lr > 0), f"lr must be a finite positive number, got {self.lr}"),
            (self.objective != "gen" or self.image_size == 2 * 2 ** len(self.decoder_channels),
             f"the gen decoder makes {2 * 2 ** len(self.decoder_channels)}-pixel frames, image_size is {self.image_size}"),
            (self.objective != "tcn" or self.k >= 2, "tcn needs vision_steps >= 2 (negatives come from the sampled steps)"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"PretrainConfig: {msg}")

    @property
    def k(self) -> int:
        """Vision steps per sequence actually used (``vision_steps`` or T)."""
        return self.vision_steps or self.seq_len

    @property
    def learning_rate(self) -> float:
        """``lr`` or the paper's rate for the objective."""
        return float(self.lr) if self.lr is not None else learning_rate(self.objective)

    def to_dict(self) -> dict[str, Any]:
        """Primitive-only dict (tuples → lists), safe for ``weights_only`` checkpoints and JSON."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PretrainConfig:
        """Inverse of ``to_dict``; unknown keys are an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"PretrainConfig: unknown keys {unknown}; valid: {sorted(names)}")
        return cls(**dict(d))


# ----------------------------------------------------------------------------
# Data.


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


TRAINING_CODE = ("cmtouch/models", "cmtouch/objectives", "cmtouch/train.py")


def run_identity(config: PretrainConfig, verify: bool = True) -> dict[str, Any]:
    """What a run's checkpoints are bound to besides their config: the data and the training code.

    ``data``: the dataset's digest and held-out rule (``DatasetFiles.identity``;
    None for episodes passed in memory without ``data_dir``). ``code``: a
    digest of the modules that define the computation (models, objectives,
    the loop), so an edited objective never returns an old checkpoint.
    """
    from cmtouch.source import library_digest, library_files

    data = None
    if config.data_dir is not None:
        from cmtouch.data.dataset import resolve_dataset

        ident = resolve_dataset(config.data_dir, verify=verify).identity()
        data = {k: ident[k] for k in ("digest", "dataset", "test_per_class", "held_out_rule")}
    return {"data": data, "code": library_digest(library_files(parts=TRAINING_CODE))}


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


def _prefetched(source: EpisodeBatches, first: int, last: int, depth: int, pin: bool) -> Iterator[tuple[int, HostBatch]]:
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


# ----------------------------------------------------------------------------
# Model.


class CrossModalModel(nn.Module):
    """Normaliser + touch encoder + (vision encoder) + objective heads; ``forward`` returns the loss.

    Args:
      config: the run's config.
      normalizer: touch input normaliser (training-split stats).
    """

    def __init__(self, config: PretrainConfig, normalizer: Normalizer) -> None:
        super().__init__()
        self.normalizer = normalizer
        self.touch = TouchEncoder(normalizer.dim, config.touch_hidden)
        self.objective: Objective = get_objective(
            config.objective, config.latent_dim, config.head_hidden, config.decoder_channels, config.channels_last
        )
        # CM-GEN never looks at vision latents: no vision encoder (and no unused DDP parameters).
        self.vision = (
            VisionEncoder(config.latent_dim, config.vision_channels, config.image_size, config.channels_last)
            if self.objective.uses_vision else None
        )

    def forward(self, touch: torch.Tensor, v_steps: torch.Tensor, frames: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Loss of one batch (tensors already on the model's device)."""
        x = self.touch(self.normalizer(touch))
        v = self.vision(frames) if self.vision is not None else None
        batch = LatentBatch(x=x, v_steps=v_steps, v=v, frames=frames if self.objective.uses_frames else None)
        return self.objective(batch, generator)


def _pair_generator(seed: int, rank: int, step: int) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed(derive_seed(seed, _STREAM_PAIRS, rank, step, bits=64, form="flat") >> 1)
    return g


# ----------------------------------------------------------------------------
# Checkpoints and the loss curve.


def _rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """The global RNG states; the CUDA state only of ``device`` when it is a GPU (a CPU run never initialises CUDA)."""
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": str(np_state[0]), "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": random.getstate(),
    }
    if device is not None and device.type == "cuda":
        state["cuda"] = [torch.cuda.get_rng_state(device)]
    return state


def _set_rng_state(state: Mapping[str, Any], device: torch.device | None = None) -> None:
    """Restores what ``_rng_state`` saved; a CUDA state only onto this run's GPU, whatever device count wrote it."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    cuda = state.get("cuda") or []
    if cuda and device is not None and device.type == "cuda":
        # Older checkpoints hold every visible GPU's state; this rank's is the one at its index, else the first.
        index = device.index or 0
        torch.cuda.set_rng_state(cuda[index] if index < len(cuda) else cuda[0], device)


def checkpoint_path(out_dir: str | os.PathLike[str], step: int) -> Path:
    """Path of the checkpoint of ``step``."""
    return Path(out_dir) / f"ckpt-{step:08d}.pt"


def list_checkpoints(out_dir: str | os.PathLike[str]) -> list[tuple[int, Path]]:
    """(step, path) of the checkpoints in ``out_dir``, by step."""
    found = []
    for p in Path(out_dir).glob("ckpt-*.pt"):
        m = re.fullmatch(r"ckpt-(\d+)\.pt", p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Loads a pretraining checkpoint safely (``weights_only=True``).

    Raises:
      ValueError: the file is not a cmtouch pretraining checkpoint.
    """
    try:
        ckpt = torch.load(Path(path), map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except (EOFError, RuntimeError, OSError, ValueError) as e:  # truncated / corrupt zip, refused pickle
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'truncated'})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    return ckpt


def write_loss_csv(path: str | os.PathLike[str], history: Sequence[tuple[int, float, float]]) -> None:
    """Writes ``step,loss,seconds`` rows atomically (floats with full precision)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["step", "loss", "seconds"])
    for step, loss, sec in history:
        w.writerow([int(step), repr(float(loss)), f"{float(sec):.6f}"])
    atomic_write_bytes(Path(path), buf.getvalue().encode())


def read_loss_csv(path: str | os.PathLike[str]) -> list[tuple[int, float, float]]:
    """Reads a loss curve written by ``write_loss_csv``.

    Raises:
      ValueError: the header is not step,loss,seconds.
    """
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or rows[0] != ["step", "loss", "seconds"]:
        raise ValueError(f"{path}: expected header step,loss,seconds")
    return [(int(r[0]), float(r[1]), float(r[2])) for r in rows[1:]]


def plot_loss_curve(csv_path: str | os.PathLike[str], png_path: str | os.PathLike[str] | None = None, smooth: int = 0) -> Path:
    """Plots a loss CSV to PNG (atomic write).

    Args:
      csv_path: ``loss.csv`` from a run.
      png_path: output (default: next to the CSV as ``loss.png``).
      smooth: moving-average window in steps (0: auto, about 1% of the run).

    Returns:
      The PNG path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    rows = read_loss_csv(csv_path)
    png = Path(png_path) if png_path is not None else Path(csv_path).with_name("loss.png")
    steps = np.array([r[0] for r in rows], dtype=np.float64)
    loss = np.array([r[1] for r in rows], dtype=np.float64)
    fig = Figure(figsize=(6, 3.5), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(steps, loss, lw=0.6, alpha=0.4, label="loss")
    w = smooth or max(1, len(loss) // 100)
    if w > 1 and len(loss) >= w:
        ax.plot(steps[w - 1 :], np.convolve(loss, np.ones(w) / w, mode="valid"), lw=1.5, label=f"mean of {w}")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(Path(csv_path).parent.name)
    ax.legend(loc="upper right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(png, buf.getvalue())
    return png


def load_encoder(ckpt_path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> tuple[TouchEncoder, Normalizer]:
    """Rebuilds the pretrained touch encoder and its normaliser from a checkpoint.

    Args:
      ckpt_path: a ``ckpt-*.pt`` from ``pretrain``.
      map_location: device for the tensors.

    Returns:
      (encoder in eval mode, normaliser); apply as ``encoder(normalizer(t))``
      with ``t`` float [B, T, D] built by ``touch_input``.
    """
    ckpt = load_checkpoint(ckpt_path, map_location)
    cfg = PretrainConfig.from_dict(ckpt["config"])
    normalizer = Normalizer(ckpt["normalizer"]["mean"], ckpt["normalizer"]["std"])
    encoder = TouchEncoder(normalizer.dim, cfg.touch_hidden)
    prefix = "touch."
    state = {k[len(prefix):]: v for k, v in ckpt["model"].items() if k.startswith(prefix)}
    encoder.load_state_dict(state)
    return encoder.eval(), normalizer


# ----------------------------------------------------------------------------
# Distributed.


@dataclass(frozen=True)
class DistInfo:
    """Process-group facts of this process."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    initialized_here: bool = False


def init_distributed(force: bool | None = None, device_type: str = "cpu") -> DistInfo:
    """Joins the torchrun process group when ``WORLD_SIZE`` > 1 (or ``force``).

    Args:
      force: True to init even with WORLD_SIZE = 1 (tests), False never, None auto.
      device_type: "cuda" selects NCCL, else gloo.

    Returns:
      Rank facts; ``initialized_here`` says whether the caller must destroy the group.
    """
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    use = world > 1 if force is None else force
    if not use:
        return DistInfo()
    if dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")), False)
    dist.init_process_group(backend="nccl" if device_type == "cuda" else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")), True)


# ----------------------------------------------------------------------------
# The loop.


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` → ``bf16`` where the device computes bf16 natively (CUDA with bf16, a CPU with AMX or
    AVX512-BF16, as oneDNN reports), else ``fp32``; other values are returned as they are.

    Measured (benchmarks/train_throughput.py, 8 × 50, K = 10, one thread, Intel Xeon with AMX, loaded
    machine): bf16 1.5–2.3× faster per step than fp32 over the seven objectives; on CPUs without
    native bf16 it is slower, hence the check at run time.
    """
    if precision != "auto":
        return precision
    if device.type == "cuda":
        # Native bf16 only (Ampere and newer): with emulation counted, V100 / T4 would say yes and run slower.
        return "bf16" if torch.cuda.is_bf16_supported(including_emulation=False) else "fp32"
    try:
        return "bf16" if torch.ops.mkldnn._is_mkldnn_bf16_supported() else "fp32"
    except (AttributeError, RuntimeError):
        return "fp32"


def _device(config: PretrainConfig, local_rank: int) -> torch.device:
    if config.device == "auto":
        device = torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    elif config.device.startswith("cuda") and not torch.cuda.is_available():
        why = ("this torch is a CPU build (torch.version.cuda is None): install a CUDA build, e.g. "
               "`make install TORCH=cu126`" if torch.version.cuda is None else "no GPU is visible to this process")
        raise ValueError(f"PretrainConfig: device {config.device!r} requested but {why}")
    else:
        device = torch.device(f"cuda:{local_rank}") if config.device == "cuda" else torch.device(config.device)
    if device.type == "cuda":
        _tune_cuda()
    return device


def _tune_cuda() -> None:
    """TF32 matmuls / convs and cuDNN's autotuner: the usual speed settings on Ampere and newer (docs/deviations.md).

    Both trade bit-reproducibility across GPUs for speed; the CPU path is untouched.
    """
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.backends.cudnn.benchmark = True


def _compatible(ckpt: Mapping[str, Any], config: PretrainConfig, path: Path,
                identity: Mapping[str, Any] | None = None) -> None:
    """Raises ValueError unless ``ckpt`` was written by this config (and, if given, this data and code)."""
    saved, now = ckpt["config"], config.to_dict()
    diff = sorted(k for k in set(saved) | set(now) if k not in _RESUMABLE_CHANGES and saved.get(k) != now.get(k))
    if identity is not None:
        old = ckpt.get("identity") or {}
        diff += [f"{k} (identity)" for k in ("data", "code") if old.get(k) != identity.get(k)]
    if diff:
        detail = ", ".join(f"{k}: {saved.get(k)!r} → {now.get(k)!r}" if "(identity)" not in k else k for k in diff)
        raise ValueError(f"{path}: checkpoint was written with a different config, data or code ({detail}); "
                         "use another out_dir")


def _move_aside(out: Path, why: str) -> Path:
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
        _compatible(load_checkpoint(found[-1][1]), config, found[-1][1], identity)
        return None
    except ValueError:
        return _move_aside(out, "held a run of another config, data or code")


def _check_writable(out: Path) -> None:
    """Fails before any work when ``out`` cannot be written (the message names it)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"pretrain: cannot write to {out}: {e.strerror or e}") from None


def pretrain(
    config: PretrainConfig,
    episodes: Sequence[Mapping[str, Any]] | None = None,
    *,
    resume: bool = True,
    progress: bool = True,
    distributed: bool | None = None,
    on_config_change: str = "error",
    verify: bool = True,
) -> Path:
    """Runs (or resumes) pretraining and returns the final checkpoint.

    Args:
      config: the run.
      episodes: training episodes in memory; None reads ``config.data_dir``
        with ``load_train_episodes``. Either way, only pass the train split:
        the touch normaliser's stats come from these episodes.
      resume: continue from the newest checkpoint in ``out_dir`` (a run
        whose final checkpoint exists returns at once); False starts over and
        overwrites.
      progress: show a tqdm bar.
      distributed: None joins a torchrun group when WORLD_SIZE > 1; True forces it.
      on_config_change: what to do when ``out_dir`` holds checkpoints of a
        different config: ``"error"`` (default) raises; ``"replace"`` moves
        the old directory aside to ``<out_dir>.replaced-<n>`` (nothing is
        deleted) and trains afresh — what the pipeline does when a preset's
        parameters change.
      verify: check the dataset's shards against their manifest sha256s
        (False: trust them, for huge data already verified; the run's
        identity still comes from the manifest's digests).

    Returns:
      Path of the checkpoint at ``config.steps``.
    """
    if on_config_change not in ("error", "replace"):
        raise ValueError(f"on_config_change must be 'error' or 'replace', not {on_config_change!r}")
    out = Path(config.out_dir)
    main_rank = int(os.environ.get("RANK", "0")) == 0
    # Inputs first: nothing in out_dir is touched before the data resolves and out_dir is writable.
    if episodes is None and config.data_dir is None:
        raise ValueError("pretrain: pass episodes or set config.data_dir")
    identity = run_identity(config, verify)
    created = not out.exists()
    _check_writable(out)
    lock = _out_dir_lock(out).acquire() if main_rank else None
    try:
        if lock is not None:
            lock = _prepare_out_dir(lock, out, config, identity, resume=resume, on_config_change=on_config_change)
        return _pretrain_locked(config, episodes, out, identity, resume=resume, progress=progress, verify=verify,
                                distributed=distributed)
    except BaseException:
        if lock is not None and created:
            lock.release()
            _remove_if_only_lock(out, lock.path.name)
        raise
    finally:
        if lock is not None:
            lock.release()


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


def _pretrain_locked(config: PretrainConfig, episodes: Sequence[Mapping[str, Any]] | None, out: Path,
                     identity: Mapping[str, Any], *, resume: bool, progress: bool, distributed: bool | None,
                     verify: bool = True) -> Path:
    """The run itself, with ``out`` locked and validated (see ``pretrain``)."""
    final = checkpoint_path(out, config.steps)
    existing = [(s, p) for s, p in (list_checkpoints(out) if resume else []) if s <= config.steps]
    if existing and existing[-1][0] == config.steps:
        _compatible(load_checkpoint(final), config, final, identity)
        return final

    device = _device(config, int(os.environ.get("LOCAL_RANK", "0")))
    dist_info = init_distributed(distributed, device.type)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    configure_cpu(config.num_threads)
    try:
        source = _batch_source(config, episodes, dist_info.rank, verify)
        run = _Run(config, out, identity, device, dist_info)
        state = run.restore(source, existing[-1][1] if existing else None)
        run.train(state, source, progress)
        if run.is_main:
            with contextlib.suppress(Exception):  # a plot must never fail a finished run
                plot_loss_curve(out / "loss.csv")
        return final
    finally:
        if dist_info.initialized_here:
            import torch.distributed as dist

            dist.destroy_process_group()


def _batch_source(config: PretrainConfig, episodes: Sequence[Mapping[str, Any]] | None, rank: int,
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


@dataclass
class _TrainingState:
    """What a checkpoint restores besides the global RNG states.

    ``elapsed`` is the training time up to the last checkpoint; ``pending``
    holds the losses of the steps since then, still on the device (reading
    them every step would sync it), until ``flush`` moves them to ``history``.
    """

    model: CrossModalModel
    optimizer: torch.optim.Optimizer
    normalizer: Normalizer
    step: int = 0
    elapsed: float = 0.0
    history: list[tuple[int, float, float]] = field(default_factory=list)
    pending: list[tuple[int, torch.Tensor, float]] = field(default_factory=list)

    def flush(self) -> None:
        """Moves the pending losses to ``history`` (step, loss, seconds)."""
        self.history.extend((s, float(loss.item()), sec) for s, loss, sec in self.pending)
        self.pending.clear()


class _Run:
    """One run in its locked ``out_dir``: restores its state, trains it and writes its checkpoints.

    Args:
      config: the run.
      out: its output directory.
      identity: what its checkpoints are bound to (``run_identity``).
      device: where it trains.
      dist_info: this process's place in the process group.
    """

    def __init__(self, config: PretrainConfig, out: Path, identity: Mapping[str, Any], device: torch.device,
                 dist_info: DistInfo) -> None:
        self.config, self.out, self.identity = config, out, identity
        self.device, self.dist_info = device, dist_info
        self.is_main = dist_info.rank == 0  # the rank that writes checkpoints and the loss curve
        self.precision = resolve_precision(config.precision, device)
        self._checked = 0  # losses of state.history already checked finite (restored ones were, when written)

    def restore(self, source: EpisodeBatches, latest: Path | None) -> _TrainingState:
        """The state to train from: the checkpoint ``latest`` (checked against this run), or a fresh
        model (seeded by ``config.seed``, the same on every rank) with the normaliser fitted on ``source``."""
        config = self.config
        ckpt = None
        if latest is not None:
            ckpt = load_checkpoint(latest)
            _compatible(ckpt, config, latest, self.identity)
            normalizer = Normalizer(ckpt["normalizer"]["mean"], ckpt["normalizer"]["std"])
        else:
            normalizer = Normalizer.from_arrays(source.touch)
        torch.manual_seed(config.seed)  # same init on every rank and every run
        model = CrossModalModel(config, normalizer).to(self.device)
        optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
        state = _TrainingState(model, optimizer, normalizer)
        if ckpt is not None:
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            _set_rng_state(ckpt["rng"], self.device)
            state.step = int(ckpt["step"])
            state.elapsed = float(ckpt["elapsed"])
            state.history = [(int(r[0]), float(r[1]), float(r[2])) for r in ckpt["history"].tolist()]
            self._checked = len(state.history)
        return state

    def save(self, state: _TrainingState, step: int) -> None:
        """Checkpoints ``state`` at ``step``: every rank flushes its losses, rank 0 writes the checkpoint
        (atomically) and ``loss.csv``, and drops periodic checkpoints beyond ``keep_checkpoints``."""
        state.flush()
        self._check_finite(state, step)  # every rank: the weights are the same on all of them
        if not self.is_main:
            return
        config = self.config
        ckpt = {
            "format": CHECKPOINT_FORMAT,
            "step": step,
            "config": config.to_dict(),
            "identity": dict(self.identity),
            "precision": self.precision,
            "model": state.model.state_dict(),
            "optimizer": state.optimizer.state_dict(),
            "rng": _rng_state(self.device),
            "normalizer": state.normalizer.stats(),
            "history": torch.tensor(state.history, dtype=torch.float64).reshape(-1, 3),
            "elapsed": state.elapsed,
        }
        buf = io.BytesIO()
        torch.save(ckpt, buf)
        atomic_write_bytes(checkpoint_path(self.out, step), buf.getvalue())
        write_loss_csv(self.out / "loss.csv", state.history)
        periodic = [(s, p) for s, p in list_checkpoints(self.out) if s != config.steps and s not in config.keep_steps]
        for _, p in periodic[: max(0, len(periodic) - config.keep_checkpoints)]:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()

    def _check_finite(self, state: _TrainingState, step: int) -> None:
        """Raises :class:`DivergedError` unless the flushed losses since the last check and the weights are finite.

        Called before a checkpoint is written, so that none holds a NaN (a resumed run would carry it on).
        """
        losses = state.history[self._checked:]
        bad = next((int(s) for s, loss, _ in losses if not math.isfinite(loss)), None)
        if bad is not None:
            self._diverged(f"loss is {next(v for s, v, _ in losses if s == bad)} at step {bad}")
        params = [t for t in state.model.state_dict().values() if t.is_floating_point()]
        if params and not bool(torch.stack([torch.isfinite(t).all() for t in params]).all()):
            self._diverged(f"the weights are not finite after step {step} (loss {losses[-1][1] if losses else 'n/a'})")
        self._checked = len(state.history)

    def _diverged(self, what: str) -> None:
        """Raises :class:`DivergedError`: what happened, and the checkpoint a rerun resumes from."""
        good = list_checkpoints(self.out)
        where = (f"the last good checkpoint {good[-1][1]} stays the resume point" if good
                 else "no checkpoint was written, so a rerun starts from step 0")
        raise DivergedError(f"pretrain: training diverged ({self.config.objective}, lr {self.config.learning_rate:g}): "
                            f"{what}; nothing of it was checkpointed; {where}; to train with a lower --lr use "
                            "another --out")

    def _saves_at(self, step: int) -> bool:
        config = self.config
        return step == config.steps or step in config.keep_steps or bool(config.ckpt_every and step % config.ckpt_every == 0)

    def train(self, state: _TrainingState, source: EpisodeBatches, progress: bool) -> None:
        """Trains ``state`` from its step to ``config.steps``, checkpointing on the way.

        Raises:
          DivergedError: the loss or the weights are not finite (the loss is checked every 10 steps, a host
            sync, and both before every checkpoint); the message names the step and the last good checkpoint.
        """
        from tqdm.auto import tqdm

        config, device, rank = self.config, self.device, self.dist_info.rank
        train_model: nn.Module = state.model
        if self.dist_info.world_size > 1 or self.dist_info.initialized_here:
            from torch.nn.parallel import DistributedDataParallel

            train_model = DistributedDataParallel(state.model, device_ids=[device.index] if device.type == "cuda" else None)
        state.model.train()
        autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if self.precision == "bf16"
                    else contextlib.nullcontext())
        if state.step == 0 and 0 in config.keep_steps:
            self.save(state, 0)  # the untrained encoder: the compute curve's step 0 (the frozen random baseline, same init)
        bar = tqdm(total=config.steps, initial=state.step, disable=not (progress and self.is_main),
                   desc=f"pretrain {config.objective}", unit="step", dynamic_ncols=True)
        t0 = time.perf_counter()
        try:
            for step, hb in _prefetched(source, state.step + 1, config.steps, config.prefetch, device.type == "cuda"):
                touch = hb.touch.to(device, non_blocking=True)
                v_steps = hb.v_steps  # stays on the host: pair sampling and index checks run there, no device syncs
                frames = hb.frames.to(device, non_blocking=True)
                with autocast:
                    loss = train_model(touch, v_steps, frames, _pair_generator(config.seed, rank, step))
                state.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                try:
                    state.optimizer.step()
                except RuntimeError as e:  # Adam's step (10 × lr at step 1) beyond the float32 range
                    if "overflow" not in str(e):
                        raise
                    self._diverged(f"the optimizer step overflowed the weights' float32 at step {step} ({e})")
                state.step = step
                elapsed_now = state.elapsed + time.perf_counter() - t0
                state.pending.append((step, loss.detach().float(), elapsed_now))
                bar.update(1)
                if step % 10 == 0 or step == config.steps:  # a host sync, so not every step
                    value = loss.item()
                    if not np.isfinite(value):
                        state.flush()
                        self._check_finite(state, step)  # names the first step whose loss was not finite
                    bar.set_postfix(loss=f"{value:.4f}")
                if self._saves_at(step):
                    state.elapsed, t0 = elapsed_now, time.perf_counter()
                    self.save(state, step)
        finally:
            bar.close()


# ----------------------------------------------------------------------------
# CLI.


def _parse_classes(values: Sequence[str] | None) -> tuple[int, ...] | None:
    if not values:
        return None
    out = []
    for v in values:
        for part in str(v).split(","):
            if part.strip():
                try:
                    out.append(int(part))
                except ValueError:
                    raise argparse.ArgumentTypeError(f"--classes: {part!r} is not an integer object id") from None
    return tuple(out)


def main(argv: list[str] | None = None) -> int:
    """``cmtouch pretrain``: pretrain a touch encoder.

    Args:
      argv: command-line arguments (without the subcommand).

    Returns:
      Exit status (0 on success).
    """
    helps = {f.name: f.metadata.get("help", "") for f in dataclasses.fields(PretrainConfig)}
    p = argparse.ArgumentParser(prog="cmtouch pretrain", description="Cross-modal pretraining of a touch encoder.")
    p.add_argument("--objective", required=True, help=helps["objective"])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="dataset directory with TFRecord shards (train split is used)")
    src.add_argument("--synthetic", type=int, metavar="N", help="use N synthetic paired episodes (development)")
    p.add_argument("--steps", type=int, required=True, help=helps["steps"])
    p.add_argument("--out", required=True, help=helps["out_dir"])
    p.add_argument("--classes", nargs="+", help="object ids (space or comma separated); default all")
    p.add_argument("--seed", type=int, default=0, help=helps["seed"])
    p.add_argument("--test-per-class", type=int, default=0, help=helps["test_per_class"])
    p.add_argument("--split-seed", type=int, default=0, help=helps["split_seed"])
    p.add_argument("--batch", type=int, default=16, help=helps["batch_size"])
    p.add_argument("--seq-len", type=int, default=200, help=helps["seq_len"])
    p.add_argument("--vision-steps", type=int, default=0, help=helps["vision_steps"])
    p.add_argument("--ckpt-every", type=int, default=1000, help=helps["ckpt_every"])
    p.add_argument("--device", default="auto", help=helps["device"])
    p.add_argument("--lr", type=float, default=None, help=helps["lr"])
    p.add_argument("--precision", default="fp32", choices=("fp32", "bf16"), help=helps["precision"])
    p.add_argument("--threads", type=int, default=0, help=helps["num_threads"])
    p.add_argument("--no-resume", action="store_true", help="start over (the old checkpoints are moved aside, not deleted)")
    p.add_argument("--no-verify", action="store_true", help="trust the shards' manifest sha256s without re-hashing them (huge data)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = p.parse_args(argv)
    from cmtouch.locks import LockedError

    if "TORCHELASTIC_RUN_ID" in os.environ and sys.platform.startswith("linux"):
        # A torchrun rank. torchrun starts each rank in a session of its own, so a signal to the
        # launcher's process group never reaches the ranks: torchrun forwards SIGTERM / SIGINT itself,
        # but a launcher killed otherwise (SIGKILL, OOM) would leave them training. Have the kernel
        # kill this rank when its launcher dies, however it dies. Checkpoints are written atomically
        # and the directory lock is an flock, so a killed rank leaves nothing to clean: rerun to resume.
        import ctypes
        import signal

        launcher = os.getppid()
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # torchrun's SIGTERM ends a rank at once, even mid-collective.
        if launcher == 1 or os.getppid() != launcher:  # It died before the request took effect.
            return 1

    try:
        config = PretrainConfig(
            objective=args.objective, out_dir=args.out, steps=args.steps, data_dir=args.data,
            classes=_parse_classes(args.classes), seed=args.seed, batch_size=args.batch,
            test_per_class=args.test_per_class, split_seed=args.split_seed,
            seq_len=args.seq_len, vision_steps=args.vision_steps, ckpt_every=args.ckpt_every,
            device=args.device, lr=args.lr, precision=args.precision, num_threads=args.threads,
        )
        episodes = None
        if args.synthetic is not None:
            from cmtouch.data.synthetic import synthetic_paired_episodes

            episodes = synthetic_paired_episodes(args.synthetic, args.seq_len, args.seed)
        path = pretrain(config, episodes, resume=not args.no_resume, progress=not args.no_progress,
                        verify=not args.no_verify)
    except (ValueError, FileNotFoundError, argparse.ArgumentTypeError, LockedError) as e:
        print(f"cmtouch pretrain: error: {e}", file=sys.stderr, flush=True)
        return 2
    except DivergedError as e:
        print(f"cmtouch pretrain: error: {str(e).removeprefix('pretrain: ')}", file=sys.stderr, flush=True)
        return 1
    except OSError as e:  # a full disk: checkpoints are written atomically, the last complete one is intact
        from cmtouch.files import os_error_line

        print(f"cmtouch pretrain: error: {os_error_line(e, 'rerun the same command to resume')}", file=sys.stderr,
              flush=True)
        return 1
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
