"""CM-GEN decoder (supplement §4, SPEC §4/§7): touch latent → 64×64×3 frame.

linear 128 → 2×2×256, then 5 × (conv 3×3 → 2× bilinear resize → leaky ReLU)
with [256, 128, 64, 32, 16] channels (2 → 4 → 8 → 16 → 32 → 64), then a conv
3×3 → 3 channels. The output lives in the vision encoder's input scale,
pixel/255 − 0.5, so the CM-GEN target is ``frame/255 − 0.5``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from cmtouch.models.init import paper_init_
from cmtouch.models.vision import run_in_chunks

PAPER_CHANNELS: tuple[int, ...] = (256, 128, 64, 32, 16)
_LEAK = 0.2  # leaky ReLU slope: TF's tf.nn.leaky_relu default (the paper gives none)


class Decoder(nn.Module):
    """Convolutional decoder d(x_i) ≈ o_i.

    Args:
      latent_dim: input size (128).
      channels: conv widths; the first is also the 2×2 seed's width.
      seed_size: side of the seed feature map (2); the output side is
        ``seed_size * 2**len(channels)`` (64).
      channels_last: run the convs in channels_last memory format.
    """

    #: Latents per conv-stack call on a CPU under ``conv_chunk = -1`` (``PretrainConfig.conv_chunk``'s default).
    #: ``benchmarks/conv_split.py``, CM-GEN, 2-core AMD EPYC (AVX2, fp32, one thread, idle, 2026-12-18), 80 latents
    #: a step: 272 ms in one call, ×1.14 at 40, ×1.07 at 20, ×1.08 at 16; ×1.12 at 40 with two runs side by side.
    CPU_CONV_CHUNK = 40

    def __init__(
        self,
        latent_dim: int = 128,
        channels: Sequence[int] = PAPER_CHANNELS,
        seed_size: int = 2,
        channels_last: bool = True,
    ) -> None:
        super().__init__()
        if not channels:
            raise ValueError("Decoder: channels must list at least one width")
        chans = [int(c) for c in channels]
        self.seed_size = int(seed_size)
        self.seed_channels = chans[0]
        self.image_size = self.seed_size * 2 ** len(chans)
        self.channels_last = bool(channels_last)
        self.conv_chunk = 0  # latents per conv-stack call (0: all in one call; -1: CPU_CONV_CHUNK on a CPU); results match one call to float noise
        self.fc = nn.Linear(int(latent_dim), self.seed_channels * self.seed_size**2)
        ins = [chans[0], *chans[:-1]]
        self.convs = nn.ModuleList(nn.Conv2d(a, b, 3, padding=1) for a, b in zip(ins, chans))
        self.out = nn.Conv2d(chans[-1], 3, 3, padding=1)
        paper_init_(self)
        if self.channels_last:
            self.to(memory_format=torch.channels_last)

    def _upsample(self, h: torch.Tensor) -> torch.Tensor:
        """The conv stack: seed maps [N, C, s, s] → images [N, 3, S, S]."""
        for conv in self.convs:
            h = F.interpolate(conv(h), scale_factor=2, mode="bilinear", align_corners=False)
            h = F.leaky_relu(h, _LEAK, inplace=True)  # interpolate's backward does not need its output
        return self.out(h)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Decodes latents.

        Args:
          x: float [..., latent_dim].

        Returns:
          float [..., S, S, 3] in the scale pixel/255 − 0.5 (S = 64 by default).
        """
        lead = x.shape[:-1]
        s = self.seed_size
        h = self.fc(x.reshape(-1, x.shape[-1])).reshape(-1, self.seed_channels, s, s)
        if self.channels_last:
            h = h.contiguous(memory_format=torch.channels_last)
        img = run_in_chunks(self._upsample, h, self.conv_chunk, self.CPU_CONV_CHUNK).permute(0, 2, 3, 1)  # NHWC, like the camera frames
        return img.reshape(*lead, self.image_size, self.image_size, 3)
