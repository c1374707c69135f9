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
before the classifier: with it the loss falls where a concatenation stays near
ln 5 (the check: docs/cmdc_head.md).
"""

from __future__ import annotations

import functools

import torch
from torch import nn
from torch.nn import functional as F

from cmtouch.objectives.base import LatentBatch, Objective, require_vision
from cmtouch.objectives.common import PairSet, mlp_head, to_device

INTERVALS: tuple[tuple[int, int], ...] = ((0, 0), (1, 1), (2, 3), (4, 5), (6, 200))


@functools.cache
def _bounds(device: torch.device) -> torch.Tensor:
    """int64 [2, C]: the lower and upper edge of each interval, on ``device`` (built once per device)."""
    return torch.tensor([[lo for lo, _ in INTERVALS], [hi for _, hi in INTERVALS]], device=device)


def distance_class(distance: torch.Tensor | int) -> torch.Tensor:
    """Interval index of absolute temporal distances (on the distances' device).

    Args:
      distance: int tensor (or int) of |i − j|.

    Returns:
      int64 tensor of class ids 0..4.

    Raises:
      ValueError: a distance is negative or above 200 (host tensors; device
        tensors are checked on the device).
    """
    d = torch.as_tensor(distance, dtype=torch.int64)
    top = INTERVALS[-1][1]
    if d.device.type == "cpu":
        if d.numel() and (int(d.min()) < 0 or int(d.max()) > top):
            raise ValueError(f"cmdc: distances must lie in [0, {top}], got range [{int(d.min())}, {int(d.max())}]")
    else:
        torch._assert_async(((d >= 0) & (d <= top)).all(), f"cmdc: distances must lie in [0, {top}]")
    return torch.bucketize(d, _bounds(d.device)[1], right=False)


def _feasible(steps: torch.Tensor, T: int) -> torch.Tensor:
    """[n, C] whether some touch step in [0, T) lies at a distance in interval c from each step."""
    i = torch.arange(T)
    d = (i[None, :] - steps[:, None]).abs()  # [n, T]
    return torch.stack([((d >= lo) & (d <= hi)).any(1) for lo, hi in INTERVALS], dim=1)


def sample_cmdc_pairs(v_steps: torch.Tensor, T: int, generator: torch.Generator | None = None) -> PairSet:
    """Samples B·K distance-classification pairs balanced over the intervals.

    Host ``v_steps`` (the trainer's) are sampled on the host with the
    generator; device ``v_steps`` on the device (``_sample_on_device``: the
    same distribution, no host read, its uniforms drawn where the generator
    lives).

    Args:
      v_steps: int64 [B, K] time step of each vision latent.
      T: touch steps per sequence.
      generator: drives the draws.

    Returns:
      ``PairSet`` with int64 class labels, on ``v_steps``' device.
    """
    if v_steps.device.type != "cpu":
        return _sample_on_device(v_steps, T, generator)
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


def _nth_true(mask: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Per row of ``mask`` [P, M], the index of a True drawn uniformly by ``u`` [P] in [0, 1) (no host read)."""
    count = mask.sum(1)
    r = torch.minimum((u * count).long(), count - 1)  # which True, 0-based
    return (mask.long().cumsum(1) <= r[:, None]).sum(1)  # positions before the (r+1)-th True


def _sample_on_device(v_steps: torch.Tensor, T: int, generator: torch.Generator | None) -> PairSet:
    """``sample_cmdc_pairs`` on ``v_steps``' device: balanced classes, anchors and steps drawn by inverse CDF.

    Same rules as the host sampler (classes rotate from a random offset over
    the reachable intervals; an anchor uniform among those that can reach the
    class; a touch step uniform within the interval), from 2·B·K + 1 uniforms.
    """
    dev = v_steps.device
    B, K = v_steps.shape
    n = B * K
    C = len(INTERVALS)
    steps = v_steps.reshape(-1)
    d = (torch.arange(T, device=dev)[None, :] - steps[:, None]).abs()  # [n, T]
    lo, hi = _bounds(dev)
    inside = (d[:, None, :] >= lo[None, :, None]) & (d[:, None, :] <= hi[None, :, None])  # [n, C, T]
    reach = inside.any(2)  # [n, C]
    usable = reach.any(0)  # [C]
    classes = (torch.arange(C, device=dev) + C * (~usable).long()).argsort()  # usable classes first, in order
    u_dev = generator.device if generator is not None else dev
    (u,) = to_device([torch.rand(2 * n + 1, generator=generator, device=u_dev)], dev)
    m = usable.sum()
    offset = torch.minimum((u[0] * m).long(), m - 1)
    label = classes[(torch.arange(n, device=dev) + offset) % m]
    anchor = _nth_true(reach[:, label].T, u[1 : n + 1])
    x_step = _nth_true(inside[anchor, label], u[n + 1 :])
    return PairSet(v_index=anchor, x_seq=anchor // K, x_step=x_step, label=label)


def pair_product(v: torch.Tensor, x: torch.Tensor, pairs: PairSet) -> torch.Tensor:
    """v ⊙ x of every pair: [P, D]."""
    pairs = pairs.to(x.device)
    return v.reshape(-1, v.shape[-1])[pairs.v_index] * x[pairs.x_seq, pairs.x_step]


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
    pairs = pairs.to(x.device)
    return F.cross_entropy(head(pair_product(v, x, pairs)), pairs.label)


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
