"""Checkpoints: their format, where they live, what they restore, and what they are bound to.

A checkpoint (``ckpt-<step>.pt``, :data:`CHECKPOINT_FORMAT`) carries the model, the optimizer state,
the global torch / numpy / python RNG states, the loss history and the run's config and identity
(:func:`run_identity`: its data and training code), and loads with ``torch.load(weights_only=True)``
(tensors and primitive containers only). This is the API that ``evaluate/`` and ``benchmarks/`` read
runs through.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import random
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from cmtouch.files import atomic_write_bytes
from cmtouch.models.touch import Normalizer, TouchEncoder
from cmtouch.train.config import PretrainConfig
from cmtouch.train.model import CrossModalModel

CHECKPOINT_FORMAT = "cmtouch.pretrain/1"
# Config fields that may differ between a run and its resumption.
RESUMABLE_CHANGES = frozenset({"steps", "ckpt_every", "device", "num_threads", "prefetch", "out_dir", "data_dir", "plot_loss",
                               "keep_checkpoints", "keep_steps", "frame_cache", "deterministic"})
# The code a checkpoint's computation depends on (its identity's ``code`` digest).
TRAINING_CODE = ("cmtouch/models", "cmtouch/objectives", "cmtouch/train")


@dataclass
class TrainingState:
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


def rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """The global RNG states; the CUDA state only of ``device`` when it is a GPU (a CPU run never initialises CUDA)."""
    np_state = cast("tuple[str, np.ndarray, int, int, float]", np.random.get_state(legacy=True))  # the tuple form
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": str(np_state[0]), "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": random.getstate(),
    }
    if device is not None and device.type == "cuda":
        state["cuda"] = [torch.cuda.get_rng_state(device)]
    return state


def set_rng_state(state: Mapping[str, Any], device: torch.device | None = None) -> None:
    """Restores what ``rng_state`` saved; a CUDA state only onto this run's GPU, whatever device count wrote it."""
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


@dataclass(frozen=True)
class TouchPart:
    """What evaluation reads of a checkpoint: its config, step, input statistics and touch weights (CPU)."""

    config: Mapping[str, Any]
    step: int
    mean: torch.Tensor
    std: torch.Tensor
    touch_state: Mapping[str, torch.Tensor]


# A full checkpoint (model, optimizer, RNG, history) takes ~0.3 s to unpickle safely; evaluation asks
# for the same file's touch part several times (to resolve a step, check the objective, build the
# encoder), so the small part is kept per file version.
@functools.lru_cache(maxsize=512)
def _touch_part(path: str, version: tuple[int, int, int]) -> TouchPart:
    ckpt = load_checkpoint(path)
    touch = {k.removeprefix("touch."): v for k, v in ckpt["model"].items() if k.startswith("touch.")}
    return TouchPart(ckpt["config"], int(ckpt["step"]), ckpt["normalizer"]["mean"], ckpt["normalizer"]["std"], touch)


def read_touch_part(path: str | os.PathLike[str]) -> TouchPart:
    """The touch part of a checkpoint, read once per version of the file (its inode, size and mtime).

    Raises:
      FileNotFoundError, ValueError: as :func:`load_checkpoint`.
    """
    resolved = Path(path).resolve()
    st = resolved.stat()
    return _touch_part(str(resolved), (st.st_ino, st.st_size, st.st_mtime_ns))


def load_encoder(ckpt_path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> tuple[TouchEncoder, Normalizer]:
    """Rebuilds the pretrained touch encoder and its normaliser from a checkpoint.

    Args:
      ckpt_path: a ``ckpt-*.pt`` from ``pretrain``.
      map_location: device for the tensors.

    Returns:
      (encoder in eval mode, normaliser), fresh modules that share no tensor with any other call;
      apply as ``encoder(normalizer(t))`` with ``t`` float [B, T, D] built by ``touch_input``.
    """
    part = read_touch_part(ckpt_path)
    cfg = PretrainConfig.from_dict(dict(part.config))
    normalizer = Normalizer(part.mean, part.std)  # copies the statistics
    encoder = TouchEncoder(normalizer.dim, cfg.touch_hidden)
    encoder.load_state_dict(part.touch_state)  # copies the weights
    return encoder.to(map_location).eval(), normalizer.to(map_location)


def check_compatible(ckpt: Mapping[str, Any], config: PretrainConfig, path: Path,
                     identity: Mapping[str, Any] | None = None) -> None:
    """Raises ValueError unless ``ckpt`` was written by this config (and, if given, this data and code)."""
    saved, now = ckpt["config"], config.to_dict()
    diff = sorted(k for k in set(saved) | set(now) if k not in RESUMABLE_CHANGES and saved.get(k) != now.get(k))
    if identity is not None:
        old = ckpt.get("identity") or {}
        diff += [f"{k} (identity)" for k in ("data", "code") if old.get(k) != identity.get(k)]
    if diff:
        detail = ", ".join(f"{k}: {saved.get(k)!r} → {now.get(k)!r}" if "(identity)" not in k else k for k in diff)
        raise ValueError(f"{path}: checkpoint was written with a different config, data or code ({detail}); "
                         "use another out_dir")


def checkpoint_dict(step: int, state: TrainingState, *, config: PretrainConfig, identity: Mapping[str, Any],
                    precision: str, device: torch.device) -> dict[str, Any]:
    """The checkpoint of ``state`` at ``step``, with this process's global RNG states (``device``'s CUDA state)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "step": step,
        "config": config.to_dict(),
        "identity": dict(identity),
        "precision": precision,
        "model": state.model.state_dict(),
        "optimizer": state.optimizer.state_dict(),
        "rng": rng_state(device),
        "normalizer": state.normalizer.stats(),
        "history": torch.tensor(state.history, dtype=torch.float64).reshape(-1, 3),
        "elapsed": state.elapsed,
    }


def write_checkpoint(path: Path, ckpt: dict[str, Any]) -> None:
    """Writes ``ckpt`` to ``path`` atomically: a reader, or a run killed mid-write, sees the old file or the new one."""
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    atomic_write_bytes(path, buf.getvalue())


def prune_checkpoints(out: Path, config: PretrainConfig) -> None:
    """Drops the oldest periodic checkpoints beyond ``config.keep_checkpoints`` (the final one and those
    of ``keep_steps`` always stay)."""
    periodic = [(s, p) for s, p in list_checkpoints(out) if s != config.steps and s not in config.keep_steps]
    for _, p in periodic[: max(0, len(periodic) - config.keep_checkpoints)]:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
