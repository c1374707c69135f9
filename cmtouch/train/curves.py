"""A run's loss curve: ``loss.csv`` (step, loss, seconds; full float precision) and its plot ``loss.png``."""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cmtouch.files import atomic_write_bytes


def write_loss_csv(path: str | os.PathLike[str], history: Sequence[tuple[int, float, float]]) -> None:
    """Writes ``step,loss,seconds`` rows atomically (floats with full precision)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["step", "loss", "seconds"])
    for step, loss, sec in history:
        w.writerow([int(step), repr(float(loss)), f"{float(sec):.6f}"])
    atomic_write_bytes(Path(path), buf.getvalue().encode())


def read_loss_csv(path: str | os.PathLike[str]) -> list[tuple[int, float, float]]:
    """Reads a loss curve written by ``write_loss_csv``.

    Raises:
      ValueError: the header is not step,loss,seconds.
    """
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or rows[0] != ["step", "loss", "seconds"]:
        raise ValueError(f"{path}: expected header step,loss,seconds")
    return [(int(r[0]), float(r[1]), float(r[2])) for r in rows[1:]]


def plot_loss_curve(csv_path: str | os.PathLike[str], png_path: str | os.PathLike[str] | None = None, smooth: int = 0) -> Path:
    """Plots a loss CSV to PNG (atomic write).

    Args:
      csv_path: ``loss.csv`` from a run.
      png_path: output (default: next to the CSV as ``loss.png``).
      smooth: moving-average window in steps (0: auto, about 1% of the run).

    Returns:
      The PNG path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    rows = read_loss_csv(csv_path)
    png = Path(png_path) if png_path is not None else Path(csv_path).with_name("loss.png")
    steps = np.array([r[0] for r in rows], dtype=np.float64)
    loss = np.array([r[1] for r in rows], dtype=np.float64)
    fig = Figure(figsize=(6, 3.5), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(steps, loss, lw=0.6, alpha=0.4, label="loss")
    w = smooth or max(1, len(loss) // 100)
    if w > 1 and len(loss) >= w:
        ax.plot(steps[w - 1 :], np.convolve(loss, np.ones(w) / w, mode="valid"), lw=1.5, label=f"mean of {w}")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(Path(csv_path).parent.name)
    ax.legend(loc="upper right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(png, buf.getvalue())
    return png
