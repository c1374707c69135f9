"""Vision encoder of the paper (supplement §4, SPEC §3).

64×64×3 frames → 4 residual blocks with [8, 16, 32, 64] channels → flatten →
linear to 128. Each frame is encoded on its own (no memory).

Residual connection and the channel change: the paper says each block has
"3 conv2D layers with 3×3 filters and 1×1 stride" with a residual
connection, but not how the skip crosses the change of width (3→8, 8→16,
…). We let the *first* conv change the width and the residual span the next
two (the IMPALA-style layout, no extra parameters)::

    h = relu(conv1(x))                 # C_in → C_out
    y = relu(h + conv3(relu(conv2(h))))  # C_out → C_out, identity skip
    out = maxpool3x3_stride2(y)        # "SAME"-like padding 1: 64→32→16→8→4

After four blocks a frame is 64×4×4 = 1024 numbers, linearly mapped to 128.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from cmtouch.models.init import paper_init_

PAPER_CHANNELS: tuple[int, ...] = (8, 16, 32, 64)
IMAGE_SIZE = 64


def run_in_chunks(module: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, chunk: int, cpu_chunk: int = 0) -> torch.Tensor:
    """``module(x)`` computed ``chunk`` samples at a time along dim 0 (0: one call; -1: ``cpu_chunk`` when ``x``
    is on a CPU, else one call).

    Why: a smaller conv call keeps its activations in cache, which can beat one
    large call on CPU; per-sample modules (no batch statistics) give the same result.
    """
    if chunk < 0:
        chunk = cpu_chunk if x.device.type == "cpu" else 0
    if chunk <= 0 or x.shape[0] <= chunk:
        return module(x)
    return torch.cat([module(part) for part in x.split(chunk)])


class ResidualBlock(nn.Module):
    """Three 3×3 convs (the first changes width, the other two carry a skip) then max-pool.

    Args:
      in_channels: channels of the block's input.
      out_channels: channels of every conv in the block.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, padding=1)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        self.conv3 = nn.Conv2d(out_channels, out_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Encodes ``x`` [N, C_in, H, W] → [N, C_out, ceil(H/2), ceil(W/2)]."""
        # In-place ReLUs are safe here (conv/add backward never needs their outputs) and spare
        # one activation-sized allocation + copy each: these layers are memory-bound on CPU.
        h = F.relu(self.conv1(x), inplace=True)
        h = F.relu(h + self.conv3(F.relu(self.conv2(h), inplace=True)), inplace=True)
        return F.max_pool2d(h, kernel_size=3, stride=2, padding=1)


class VisionEncoder(nn.Module):
    """Per-frame convolutional encoder f(o_i) → v_i.

    Args:
      latent_dim: output size (128 in the paper).
      channels: widths of the residual blocks ([8, 16, 32, 64] in the paper).
      image_size: frame height = width (64).
      channels_last: run the convolutions in ``torch.channels_last`` memory
        format. The input arrives as NHWC uint8, so channels_last avoids a
        transpose copy and is usually faster on CPU (oneDNN) and GPU.
    """

    #: Frames per conv call on a CPU under ``conv_chunk = -1`` (``PretrainConfig.conv_chunk``'s default): smaller
    #: calls keep a residual block's activations in cache. ``benchmarks/conv_split.py``, CMC, 2-core AMD EPYC (AVX2,
    #: fp32, one thread, idle, 2026-12-18), 8 × 50 with K = 10 (80 frames): 260 ms a step in one call, ×1.09 at
    #: 40, ×1.16 at 20, ×1.19 at 16 (losses equal to 2e-4 over 15 steps); ×1.08 at 20 with two runs side by side.
    CPU_CONV_CHUNK = 20

    def __init__(
        self,
        latent_dim: int = 128,
        channels: Sequence[int] = PAPER_CHANNELS,
        image_size: int = IMAGE_SIZE,
        channels_last: bool = True,
    ) -> None:
        super().__init__()
        if not channels:
            raise ValueError("VisionEncoder: channels must list at least one block width")
        self.image_size = int(image_size)
        self.channels_last = bool(channels_last)
        self.conv_chunk = 0  # frames per conv call (0: all in one call; -1: CPU_CONV_CHUNK on a CPU); results match one call to float noise
        widths = [3, *[int(c) for c in channels]]
        self.blocks = nn.Sequential(*[ResidualBlock(a, b) for a, b in zip(widths[:-1], widths[1:])])
        side = self.image_size
        for _ in channels:
            side = (side + 1) // 2  # max-pool 3×3 stride 2 padding 1
        self.out = nn.Linear(widths[-1] * side * side, int(latent_dim))
        paper_init_(self)
        if self.channels_last:
            self.to(memory_format=torch.channels_last)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Encodes frames.

        Args:
          frames: uint8 [..., H, W, 3] (any leading dims, e.g. [N] or [B, T]);
            float input is taken as already scaled to [0, 1].

        Returns:
          float32 [..., latent_dim].
        """
        s = self.image_size
        if frames.dim() < 4 or tuple(frames.shape[-3:]) != (s, s, 3):
            raise ValueError(f"VisionEncoder: expected frames [..., {s}, {s}, 3], got {tuple(frames.shape)}")
        lead = frames.shape[:-3]
        x = frames.reshape(-1, s, s, 3)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        # Centre to [-0.5, 0.5]; NHWC → logical NCHW (a view with channels_last strides).
        x = (x - 0.5).permute(0, 3, 1, 2)
        x = x.contiguous(memory_format=torch.channels_last if self.channels_last else torch.contiguous_format)
        h = run_in_chunks(self.blocks, x, self.conv_chunk, self.CPU_CONV_CHUNK)
        # flatten in (C, H, W) order whatever the memory format, so weights are layout-independent
        h = h.contiguous().flatten(1)
        return self.out(h).reshape(*lead, -1)
