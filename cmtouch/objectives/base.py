"""What every cross-modal objective shares: the latent batch and the module interface.

An objective sees latents only (SPEC §4): touch latents ``x`` [B, T, D] at
every step, vision latents ``v`` [B, K, D] at K sampled steps per sequence
(``v_steps`` [B, K], distinct and sorted per sequence; K = T is the paper's
setting), and for CM-GEN the raw frames at those steps. Pairs are formed
from the sampled vision steps only; any touch step may be paired with them.
Randomness (pair sampling) comes from an explicit ``torch.Generator`` so a
training step is a pure function of (parameters, batch, generator seed).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import nn

from cmtouch.objectives.common import to_device


class RunShape(Protocol):
    """What an objective's config check reads from a run's config (``PretrainConfig`` has all of it)."""

    @property
    def k(self) -> int:
        """Vision steps sampled per sequence."""

    @property
    def image_size(self) -> int:
        """Camera frame side."""

    @property
    def decoder_channels(self) -> Sequence[int]:
        """CM-GEN decoder widths."""


@dataclass(frozen=True)
class LatentBatch:
    """Latents of one training batch.

    Attributes:
      x: touch latents, float [B, T, D], one per step.
      v_steps: int64 [B, K], the time index of each vision latent (distinct per row).
      v: vision latents at ``v_steps``, float [B, K, D]; None for objectives
        that do not use vision latents (CM-GEN).
      frames: uint8 [B, K, H, W, 3] camera frames at ``v_steps``; only CM-GEN needs them.
    """

    x: torch.Tensor
    v_steps: torch.Tensor
    v: torch.Tensor | None = None
    frames: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.x.dim() != 3:
            raise ValueError(f"LatentBatch: x must be [B, T, D], got {tuple(self.x.shape)}")
        B, T, _ = self.x.shape
        if self.v_steps.dim() != 2 or self.v_steps.shape[0] != B:
            raise ValueError(f"LatentBatch: v_steps must be [B={B}, K], got {tuple(self.v_steps.shape)}")
        if self.v_steps.dtype != torch.int64:
            raise ValueError(f"LatentBatch: v_steps must be int64, got {self.v_steps.dtype}")
        if self.v_steps.device.type == "cpu":  # host steps (the trainer's): checked here, no device involved
            if self.v_steps.numel() and (int(self.v_steps.min()) < 0 or int(self.v_steps.max()) >= T):
                raise ValueError(f"LatentBatch: v_steps must lie in [0, {T}), got range "
                                 f"[{int(self.v_steps.min())}, {int(self.v_steps.max())}]")
        else:  # device steps: checked on the device, so the host never waits for them
            torch._assert_async(((self.v_steps >= 0) & (self.v_steps < T)).all(), f"LatentBatch: v_steps must lie in [0, {T})")
        K = self.v_steps.shape[1]
        if self.v is not None and tuple(self.v.shape) != (B, K, self.x.shape[2]):
            raise ValueError(f"LatentBatch: v must be [B, K, D] = {(B, K, self.x.shape[2])}, got {tuple(self.v.shape)}")
        if self.frames is not None and tuple(self.frames.shape[:2]) != (B, K):
            raise ValueError(f"LatentBatch: frames must be [B={B}, K={K}, H, W, 3], got {tuple(self.frames.shape)}")

    @property
    def B(self) -> int:
        """Number of sequences."""
        return int(self.x.shape[0])

    @property
    def T(self) -> int:
        """Steps per sequence (touch)."""
        return int(self.x.shape[1])

    @property
    def K(self) -> int:
        """Sampled vision steps per sequence."""
        return int(self.v_steps.shape[1])


def gather_steps(x: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """Picks ``x[b, steps[b, k]]``.

    Args:
      x: [B, T, D].
      steps: int64 [B, K].

    Returns:
      [B, K, D].
    """
    (steps,) = to_device([steps], x.device)
    return x.gather(1, steps.unsqueeze(-1).expand(-1, -1, x.shape[-1]))


def require_vision(batch: LatentBatch, name: str) -> torch.Tensor:
    """Returns ``batch.v`` or raises a ValueError naming the objective."""
    if batch.v is None:
        raise ValueError(f"{name}: needs vision latents (LatentBatch.v is None)")
    return batch.v


class Objective(nn.Module):
    """Base class: an ``nn.Module`` holding the objective's heads.

    Subclasses set ``name`` (canonical registry name), ``uses_vision``
    (whether the vision encoder must run) and ``uses_frames`` (whether the
    raw frames must be passed), and implement ``forward``.
    """

    name: str = ""
    uses_vision: bool = True
    uses_frames: bool = False

    @classmethod
    def config_problems(cls, config: RunShape) -> list[str]:
        """What in a run's config this objective cannot train with (one message each; none by default)."""
        return []

    def forward(self, batch: LatentBatch, generator: torch.Generator | None = None) -> torch.Tensor:  # pragma: no cover
        """Returns the scalar loss of ``batch``; ``generator`` drives any pair sampling."""
        raise NotImplementedError
