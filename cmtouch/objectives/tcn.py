"""TCN n-pairs (Sermanet et al. 2018) across vision and touch, negatives within each sequence.

For sequence b and its sampled steps j_1..j_K, with a_m = x_{b, j_m} and
p_n = v_{b, j_n}, the touch→vision term is −log exp(a_mᵀp_m) / Σ_n exp(a_mᵀp_n)
and the vision→touch term swaps the roles (the paper's symmetric loss). The
loss is the mean of both, averaged over anchors. Raw dot products, no
temperature: the paper's formula.
"""

from __future__ import annotations

import torch

from cmtouch.objectives.base import LatentBatch, Objective, RunShape, gather_steps, require_vision
from cmtouch.objectives.common import symmetric_npairs

__all__ = ["TCN", "symmetric_npairs", "tcn_loss"]


def tcn_loss(v: torch.Tensor, x: torch.Tensor, v_steps: torch.Tensor) -> torch.Tensor:
    """TCN loss, negatives from the same sequence only.

    Args:
      v: vision latents [B, K, D].
      x: touch latents [B, T, D].
      v_steps: int64 [B, K] (distinct per row).

    Returns:
      Scalar loss.

    Raises:
      ValueError: K < 2 (no negative).
    """
    if v.shape[1] < 2:
        raise ValueError(f"tcn: needs at least 2 sampled vision steps per sequence, got K={v.shape[1]}")
    return symmetric_npairs(gather_steps(x, v_steps), v)


class TCN(Objective):
    """Time-contrastive n-pairs objective (no parameters)."""

    name = "tcn"

    @classmethod
    def config_problems(cls, config: RunShape) -> list[str]:
        """TCN's negatives are the other sampled steps of a sequence: it needs K ≥ 2."""
        return [] if config.k >= 2 else ["tcn needs vision_steps >= 2 (negatives come from the sampled steps)"]

    def forward(self, batch: LatentBatch, generator: torch.Generator | None = None) -> torch.Tensor:
        """Returns the symmetric within-sequence n-pairs loss (``generator`` unused)."""
        return tcn_loss(require_vision(batch, self.name), batch.x, batch.v_steps)
