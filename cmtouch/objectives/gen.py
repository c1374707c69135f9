"""CM-GEN: decode the camera frame o_i from the touch latent x_i.

Loss ‖d(x_i) − o_i‖² over the sampled steps, with o_i scaled like the vision
encoder's input (pixel/255 − 0.5). We average the squared error over pixels
and steps instead of summing (the paper writes the squared norm): a constant
factor that Adam's update is invariant to. The vision encoder is unused.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from cmtouch.models.decoder import PAPER_CHANNELS, Decoder
from cmtouch.objectives.base import LatentBatch, Objective, RunShape, gather_steps


def frame_target(frames: torch.Tensor) -> torch.Tensor:
    """uint8 frames → float targets in the decoder's scale (pixel/255 − 0.5)."""
    return frames.float() / 255.0 - 0.5


def gen_loss(decoder: nn.Module, x: torch.Tensor, v_steps: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """Mean squared reconstruction error of the frames at ``v_steps``.

    Args:
      decoder: [..., D] → [..., H, W, 3].
      x: touch latents [B, T, D].
      v_steps: int64 [B, K].
      frames: uint8 [B, K, H, W, 3], the frames at ``v_steps``.

    Returns:
      Scalar loss.
    """
    recon = decoder(gather_steps(x, v_steps))
    target = frame_target(frames.to(recon.device))
    if recon.shape != target.shape:
        raise ValueError(f"gen: decoder output {tuple(recon.shape)} != frames {tuple(target.shape)}")
    return torch.mean((recon - target) ** 2)


class GEN(Objective):
    """Cross-modal generation objective.

    Args:
      latent_dim: size of x (128).
      channels: decoder conv widths ([256, 128, 64, 32, 16]).
      channels_last: decoder memory format.
    """

    name = "gen"
    uses_vision = False
    uses_frames = True

    @classmethod
    def config_problems(cls, config: RunShape) -> list[str]:
        """The decoder doubles a 2×2 seed once per conv: its frames must be the data's size."""
        side = 2 * 2 ** len(config.decoder_channels)
        return [] if config.image_size == side else [f"the gen decoder makes {side}-pixel frames, image_size is {config.image_size}"]

    def __init__(self, latent_dim: int = 128, channels: Sequence[int] = PAPER_CHANNELS, channels_last: bool = True) -> None:
        super().__init__()
        self.decoder = Decoder(latent_dim, channels, channels_last=channels_last)

    def forward(self, batch: LatentBatch, generator: torch.Generator | None = None) -> torch.Tensor:
        """Returns the reconstruction loss (``generator`` unused)."""
        if batch.frames is None:
            raise ValueError("gen: needs the frames at the sampled steps (LatentBatch.frames is None)")
        return gen_loss(self.decoder, batch.x, batch.v_steps, batch.frames)
