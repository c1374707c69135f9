"""L3-net (Arandjelović & Zisserman 2017) for vision/touch: sync vs non-sync pairs.

Per sampled vision latent v_{b,j} we form one positive (v_{b,j}, x_{b,j}) and
one negative (SPEC §7: positives : negatives = 1 : 1). Half of the negatives
(a random half) come from the same episode at another step,
(v_{b,j}, x_{b,i}) with i ≠ j; the other half from another episode of the
batch at a uniformly drawn step, (v_{b,j}, x_{b',i}) with b' ≠ b. With one
sequence per batch every negative is within-episode; with one step every
negative is across episodes. Head: concat(v, x) → 256 ReLU → 256 ReLU → 1,
binary cross-entropy.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from cmtouch.objectives.base import LatentBatch, Objective, require_vision
from cmtouch.objectives.common import PairSet, mlp_head, to_device

__all__ = ["PairSet", "L3", "l3_loss", "mlp_head", "pair_features", "sample_l3_pairs"]


def sample_l3_pairs(v_steps: torch.Tensor, T: int, generator: torch.Generator | None = None) -> PairSet:
    """Samples L3 pairs: every vision latent once positive, once negative.

    Args:
      v_steps: int64 [B, K] time step of each vision latent.
      T: touch steps per sequence.
      generator: drives the draws (they run on its device; the pairs on ``v_steps``' device).

    Returns:
      ``PairSet`` of 2·B·K pairs (positives first), ``label`` float 1/0.

    Raises:
      ValueError: B = 1 and T = 1 (no negative exists).
    """
    B, K = v_steps.shape
    if B == 1 and T == 1:
        raise ValueError("l3: need at least 2 sequences or 2 steps to form negatives")
    n = B * K
    dev = v_steps.device
    within, shift_t, other_t, shift_b = to_device(_l3_draws(n, B, T, generator, dev), dev)
    anchor = torch.arange(n, device=dev)
    seq = anchor // K
    step = v_steps.reshape(-1)
    neg_seq = torch.where(within.bool(), seq, (seq + shift_b) % B)
    neg_step = torch.where(within.bool(), (step + shift_t) % T, other_t)
    return PairSet(
        v_index=torch.cat([anchor, anchor]),
        x_seq=torch.cat([seq, neg_seq]),
        x_step=torch.cat([step, neg_step]),
        label=torch.cat([torch.ones(n, device=dev), torch.zeros(n, device=dev)]),
    )


def _l3_draws(n: int, B: int, T: int, generator: torch.Generator | None, device: torch.device) -> list[torch.Tensor]:
    """The random draws of one batch's negatives, int64 [n] each, on the generator's device.

    Returns ``[within, shift_t, other_t, shift_b]``: whether each anchor's
    negative is within its episode (a random half; all if B = 1, none if
    T = 1), the step shift of a within-episode negative (i ≠ j), the step of
    an across-episode one, and the sequence shift of an across-episode one
    (b' ≠ b). They depend on the shapes only, so they are drawn where the
    generator lives and reach ``v_steps``' device in one copy.
    """
    dev = generator.device if generator is not None else device
    if B == 1:
        within = torch.ones(n, dtype=torch.int64, device=dev)
    elif T == 1:
        within = torch.zeros(n, dtype=torch.int64, device=dev)
    else:
        within = torch.zeros(n, dtype=torch.int64, device=dev)
        within[torch.randperm(n, generator=generator, device=dev)[: n // 2]] = 1
    shift_t = torch.randint(1, max(T, 2), (n,), generator=generator, device=dev)
    other_t = torch.randint(0, T, (n,), generator=generator, device=dev)
    shift_b = torch.randint(1, max(B, 2), (n,), generator=generator, device=dev)
    return [within, shift_t, other_t, shift_b]


def pair_features(v: torch.Tensor, x: torch.Tensor, pairs: PairSet) -> torch.Tensor:
    """concat(v, x) of every pair: [P, 2D]."""
    pairs = pairs.to(x.device)
    return torch.cat([v.reshape(-1, v.shape[-1])[pairs.v_index], x[pairs.x_seq, pairs.x_step]], dim=-1)


def l3_loss(head: nn.Module, v: torch.Tensor, x: torch.Tensor, pairs: PairSet) -> torch.Tensor:
    """Binary cross-entropy of the sync classifier on ``pairs``.

    Args:
      head: maps [P, 2D] → [P, 1] logits.
      v: vision latents [B, K, D].
      x: touch latents [B, T, D].
      pairs: from ``sample_l3_pairs``.

    Returns:
      Scalar mean BCE.
    """
    pairs = pairs.to(x.device)
    logits = head(pair_features(v, x, pairs)).squeeze(-1)
    return F.binary_cross_entropy_with_logits(logits, pairs.label.to(logits))


class L3(Objective):
    """L3-net objective.

    Args:
      latent_dim: size of v and x (128).
      hidden: MLP width (256).
    """

    name = "l3"

    def __init__(self, latent_dim: int = 128, hidden: int = 256) -> None:
        super().__init__()
        self.head = mlp_head(2 * latent_dim, hidden, 1)

    def forward(self, batch: LatentBatch, generator: torch.Generator | None = None) -> torch.Tensor:
        """Samples pairs and returns the BCE loss."""
        v = require_vision(batch, self.name)
        return l3_loss(self.head, v, batch.x, sample_l3_pairs(batch.v_steps, batch.T, generator))
