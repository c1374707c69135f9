"""Cross-modal CPC (van den Oord et al. 2018): touch x_i predicts vision v_{i+k}.

One linear predictor W_k (128 → 128) per offset k: CM-CPC uses k = 1..20,
CM-CPC-H k = −20..20 (history, present, future). For each sampled vision
latent v_{b,j} and offset k with 0 ≤ j − k < T, the prediction
v̂ = W_k x_{b, j−k} is scored against every sampled vision latent of the batch
(SPEC §7: the negatives are all other vision latents in the batch):
−log exp(v̂ᵀv_{b,j}) / Σ_{b',j'} exp(v̂ᵀv_{b',j'}). The loss averages over the
valid pairs of each offset, then over offsets that have any.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from cmtouch.objectives.base import LatentBatch, Objective, require_vision
from cmtouch.objectives.common import to_device

CPC_OFFSETS: tuple[int, ...] = tuple(range(1, 21))
CPC_H_OFFSETS: tuple[int, ...] = tuple(range(-20, 21))


def _offsets_on(offsets: Sequence[int], device: torch.device) -> torch.Tensor:
    """The offsets as an int64 tensor on ``device``: an arange where they are evenly spaced (no copy)."""
    step = offsets[1] - offsets[0] if len(offsets) > 1 else 1
    if step != 0 and all(b - a == step for a, b in zip(offsets, offsets[1:])):
        return torch.arange(offsets[0], offsets[-1] + step, step, device=device)
    return to_device([torch.tensor(offsets)], device)[0]


def _predict(predictors: Sequence[nn.Linear], x: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """Every predictor on its offset's touch latents in one gather and one batched matmul.

    Args:
      predictors: O linear maps D → D.
      x: touch latents [B, T, D].
      src: int64 [O, B, K] touch step of each (offset, vision latent), within [0, T).

    Returns:
      [O, B·K, D]: ``predictors[o](x[b, src[o, b, k]])`` at row b·K + k.
    """
    O, B, K = src.shape
    T, D = x.shape[1], x.shape[2]
    rows = src + torch.arange(B, device=src.device)[None, :, None] * T  # flat index into x's B·T rows
    xs = x.reshape(B * T, D).index_select(0, rows.reshape(-1)).reshape(O, B * K, D)
    weight = torch.stack([p.weight for p in predictors])  # [O, D_out, D_in]
    bias = torch.stack([p.bias for p in predictors])  # [O, D_out]
    return torch.baddbmm(bias[:, None, :], xs, weight.transpose(1, 2))


def _scores(pred: torch.Tensor, v: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Summed InfoNCE of each offset's valid pairs, all offsets in one batched matmul: [O].

    Args:
      pred: [O, N, D] predictions (N = B·K).
      v: vision latents [B, K, D], the candidates of every prediction.
      valid: [O, N] 1 where the pair exists, in the loss dtype.
    """
    O, N, D = pred.shape
    logits = torch.bmm(pred, v.reshape(N, D).T.expand(O, D, N))  # negatives: every sampled vision latent of the batch
    target = torch.arange(N, device=v.device).repeat(O)
    ce = F.cross_entropy(logits.reshape(O * N, N), target, reduction="none").reshape(O, N)
    return (ce * valid).sum(1)


def _host_planned_loss(pred: torch.Tensor, v: torch.Tensor, valid: torch.Tensor, n_valid: list[int]) -> torch.Tensor:
    """Mean over live offsets of each offset's mean InfoNCE, its offsets known on the host.

    The scores run one offset at a time: batching them into one matmul sums v's
    gradient over offsets in another order (1e-8 apart), and the CPU numbers
    stay those of the per-offset loss. Nothing here reads the device.

    Args:
      pred: [O, N, D] predictions.
      v: vision latents [B, K, D].
      valid: [O, N] pair mask in the loss dtype.
      n_valid: valid pairs per offset (host ints).
    """
    N, D = pred.shape[1], pred.shape[2]
    candidates = v.reshape(N, D)
    target = torch.arange(N, device=v.device)
    terms = [(F.cross_entropy(pred[o] @ candidates.T, target, reduction="none") * valid[o]).sum() / n
             for o, n in enumerate(n_valid) if n > 0]
    return torch.stack(terms).mean()


