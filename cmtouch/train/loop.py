"""Cross-modal pretraining: the loop.

One step: draw B sequences of T steps from the training episodes, encode touch at every step and vision
at K sampled steps per sequence (K = T is the paper), evaluate the objective, take an Adam step (paper:
B = 16, T = 200, 300 000 steps, lr 1e-3 for CM-GEN and 1e-4 otherwise). A batch is a pure function of its
step (:mod:`cmtouch.train.batches`) and a checkpoint restores everything else (:mod:`cmtouch.train.checkpoint`),
so a resumed run replays exactly what the uninterrupted one would have done.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import torch
from torch import nn

from cmtouch.models.touch import Normalizer
from cmtouch.train.batches import EpisodeBatches, HostBatch, batch_source, pair_generator, prefetched, training_episodes
from cmtouch.train.checkpoint import (
    TrainingState,
    check_compatible,
    checkpoint_dict,
    checkpoint_path,
    list_checkpoints,
    load_checkpoint,
    prune_checkpoints,
    set_rng_state,
    write_checkpoint,
)
from cmtouch.train.config import PretrainConfig
from cmtouch.train.curves import plot_loss_curve, write_loss_csv
from cmtouch.train.distributed import DistInfo, data_parallel, placed, resolve_precision
from cmtouch.train.model import CrossModalModel
from cmtouch.train.rundir import locked_run_dir


@dataclass(frozen=True)
class ExistingRun:
    """What :func:`pretrain` does with the checkpoints already in ``config.out_dir``.

    Attributes:
      resume: continue from the newest checkpoint (a run whose final checkpoint exists returns at once);
        False starts over (the old run is moved aside).
      on_config_change: when they are of a different config, data or code: ``"error"`` raises; ``"replace"``
        moves the old directory aside to ``<out_dir>.replaced-<n>`` (nothing is deleted) and trains afresh —
        what the pipeline does when a preset's parameters change.
    """

    resume: bool = True
    on_config_change: str = "error"

    def __post_init__(self) -> None:
        if self.on_config_change not in ("error", "replace"):
            raise ValueError(f"on_config_change must be 'error' or 'replace', not {self.on_config_change!r}")


def pretrain(
    config: PretrainConfig,
    episodes: Sequence[Mapping[str, Any]] | None = None,
    *,
    existing: ExistingRun = ExistingRun(),
    progress: bool = True,
    distributed: bool | None = None,
    verify: bool = True,
) -> Path:
    """Runs (or resumes) pretraining and returns the final checkpoint.

    Args:
      config: the run.
      episodes: training episodes in memory; None reads ``config.data_dir``'s train split with its frames in
        the dataset's frame cache (``cached_train_episodes``; built on first use, host memory bounded).
        Either way, only pass the train split: the touch normaliser's stats come from these episodes.
      existing: what to do with a run already in ``out_dir`` (default: resume it, refuse a changed one).
      progress: show a tqdm bar.
      distributed: None joins a torchrun group when WORLD_SIZE > 1; True forces it.
      verify: check the dataset's shards against their manifest sha256s (False: trust them, for huge data
        already verified; the run's identity still comes from the manifest's digests).

    Returns:
      Path of the checkpoint at ``config.steps``.
    """
    _check_inputs(config, episodes)
    with locked_run_dir(config, resume=existing.resume, on_config_change=existing.on_config_change,
                        verify=verify) as run_dir:
        if run_dir.finished:
            return run_dir.final
        # The frame cache is opened (the first rank to get here builds it; the others wait for it) before the
        # process group is joined, so that no rank waits in a collective while one decodes the data.
        run_episodes = training_episodes(config, episodes, verify)
        with placed(config, distributed) as placement:  # device, process group, torch threads
            source = batch_source(config, run_episodes, placement.dist.rank)
            run = Run(config, run_dir.path, run_dir.identity, placement.device, placement.dist)
            state = run.restore(source, run_dir.latest)
            model = run.prepare(state)  # DDP in a process group, train mode, the step-0 checkpoint
            with run.progress(state, progress) as bar:
                for step, batch in prefetched(source, state.step + 1, config.steps, config.prefetch, run.pin):
                    loss = run.optimize(model, state.optimizer, batch, step)
                    run.record(state, step, loss, bar)
                    if run.saves_at(step):
                        run.checkpoint(state, step)
            run.finish()
    return run_dir.final


class DivergedError(FloatingPointError):
    """Training produced a non-finite loss or non-finite weights; nothing of it was checkpointed.

    The message names the step and the last good checkpoint, which stays the resume point.
    """


def _check_inputs(config: PretrainConfig, episodes: Sequence[Mapping[str, Any]] | None) -> None:
    """Refuses a call that cannot run, before anything is read or written."""
    if episodes is None and config.data_dir is None:
        raise ValueError("pretrain: pass episodes or set config.data_dir")


class Run:
    """One run in its locked ``out_dir``: restores its state, takes its steps and writes its checkpoints.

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
        self.pin = device.type == "cuda"  # batches in pinned memory copy to the GPU asynchronously
        self._autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if self.precision == "bf16"
                          else contextlib.nullcontext())
        self._checked = 0  # losses of state.history already checked finite (restored ones were, when written)
        self._t0 = time.perf_counter()  # start of the timed interval since the last checkpoint
        self._elapsed = 0.0  # training time up to the last recorded step

    def restore(self, source: EpisodeBatches, latest: Path | None) -> TrainingState:
        """The state to train from: the checkpoint ``latest`` (checked against this run), or a fresh
        model (seeded by ``config.seed``, the same on every rank) with the normaliser fitted on ``source``."""
        config = self.config
        ckpt = None
        if latest is not None:
            ckpt = load_checkpoint(latest)
            check_compatible(ckpt, config, latest, self.identity)
            normalizer = Normalizer(ckpt["normalizer"]["mean"], ckpt["normalizer"]["std"])
        else:
            normalizer = Normalizer.from_arrays(source.touch)
        torch.manual_seed(config.seed)  # same init on every rank and every run
        model = CrossModalModel(config, normalizer).to(self.device)
        optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
        state = TrainingState(model, optimizer, normalizer)
        if ckpt is not None:
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            set_rng_state(ckpt["rng"], self.device)
            state.step = int(ckpt["step"])
            state.elapsed = float(ckpt["elapsed"])
            state.history = [(int(r[0]), float(r[1]), float(r[2])) for r in ckpt["history"].tolist()]
            self._checked = len(state.history)
        return state

    def prepare(self, state: TrainingState) -> nn.Module:
        """The module to train: ``state.model`` (under DDP in a process group) in train mode. A fresh run
        that keeps step 0 checkpoints the untrained encoder first: the compute curve's step 0 (the frozen
        random baseline, the same init)."""
        model = data_parallel(state.model, self.dist_info)
        state.model.train()
        if state.step == 0 and 0 in self.config.keep_steps:
            self.save(state, 0)
        return model

    @contextlib.contextmanager
    def progress(self, state: TrainingState, show: bool) -> Iterator[Any]:
        """A tqdm bar over the run's steps (rank 0, when ``show``); the timed interval starts here."""
        from tqdm.auto import tqdm

        config = self.config
        bar = tqdm(total=config.steps, initial=state.step, disable=not (show and self.is_main),
                   desc=f"pretrain {config.objective}", unit="step", dynamic_ncols=True)
        self._t0 = time.perf_counter()
        try:
            yield bar
        finally:
            bar.close()

    def optimize(self, model: nn.Module, optimizer: torch.optim.Optimizer, batch: HostBatch, step: int) -> torch.Tensor:
        """One optimizer step on ``batch``; returns its loss (on the device: reading it would sync).

        Raises:
          DivergedError: Adam's update does not fit the weights' float32 (10 × lr at step 1, say).
        """
        touch = batch.touch.to(self.device, non_blocking=True)
        v_steps = batch.v_steps  # stays on the host (DDP is told no device_ids): pairs and index checks run there, no syncs
        frames = batch.frames.to(self.device, non_blocking=True)
        with self._autocast:
            loss = model(touch, v_steps, frames, pair_generator(self.config.seed, self.dist_info.rank, step))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        try:
            optimizer.step()
        except RuntimeError as e:
            if "overflow" not in str(e):
                raise
            self._diverged(f"the optimizer step overflowed the weights' float32 at step {step} ({e})")
        return loss

    def record(self, state: TrainingState, step: int, loss: torch.Tensor, bar: Any) -> None:
        """Notes ``step``'s loss and time in ``state``; every 10 steps (a host sync) shows the loss and checks it.

        Raises:
          DivergedError: the loss is not finite (the message names the first step whose loss was not).
        """
        state.step = step
        self._elapsed = state.elapsed + time.perf_counter() - self._t0
        state.pending.append((step, loss.detach().float(), self._elapsed))
        bar.update(1)
        if step % 10 == 0 or step == self.config.steps:
            value = loss.item()
            if not np.isfinite(value):
                state.flush()
                self._check_finite(state, step)
            bar.set_postfix(loss=f"{value:.4f}")

    def saves_at(self, step: int) -> bool:
        """Whether ``step`` is checkpointed: the final step, a kept step, or every ``ckpt_every``."""
        config = self.config
        return step == config.steps or step in config.keep_steps or bool(config.ckpt_every and step % config.ckpt_every == 0)

    def checkpoint(self, state: TrainingState, step: int) -> None:
        """Closes the timed interval at the recorded ``step`` (the checkpoint's ``elapsed``) and saves it."""
        state.elapsed, self._t0 = self._elapsed, time.perf_counter()
        self.save(state, step)

    def save(self, state: TrainingState, step: int) -> None:
        """Checkpoints ``state`` at ``step``: every rank flushes its losses, rank 0 writes the checkpoint
        (atomically) and ``loss.csv``, and drops periodic checkpoints beyond ``keep_checkpoints``."""
        state.flush()
        self._check_finite(state, step)  # every rank: the weights are the same on all of them
        if not self.is_main:
            return
        ckpt = checkpoint_dict(step, state, config=self.config, identity=self.identity, precision=self.precision,
                               device=self.device)
        write_checkpoint(checkpoint_path(self.out, step), ckpt)
        write_loss_csv(self.out / "loss.csv", state.history)
        prune_checkpoints(self.out, self.config)

    def finish(self) -> None:
        """Plots the loss curve (rank 0, when ``config.plot_loss``); a plot never fails a finished run."""
        if self.is_main and self.config.plot_loss:
            with contextlib.suppress(Exception):
                plot_loss_curve(self.out / "loss.csv")

    def _check_finite(self, state: TrainingState, step: int) -> None:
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

    def _diverged(self, what: str) -> NoReturn:
        """Raises :class:`DivergedError`: what happened, and the checkpoint a rerun resumes from."""
        good = list_checkpoints(self.out)
        where = (f"the last good checkpoint {good[-1][1]} stays the resume point" if good
                 else "no checkpoint was written, so a rerun starts from step 0")
        raise DivergedError(f"pretrain: training diverged ({self.config.objective}, lr {self.config.learning_rate:g}): "
                            f"{what}; nothing of it was checkpointed; {where}; to train with a lower --lr use "
                            "another --out")
