"""The few-shot training loop every classifier shares: standardisation, minibatches, Adam with early stopping.

One fit is a :class:`FitJob` (a fresh model, its data, its step budget, its
minibatch generator and optional validation part) run under a
:class:`FitRecipe`; :func:`fit` trains it alone, ``cmtouch.evaluate.stacked``
trains many alike at once with the same arithmetic per member.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Iterator

import numpy as np
import torch
from torch import nn


class Standardize(nn.Module):
    """Fixed affine standardisation ``(x − mean) / std`` (buffers, not trained)."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("mean", mean.detach().clone().float())
        self.register_buffer("std", std.detach().clone().float())

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        return (x - self.mean) / self.std

    @classmethod
    def fit(cls, x: torch.Tensor, enabled: bool = True) -> Standardize:
        """Statistics of ``x`` [N, F]; identity when disabled; zero std → 1."""
        if not enabled:
            return cls(torch.zeros(x.shape[1]), torch.ones(x.shape[1]))
        mean = x.mean(dim=0)
        std = x.std(dim=0, unbiased=False)
        std = torch.where(std > 1e-6, std, torch.ones_like(std))
        return cls(mean, std)


def check_xy(x: np.ndarray, y: np.ndarray, n_classes: int, name: str) -> None:
    """Refuses mismatched, empty, out-of-range or non-finite few-shot data (``name`` says which)."""
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"{name}: {x.shape[0]} inputs but {y.shape[0]} labels")
    if x.shape[0] == 0:
        raise ValueError(f"{name}: no episodes")
    if y.ndim != 1 or (y.size and (y.min() < 0 or y.max() >= n_classes)):
        raise ValueError(f"{name}: labels must be 1-d in [0, {n_classes}), got range [{y.min()}, {y.max()}]")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: non-finite inputs")


def validation_split(y: np.ndarray, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
    """Stratified carve of a validation part from the training labels.

    Args:
      y: training labels.
      val_fraction: share of each class held out.
      rng: randomness of the carve.

    Returns:
      (train indices, val indices), or ``None`` when some class would get no
      validation episode or no training episode (then: fixed steps).
    """
    train_idx, val_idx = [], []
    for c in np.unique(y):
        idx = np.flatnonzero(y == c)
        n_val = int(np.floor(idx.size * val_fraction + 1e-9))
        if n_val < 1 or n_val >= idx.size:
            return None
        perm = rng.permutation(idx)
        val_idx.append(perm[:n_val])
        train_idx.append(perm[n_val:])
    return np.sort(np.concatenate(train_idx)), np.sort(np.concatenate(val_idx))


def generator(seed: int, device: torch.device) -> torch.Generator:
    """The minibatch generator of a fit, on the fit's device (on the CPU: today's stream exactly)."""
    return torch.Generator(device=device).manual_seed(seed)


def batches(n: int, batch_size: int | None, steps: int, gen: torch.Generator) -> Iterator[torch.Tensor | None]:
    """Yields ``None`` (the full range: no gather needed) or reshuffled minibatch indices.

    The indices are drawn on the generator's device, so a fit on a GPU gathers
    without a host copy each step; on the CPU the draws are the same stream as
    a CPU ``torch.randperm`` with that generator.
    """
    if batch_size is None or batch_size >= n:
        for _ in range(steps):
            yield None
        return
    perm = torch.randperm(n, generator=gen, device=gen.device)
    pos = 0
    for _ in range(steps):
        if pos + batch_size > n:
            perm = torch.randperm(n, generator=gen, device=gen.device)
            pos = 0
        yield perm[pos : pos + batch_size]
        pos += batch_size


@torch.no_grad()
def predict_logits(model: nn.Module, x: torch.Tensor, batch: int) -> torch.Tensor:
    """``model`` on ``x`` in chunks of ``batch``, in eval mode (training mode restored)."""
    model.eval()
    out = torch.cat([model(x[i : i + batch]) for i in range(0, x.shape[0], batch)])
    model.train()
    return out


@dataclasses.dataclass(frozen=True)
class FitRecipe:
    """What every fit of one few-shot call shares: minibatch size, Adam's rate, the early-stopping rule."""

    batch_size: int | None
    lr: float
    eval_every: int
    patience: int
    eval_batch: int


@dataclasses.dataclass
class FitJob:
    """One fit: a fresh model, its data, its step budget, its generator and validation; ``used`` is set by the fit."""

    model: nn.Module
    x: torch.Tensor
    y: torch.Tensor
    steps: int
    gen: torch.Generator
    val: tuple[torch.Tensor, torch.Tensor] | None
    used: int = 0


def fit(job: FitJob, recipe: FitRecipe) -> int:
    """Adam on cross-entropy; sets and returns ``job.used``, the step count to keep.

    Without ``job.val`` trains exactly ``job.steps``; with it checks the
    validation loss every ``eval_every`` steps, keeps the best state (loaded
    back into the model) and stops after ``patience`` checks without improvement.
    """
    model, x, y, val = job.model, job.x, job.y, job.val
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=recipe.lr)
    loss_fn = nn.CrossEntropyLoss()
    best_loss, best_step, best_state, bad = float("inf"), job.steps, None, 0
    model.train()
    for step, idx in enumerate(batches(x.shape[0], recipe.batch_size, job.steps, job.gen), start=1):
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(model(x), y) if idx is None else loss_fn(model(x[idx]), y[idx])
        loss.backward()
        opt.step()
        if val is not None and (step % recipe.eval_every == 0 or step == job.steps):
            vloss = float(loss_fn(predict_logits(model, val[0], recipe.eval_batch), val[1]))
            if vloss < best_loss - 1e-6:
                best_loss, best_step, bad = vloss, step, 0
                best_state = copy.deepcopy(model.state_dict())
            else:
                bad += 1
                if bad >= recipe.patience:
                    break
    job.used = job.steps
    if val is not None and best_state is not None:
        model.load_state_dict(best_state)
        job.used = best_step
    return job.used
