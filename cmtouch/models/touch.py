"""Touch encoder of the paper (supplement §4, SPEC §3) and its input normaliser.

Per step, concat(joints_pos, joints_vel, spatial_touch) (24 + 24 + 15 = 63
numbers) → MLP [256, 256, 256, 128] with ReLU → LSTM(128) with a skip
connection, ``out = LSTM(h) + h`` (SPEC §7) → 128 per step.

The MLP applies ReLU after every layer but the last (Sonnet's
``snt.nets.MLP`` default, which the authors most likely used): the last
layer's output feeds both the LSTM and the skip, so it stays signed.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from cmtouch.data.schema import TOUCH_INPUT_KEYS, touch_input, touch_input_dim
from cmtouch.models.init import paper_init_

PAPER_HIDDEN: tuple[int, ...] = (256, 256, 256, 128)
TOUCH_INPUT_DIM = touch_input_dim()  # 63
# A dimension whose training std is below this is constant (e.g. a fingertip
# that never touched anything): it is centred but not scaled, so it cannot blow up.
_MIN_STD = 1e-6


class Normalizer(nn.Module):
    """Per-dimension standardisation ``(x - mean) / std`` with stats from the training split.

    The stats are buffers, so they travel in the state dict (and checkpoint).

    Args:
      mean: float [D].
      std: float [D], positive.
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, mean: torch.Tensor | np.ndarray, std: torch.Tensor | np.ndarray) -> None:
        super().__init__()
        mean_t = torch.as_tensor(np.asarray(mean, dtype=np.float32))
        std_t = torch.as_tensor(np.asarray(std, dtype=np.float32))
        if mean_t.dim() != 1 or mean_t.shape != std_t.shape:
            raise ValueError(f"Normalizer: mean/std must be equal 1-D shapes, got {tuple(mean_t.shape)}, {tuple(std_t.shape)}")
        if not bool(torch.all(std_t > 0)) or not bool(torch.all(torch.isfinite(mean_t))):
            raise ValueError("Normalizer: std must be positive and mean finite")
        self.register_buffer("mean", mean_t.clone())
        self.register_buffer("std", std_t.clone())

    @property
    def dim(self) -> int:
        """Number of input dimensions."""
        return int(self.mean.shape[0])

    @classmethod
    def identity(cls, dim: int) -> Normalizer:
        """A normaliser that changes nothing (mean 0, std 1)."""
        return cls(np.zeros(dim, np.float32), np.ones(dim, np.float32))

    @classmethod
    def from_arrays(cls, arrays: Iterable[np.ndarray]) -> Normalizer:
        """Computes stats over all rows of all arrays (float64 accumulation, one pass).

        Args:
          arrays: iterable of [T_i, D] arrays (e.g. ``cmtouch.data.schema.touch_input`` of each training episode).

        Returns:
          The normaliser; dimensions with std < 1e-6 get std 1.

        Raises:
          ValueError: no rows, or the arrays disagree on D.
        """
        n = 0
        total: np.ndarray | None = None
        total_sq: np.ndarray | None = None
        shift: np.ndarray | None = None
        for a in arrays:
            a = np.asarray(a, dtype=np.float64)
            if a.ndim != 2:
                raise ValueError(f"Normalizer.from_arrays: expected [T, D] arrays, got shape {a.shape}")
            if shift is None:
                shift = a[0].copy() if len(a) else None  # shifted sums: stable variance
                if shift is None:
                    continue
                total = np.zeros_like(shift)
                total_sq = np.zeros_like(shift)
            if a.shape[1] != shift.shape[0]:
                raise ValueError(f"Normalizer.from_arrays: D changed from {shift.shape[0]} to {a.shape[1]}")
            d = a - shift
            total += d.sum(0)
            total_sq += (d * d).sum(0)
            n += a.shape[0]
        if n == 0 or shift is None or total is None or total_sq is None:
            raise ValueError("Normalizer.from_arrays: no data rows")
        mean_d = total / n
        var = np.maximum(total_sq / n - mean_d**2, 0.0)
        std = np.sqrt(var)
        std = np.where(std < _MIN_STD, 1.0, std)
        return cls((shift + mean_d).astype(np.float32), std.astype(np.float32))

    @classmethod
    def from_episodes(
        cls, episodes: Iterable[Mapping[str, np.ndarray]], keys: Sequence[str] = TOUCH_INPUT_KEYS
    ) -> Normalizer:
        """Stats of ``touch_input`` over episodes (pass the *training* split only)."""
        return cls.from_arrays(touch_input(ep, keys) for ep in episodes)

    def stats(self) -> dict[str, torch.Tensor]:
        """The stats as a plain dict of tensors (checkpoint-friendly)."""
        return {"mean": self.mean.detach().cpu().clone(), "std": self.std.detach().cpu().clone()}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalises ``x`` [..., D]."""
        if x.shape[-1] != self.dim:
            raise ValueError(f"Normalizer: expected last dim {self.dim}, got {tuple(x.shape)}")
        return (x - self.mean) / self.std


class TouchEncoder(nn.Module):
    """Touch + proprioception encoder g(t) → x, one latent per step.

    Args:
      input_dim: per-step input size (63 by default).
      hidden: MLP widths ([256, 256, 256, 128] in the paper); the last one is
        the LSTM size and the output size.
    """

    def __init__(self, input_dim: int = TOUCH_INPUT_DIM, hidden: Sequence[int] = PAPER_HIDDEN) -> None:
        super().__init__()
        if not hidden:
            raise ValueError("TouchEncoder: hidden must list at least one width")
        self.input_dim = int(input_dim)
        widths = [self.input_dim, *[int(h) for h in hidden]]
        self.mlp = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.latent_dim = widths[-1]
        self.lstm = nn.LSTM(self.latent_dim, self.latent_dim, batch_first=True)
        paper_init_(self)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """Encodes normalised touch sequences.

        Args:
          t: float [B, T, input_dim] (already normalised).

        Returns:
          float [B, T, latent_dim]; step i depends on steps 0..i only.
        """
        if t.dim() != 3 or t.shape[-1] != self.input_dim:
            raise ValueError(f"TouchEncoder: expected [B, T, {self.input_dim}], got {tuple(t.shape)}")
        h = t
        for i, layer in enumerate(self.mlp):
            h = layer(h)
            if i < len(self.mlp) - 1:
                h = F.relu(h)
        out, _ = self.lstm(h)
        return out + h
