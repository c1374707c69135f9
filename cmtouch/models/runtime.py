"""Process-wide torch settings shared by every training loop.

Why: backpropagating through the touch encoder's LSTM over 100–200 steps
drives gradients into denormal floats, which x86 CPUs process ~5× slower
(measured: 0.96 s → 0.20 s for one 32 × 200 encoder step on one thread).
Flushing denormals to zero changes no result beyond float noise below
1e-38 and is deterministic, so every trainer turns it on.
"""

from __future__ import annotations

import torch


def flush_denormals() -> bool:
    """Treats denormal floats as zero on this CPU (no-op where unsupported).

    Returns:
      Whether the CPU supports it (``torch.set_flush_denormal``).
    """
    return bool(torch.set_flush_denormal(True))


def configure_cpu(num_threads: int = 0) -> None:
    """What every trainer does first: flush denormals and, if asked, pin torch's threads.

    Args:
      num_threads: ``torch.set_num_threads`` value (process-wide); 0 leaves torch's setting.
    """
    if num_threads > 0:
        torch.set_num_threads(num_threads)
    flush_denormals()