def _device_planned_loss(
    predictors: Sequence[nn.Linear], offsets: Sequence[int], v: torch.Tensor, x: torch.Tensor, v_steps: torch.Tensor
) -> torch.Tensor:
    """``cpc_loss`` with every index and count on ``v_steps``' device: one gather, two batched matmuls, no host read."""
    T = x.shape[1]
    src = v_steps[None] - _offsets_on(list(offsets), v_steps.device)[:, None, None]  # [O, B, K]
    valid = (src >= 0) & (src < T)
    n_valid = valid.sum((1, 2))
    per_offset = _scores(_predict(predictors, x, src.clamp(0, T - 1)), v, valid.flatten(1).to(v.dtype))
    live = n_valid > 0
    return (per_offset / n_valid.clamp(min=1) * live).sum() / live.sum()


def cpc_loss(
    predictors: Sequence[nn.Linear],
    offsets: Sequence[int],
    v: torch.Tensor,
    x: torch.Tensor,
    v_steps: torch.Tensor,
) -> torch.Tensor:
    """Cross-modal InfoNCE over offsets.

    With host ``v_steps`` (the trainer's) the valid pairs are counted on the
    host and the indices reach the device in one copy; with device
    ``v_steps`` everything stays on the device and the scores of all offsets
    are one batched matmul (a batch where no offset fits then gives NaN
    instead of the ValueError, which would need a host read).

    Args:
      predictors: one linear map D → D per offset.
      offsets: the k of each predictor.
      v: vision latents [B, K, D].
      x: touch latents [B, T, D].
      v_steps: int64 [B, K].

    Returns:
      Scalar loss. Offsets without a valid pair contribute nothing, but their
      predictor still gets a (zero) gradient, so DDP sees every parameter used.
    """
    if len(predictors) != len(offsets):
        raise ValueError(f"cpc: {len(predictors)} predictors for {len(offsets)} offsets")
    T = x.shape[1]
    if v_steps.device.type != "cpu":
        return _device_planned_loss(predictors, offsets, v, x, v_steps)
    # The touch gather runs the offsets last to first: x's gradient then sums over offsets in the
    # order autograd summed the per-offset branches, so the CPU numbers stay bit-identical.
    src = v_steps[None] - torch.tensor(list(offsets)[::-1])[:, None, None]  # [O, B, K], offsets reversed
    valid = (src >= 0) & (src < T)
    n_valid = valid.sum((1, 2)).flip(0).tolist()
    if not any(n_valid):
        raise ValueError(f"cpc: no offset in {min(offsets)}..{max(offsets)} fits T={T} with the sampled steps")
    src_d, valid_d = to_device([src.clamp(0, T - 1), valid.long()], x.device)
    pred = _predict(list(predictors)[::-1], x, src_d).flip(0)
    return _host_planned_loss(pred, v, valid_d.flatten(1).flip(0).to(v.dtype), n_valid)


class CPC(Objective):
    """CM-CPC (offsets 1..20) or CM-CPC-H (offsets −20..20).

    Args:
      latent_dim: size of v and x (128).
      offsets: prediction offsets k.
      name: registry name ("cpc" or "cpc_h").
    """

    def __init__(self, latent_dim: int = 128, offsets: Sequence[int] = CPC_OFFSETS, name: str = "cpc") -> None:
        super().__init__()
        self.name = name
        self.offsets = tuple(int(k) for k in offsets)
        if len(set(self.offsets)) != len(self.offsets) or not self.offsets:
            raise ValueError(f"cpc: offsets must be distinct and non-empty, got {self.offsets}")
        self.predictors = nn.ModuleList(nn.Linear(latent_dim, latent_dim) for _ in self.offsets)

    def forward(self, batch: LatentBatch, generator: torch.Generator | None = None) -> torch.Tensor:
        """Returns the InfoNCE loss (``generator`` unused)."""
        return cpc_loss(self.predictors, self.offsets, require_vision(batch, self.name), batch.x, batch.v_steps)
