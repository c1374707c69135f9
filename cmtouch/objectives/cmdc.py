"""CMDC (Aytar et al. 2018) for vision/touch: classify the temporal distance of a pair.

Classes are the intervals of |i − j| (supplement §4): {[0], [1], [2–3],
[4–5], [6–200]}. Pairs (v_{b,j}, x_{b,i}) come from one sequence, j a
sampled vision step. Sampling is balanced over the intervals (SPEC §7): B·K
pairs per batch, class counts differ by at most one; for each pair we draw
its class, then a vision anchor for which that class is possible, then a
touch step uniformly among those at a distance in the interval. An interval
no anchor can reach (e.g. [6–200] when T ≤ 6) is left out of the balance.
Head: v ⊙ x (element-wise product) → 256 ReLU → 256 ReLU → 5, softmax
cross-entropy. The paper says only "given (v, x) we run them through a
two-layers MLP" and "we follow the same setting described in [Aytar et al.]";
we read that setting as combining the two embeddings by element-wise product
before the classifier. Measured (4 props × 3 episodes, batches 4 × 20, K = 5,
paper init, 200 steps at lr 1e-4): concat 1.613 → 1.604 (−0.6 %), product
1.609 → 1.497 (−6.9 %); concat stays near ln 5 where the product learns.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from cmtouch.objectives.base import LatentBatch, Objective, require_vision
from cmtouch.objectives.l3 import PairSet, mlp_head

INTERVALS: tuple[tuple[int, int], ...] = ((0, 0), (1, 1), (2, 3), (4, 5), (6, 200))


def distance_class(distance: torch.Tensor | int) -> torch.Tensor:
    """Interval index of absolute temporal distances.

    Args:
      distance: int tensor (or int) of |i − j|.

    Returns:
      int64 tensor of class ids 0..4.

    Raises:
      ValueError: a distance is negative or above 200.
    """
    d = torch.as_tensor(distance, dtype=torch.int64)
    if d.numel() and (int(d.min()) < 0 or int(d.max()) > INTERVALS[-1][1]):
        raise ValueError(f"cmdc: distances must lie in [0, {INTERVALS[-1][1]}], got range [{int(d.min())}, {int(d.max())}]")
    uppers = torch.tensor([hi for _, hi in INTERVALS])
    return torch.bucketize(d, uppers, right=False)


def _feasible(steps: torch.Tensor, T: int) -> torch.Tensor:
    """[n, C] whether some touch step in [0, T) lies at a distance in interval c from each step."""
    i = torch.arange(T)
    d = (i[None, :] - steps[:, None]).abs()  # [n, T]
    return torch.stack([((d >= lo) & (d <= hi)).any(1) for lo, hi in INTERVALS], dim=1)


def sample_cmdc_pairs(v_steps: torch.Tensor, T: int, generator: torch.Generator | None = None) -> PairSet:
    """Samples B·K distance-classification pairs balanced over the intervals.

    Args:
      v_steps: int64 [B, K] time step of each vision latent.
      T: touch steps per sequence.
      generator: CPU generator for the draws.

    Returns:
      ``PairSet`` with int64 class labels.
    """
    v_steps = v_steps.cpu()
    B, K = v_steps.shape
    n = B * K
    steps = v_steps.reshape(-1)
    feas = _feasible(steps, T)  # [n, C]
    classes = [c for c in range(len(INTERVALS)) if bool(feas[:, c].any())]
    offset = int(torch.randint(0, len(classes), (1,), generator=generator))
    label = torch.tensor(classes)[(torch.arange(n) + offset) % len(classes)]
    anchor = torch.empty(n, dtype=torch.int64)
    for c in classes:
        sel = (label == c).nonzero().squeeze(1)
        ok = feas[:, c].nonzero().squeeze(1)
        anchor[sel] = ok[torch.randint(0, len(ok), (len(sel),), generator=generator)]
    j = steps[anchor]
    d = (torch.arange(T)[None, :] - j[:, None]).abs()  # [n, T]
    lo = torch.tensor([INTERVALS[c][0] for c in range(len(INTERVALS))])[label]
    hi = torch.tensor([INTERVALS[c][1] for c in range(len(INTERVALS))])[label]
    mask = (d >= lo[:, None]) & (d <= hi[:, None])
    x_step = torch.multinomial(mask.float(), 1, generator=generator).squeeze(1)
    return PairSet(v_index=anchor, x_seq=anchor // K, x_step=x_step, label=label)


def pair_product(v: torch.Tensor, x: torch.Tensor, pairs: PairSet) -> torch.Tensor:
    """v ⊙ x of every pair: [P, D]."""
    dev = x.device
    return v.reshape(-1, v.shape[-1])[pairs.v_index.to(dev)] * x[pairs.x_seq.to(dev), pairs.x_step.to(dev)]


def cmdc_loss(head: nn.Module, v: torch.Tensor, x: torch.Tensor, pairs: PairSet) -> torch.Tensor:
    """Softmax cross-entropy of the distance classifier on ``pairs``.

    Args:
      head: maps [P, D] (v ⊙ x) → [P, 5] logits.
      v: vision latents [B, K, D].
      x: touch latents [B, T, D].
      pairs: from ``sample_cmdc_pairs``.

    Returns:
      Scalar mean cross-entropy.
    """
    logits = head(pair_product(v, x, pairs))
    return F.cross_entropy(logits, pairs.label.to(logits.device))


class CMDC(Objective):
    """Cross-modal distance classification.

    Args:
      latent_dim: size of v and x (128).
      hidden: MLP width (256).
    """

    name = "cmdc"

    def __init__(self, latent_dim: int = 128, hidden: int = 256) -> None:
        super().__init__()
        self.head = mlp_head(latent_dim, hidden, len(INTERVALS))

    def forward(self, batch: LatentBatch, generator: torch.Generator | None = None) -> torch.Tensor:
        """Samples balanced pairs and returns the cross-entropy."""
        v = require_vision(batch, self.name)
        return cmdc_loss(self.head, v, batch.x, sample_cmdc_pairs(batch.v_steps, batch.T, generator))
