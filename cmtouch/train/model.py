"""The model a pretraining run trains: touch encoder, vision encoder and the objective's heads."""

from __future__ import annotations

import torch
from torch import nn

from cmtouch.models.touch import Normalizer, TouchEncoder
from cmtouch.models.vision import VisionEncoder
from cmtouch.objectives.base import LatentBatch, Objective
from cmtouch.objectives.registry import get_objective
from cmtouch.train.config import PretrainConfig


class CrossModalModel(nn.Module):
    """Normaliser + touch encoder + (vision encoder) + objective heads; ``forward`` returns the loss.

    Args:
      config: the run's config.
      normalizer: touch input normaliser (training-split stats).
    """

    def __init__(self, config: PretrainConfig, normalizer: Normalizer) -> None:
        super().__init__()
        self.normalizer = normalizer
        self.touch = TouchEncoder(normalizer.dim, config.touch_hidden)
        self.objective: Objective = get_objective(
            config.objective, config.latent_dim, config.head_hidden, config.decoder_channels, config.channels_last
        )
        # CM-GEN never looks at vision latents: no vision encoder (and no unused DDP parameters).
        self.vision = (
            VisionEncoder(config.latent_dim, config.vision_channels, config.image_size, config.channels_last)
            if self.objective.uses_vision else None
        )
        for conv in (self.vision, getattr(self.objective, "decoder", None)):
            if conv is not None:
                conv.conv_chunk = config.conv_chunk  # -1: each module's CPU_CONV_CHUNK on a CPU, one call elsewhere

    def forward(self, touch: torch.Tensor, v_steps: torch.Tensor, frames: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Loss of one batch: ``touch`` and ``frames`` on the model's device, ``v_steps`` on the host (where the
        objectives sample pairs and check indices without a device sync; ``data_parallel`` keeps DDP from moving it)."""
        x = self.touch(self.normalizer(touch))
        v = self.vision(frames) if self.vision is not None else None
        batch = LatentBatch(x=x, v_steps=v_steps, v=v, frames=frames if self.objective.uses_frames else None)
        return self.objective(batch, generator)
