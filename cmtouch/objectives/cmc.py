"""CMC (Tian et al. 2019) across vision and touch: n-pairs with negatives from the whole batch.

Same symmetric objective as TCN, but each touch anchor x_{b, j} is
contrasted with every sampled vision latent of the batch (all sequences),
and each vision anchor with the touch latents at every sampled step of the
batch.
"""

from __future__ import annotations

import torch

from cmtouch.objectives.base import LatentBatch, Objective, gather_steps, require_vision
from cmtouch.objectives.common import symmetric_npairs


def cmc_loss(v: torch.Tensor, x: torch.Tensor, v_steps: torch.Tensor) -> torch.Tensor:
    """CMC loss.

    Args:
      v: vision latents [B, K, D].
      x: touch latents [B, T, D].
      v_steps: int64 [B, K] (distinct per row).

    Returns:
      Scalar loss.

    Raises:
      ValueError: fewer than 2 vision latents in the batch.
    """
    if v.shape[0] * v.shape[1] < 2:
        raise ValueError("cmc: needs at least 2 vision latents in the batch")
    d = v.shape[-1]
    return symmetric_npairs(gather_steps(x, v_steps).reshape(-1, d), v.reshape(-1, d))


class CMC(Objective):
    """Contrastive multiview coding objective (no parameters)."""

    name = "cmc"

    def forward(self, batch: LatentBatch, generator: torch.Generator | None = None) -> torch.Tensor:
        """Returns the symmetric batch-wide n-pairs loss (``generator`` unused)."""
        return cmc_loss(require_vision(batch, self.name), batch.x, batch.v_steps)
