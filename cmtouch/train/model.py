"""The model a pretraining run trains: touch encoder, vision encoder and the objective's heads."""

from __future__ import annotations

import torch
from torch import nn

from cmtouch.models.touch import Normalizer, TouchEncoder
from cmtouch.models.vision import VisionEncoder
from cmtouch.objectives.base import LatentBatch, Objective
from cmtouch.objectives.registry import get_objective
from cmtouch.train.config import PretrainConfig

#: Frames (vision encoder) and latents (CM-GEN's decoder) per conv-stack call on a CPU: smaller calls keep a
#: block's activations in cache. ``benchmarks/conv_split.py`` on the 2-core AMD EPYC (AVX2, fp32, one thread,
#: idle, 2026-12-18), 8 × 50 with K = 10 (80 frames): CMC 260 ms a step in one call, ×1.09 at 40, ×1.16 at 20,
#: ×1.19 at 16; CM-GEN 272 ms, ×1.14 at 40, ×1.07 at 20, ×1.08 at 16 (losses equal to 2e-4 over 15 steps).
CPU_CONV_CHUNKS = {"vision": 20, "decoder": 40}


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

    def set_conv_chunks(self, conv_chunk: int, device: torch.device) -> None:
        """Sets the conv-stack call size (``PretrainConfig.conv_chunk``; -1: :data:`CPU_CONV_CHUNKS` on a CPU, one call elsewhere)."""
        for part, module in (("vision", self.vision), ("decoder", getattr(self.objective, "decoder", None))):
            if module is not None:
                auto = CPU_CONV_CHUNKS[part] if device.type == "cpu" else 0
                module.conv_chunk = auto if conv_chunk < 0 else int(conv_chunk)

    def forward(self, touch: torch.Tensor, v_steps: torch.Tensor, frames: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Loss of one batch: ``touch`` and ``frames`` on the model's device, ``v_steps`` on the host (where the
        objectives sample pairs and check indices without a device sync; ``data_parallel`` keeps DDP from moving it)."""
        x = self.touch(self.normalizer(touch))
        v = self.vision(frames) if self.vision is not None else None
        batch = LatentBatch(x=x, v_steps=v_steps, v=v, frames=frames if self.objective.uses_frames else None)
        return self.objective(batch, generator)
