"""The touch encoders few-shot methods freeze or fine-tune: pretrained checkpoints, released encoders, step 0.

The random encoder (one definition): the untrained touch encoder of the same
source run and pretraining seed — the step-0 checkpoint every pretraining run
keeps (the same touch init for every objective of a seed), frozen. Without
any checkpoint of that run it is the same init rebuilt from the seed
(:func:`untrained_encoder`, tested equal to step 0).

Checkpoints: ``checkpoints/<objective>/<dataset>-<all|set1|set2>[-seed<N>]/ckpt-*.pt``
(:func:`cmtouch.pretrain_plan.run_dir`); the run's configured final step is
used unless another is asked for.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cmtouch.evaluate.method_names import RELEASED
from cmtouch.models.touch import PAPER_HIDDEN, Normalizer
from cmtouch.pretrain_plan import run_dir


def released_encoder(method: str) -> SourceEncoder:
    """The released encoder of ``released-<objective>`` (``cmtouch.pretrained``), with its own input statistics."""
    from cmtouch.pretrained import read_released, released_parts, released_path

    path = released_path(method.removeprefix(RELEASED))
    record = read_released(path)
    stats, encoder = released_parts(record)
    cfg = record["config"]
    touch_steps = int(record["step"]) * int(cfg["batch_size"]) * int(cfg["seq_len"])
    return SourceEncoder(encoder.eval(), stats, touch_steps, str(path))


def find_checkpoint(root: str | Path, objective: str, dataset: str, subset: str, step: int | None = None,
                    pretrain_seed: int = 0) -> Path:
    """The checkpoint of (objective, dataset, subset, seed) at ``step``, checked to be that objective's.

    Args:
      root: pretraining root.
      objective, dataset, subset, pretrain_seed: which run.
      step: the step to take; None = the run's configured final step (read
        from its newest checkpoint's config), never simply the highest file.

    Raises:
      FileNotFoundError: no checkpoint of that step (the message lists the steps present).
      ValueError: the checkpoint was written by another objective or seed.
    """
    from cmtouch.train.checkpoint import checkpoint_path, list_checkpoints, read_touch_part

    d = run_dir(root, objective, dataset, subset, pretrain_seed)
    found = list_checkpoints(d)
    if not found:
        raise FileNotFoundError(f"no checkpoint ckpt-*.pt for {objective} {dataset}:{subset} seed {pretrain_seed} in {d}")
    if step is None:
        step = int(read_touch_part(found[-1][1]).config["steps"])
    path = checkpoint_path(d, step)
    if not path.is_file():
        raise FileNotFoundError(f"{d}: no checkpoint of step {step} (present: {[s for s, _ in found]})")
    config = read_touch_part(path).config
    if config.get("objective") != objective or int(config.get("seed", 0)) != int(pretrain_seed):
        raise ValueError(f"{path}: written by objective {config.get('objective')!r} seed {config.get('seed')}, "
                         f"evaluated as {objective!r} seed {pretrain_seed}; refusing")
    return path


@dataclasses.dataclass(frozen=True)
class SourceEncoder:
    """A touch encoder of one source run, without an input normaliser, and what is known of its training.

    Attributes:
      encoder: the ``TouchEncoder`` (eval mode), ``[B, T, 63] → [B, T, F]`` on standardised inputs.
      source_stats: the pretraining set's input statistics (its checkpoint's normaliser).
      touch_steps: touch steps it was pretrained on (step × batch × sequence length; 0 untrained).
      label: where it came from (a checkpoint path), named in errors.
    """

    encoder: nn.Module
    source_stats: Normalizer
    touch_steps: int
    label: str

    def frozen(self, stats: Normalizer) -> nn.Module:
        """The encoder behind ``stats``: one module ``[B, T, 63] → [B, T, F]``."""
        return nn.Sequential(stats, self.encoder).eval()


def load_source_encoder(ckpt: Path) -> SourceEncoder:
    """The touch encoder of a checkpoint, its normaliser and its pretraining budget."""
    from cmtouch.train.checkpoint import load_encoder, read_touch_part

    encoder, normalizer = load_encoder(ckpt)
    part = read_touch_part(ckpt)
    cfg = part.config
    return SourceEncoder(encoder, normalizer, part.step * int(cfg["batch_size"]) * int(cfg["seq_len"]), str(ckpt))


def load_frozen_encoder(ckpt: Path) -> nn.Module:
    """Normaliser + pretrained encoder as one module ``[B, T, 63] → [B, T, 128]`` (the checkpoint's own statistics)."""
    enc = load_source_encoder(ckpt)
    return enc.frozen(enc.source_stats)


def untrained_encoder(pretrain_seed: int, source_stats: Normalizer, hidden: Sequence[int] = PAPER_HIDDEN) -> SourceEncoder:
    """The touch init of every pretraining run with ``pretrain_seed``, rebuilt without a checkpoint.

    ``cmtouch.train`` seeds torch with the run's seed and builds the touch
    encoder first, so this equals the touch weights of the step-0 checkpoint
    of that seed (tested); it stands in only where no such checkpoint exists.
    """
    from cmtouch.models.touch import TouchEncoder

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(pretrain_seed))
        encoder = TouchEncoder(source_stats.dim, tuple(hidden))
    return SourceEncoder(encoder.eval(), source_stats, 0, f"untrained touch encoder of pretraining seed {pretrain_seed}")


def scratch_factory(norm: Normalizer) -> Callable[[], nn.Module]:
    """Factory of a randomly initialised (paper init) TouchEncoder behind a fixed input normaliser.

    Args:
      norm: the input normaliser; by the input rule (``cmtouch.evaluate.run``) the target
        task's label-free training statistics.

    Each call builds a fresh encoder from the current torch RNG.
    """
    from cmtouch.models.touch import TouchEncoder

    def make() -> nn.Module:
        return nn.Sequential(copy.deepcopy(norm), TouchEncoder(norm.dim))

    return make


def random_encoder_of(root: Path | None, objectives: Sequence[str], dataset: str, subset: str, seed: int,
                      source_inputs: Callable[[], np.ndarray]) -> SourceEncoder:
    """The random encoder of (source, pretraining seed): its step-0 checkpoint (module doc).

    The step-0 checkpoint of the first objective that has one is taken (every
    objective of a seed starts from the same touch init). Without any
    checkpoint of that run the init is rebuilt from the seed, its source
    statistics computed from ``source_inputs``.

    Raises:
      FileNotFoundError: the run has checkpoints but none kept step 0 (pretrained before every run kept it).
    """
    from cmtouch.objectives.registry import OBJECTIVES
    from cmtouch.train.checkpoint import list_checkpoints

    trained: list[Path] = []  # runs with checkpoints but no step 0
    for objective in dict.fromkeys([*objectives, *OBJECTIVES]) if root is not None else ():
        assert root is not None
        d = run_dir(root, objective, dataset, subset, seed)
        kept = list_checkpoints(d)
        if any(step == 0 for step, _ in kept):
            return load_source_encoder(find_checkpoint(root, objective, dataset, subset, 0, seed))
        trained += [d] if kept else []
    if trained:
        raise FileNotFoundError(f"{trained[0]}: no step-0 checkpoint (ckpt-00000000.pt) for the random encoder of "
                                f"{dataset}:{subset} seed {seed}; every run keeps step 0 now: rerun its pretraining")
    return untrained_encoder(seed, Normalizer.from_arrays(list(source_inputs())))
