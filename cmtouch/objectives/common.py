"""Pieces several objectives share: pair sets, the MLP head, the n-pairs loss, moving indices to the device.

Index tensors (sampled steps, pairs) are built where ``v_steps`` lives: on
the host in the trainer, where building them costs the device nothing. They
reach the device in one copy a step (``to_device``: one packed int64 tensor,
from pinned memory with ``non_blocking=True`` on CUDA), so the step never
waits on a blocking host → device transfer and never reads a device value
back on the host.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from cmtouch.models.heads import mlp


@dataclass(frozen=True)
class PairSet:
    """Vision/touch pairs, all int64 [P] (float ``label`` for L3, class ids for CMDC).

    Attributes:
      v_index: flat index into the B·K vision latents (b·K + k).
      x_seq: sequence of the touch latent.
      x_step: time step of the touch latent.
      label: target per pair.
    """

    v_index: torch.Tensor
    x_seq: torch.Tensor
    x_step: torch.Tensor
    label: torch.Tensor

    def to(self, device: torch.device) -> PairSet:
        """The same pairs on ``device``, in one copy (labels keep their dtype)."""
        v_index, x_seq, x_step, label = to_device([self.v_index, self.x_seq, self.x_step, self.label.long()], device)
        return PairSet(v_index, x_seq, x_step, label.to(self.label.dtype))


def to_device(tensors: Sequence[torch.Tensor], device: torch.device) -> list[torch.Tensor]:
    """Moves int64 index tensors to ``device`` in one copy.

    Why one copy: each host → device copy from pageable memory blocks the
    host until the device has caught up; one packed copy from pinned memory
    with ``non_blocking=True`` does not, and costs one transfer a step.

    Args:
      tensors: int64 tensors on one device (any shapes).
      device: where they are needed.

    Returns:
      The tensors on ``device``, same shapes (the inputs themselves where already there).
    """
    if all(t.device == device for t in tensors):
        return list(tensors)
    flat = torch.cat([t.reshape(-1) for t in tensors])
    if flat.device.type == "cpu" and device.type == "cuda":
        flat = flat.pin_memory()
    flat = flat.to(device, non_blocking=True)
    return [part.view(t.shape) for part, t in zip(flat.split([t.numel() for t in tensors]), tensors)]


def mlp_head(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """The paper's 2-layer MLP (ReLU) + linear output (:func:`cmtouch.models.heads.mlp`; the registry inits it)."""
    return mlp(in_dim, (hidden, hidden), out_dim)


def symmetric_npairs(a: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Symmetric n-pairs loss over the last-but-one axis.

    Args:
      a: [..., N, D] anchors (touch).
      p: [..., N, D] positives (vision), ``p[..., m]`` pairs with ``a[..., m]``.

    Returns:
      Scalar: mean over groups and anchors of ½(CE(a→p) + CE(p→a)).
    """
    logits = a @ p.transpose(-1, -2)  # [..., N, N]
    n = logits.shape[-1]
    target = torch.arange(n, device=logits.device).expand(logits.shape[:-1]).reshape(-1)
    ab = F.cross_entropy(logits.reshape(-1, n), target)
    ba = F.cross_entropy(logits.transpose(-1, -2).reshape(-1, n), target)
    return 0.5 * (ab + ba)
