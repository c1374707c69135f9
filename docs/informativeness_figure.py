"""Draws docs/informativeness_props48.png from the informativeness CLI's CSVs.

Usage (after the runs named in docs/informativeness.md):
``python docs/informativeness_figure.py runs/informativeness``
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from cmtouch.files import save_figure  # noqa: E402

#: (CSV under the runs folder, label, style) — every curve is a 48 × 110 run.
CURVES = (
    ("props48/informativeness_props_raw.csv", "first default (σ, ±8/±4 mm), raw", "s:"),
    ("props48_std0.25/informativeness_props_raw.csv", "0.25 σ, ±8/±4 mm, raw", "^--"),
    ("exp/C_s01_j2/informativeness_props_raw.csv", "default (0.1 σ, ±2/±1 mm), raw", "o-"),
    ("exp/C_s01_j2/informativeness_props_encoder.csv", "default, touch encoder + MLP (3 000 steps)", "D-"),
)
PAPER = {1: 0.181, 100: 0.886}  # the paper's props few-shot table (its pretrained features)


def main(runs: str) -> None:
    fig, ax = plt.subplots(figsize=(5.0, 3.4))
    for name, label, style in CURVES:
        path = Path(runs) / name
        if not path.exists():
            print(f"skipping {path} (not measured here)")
            continue
        mean = pd.read_csv(path).groupby("shots")["accuracy"].mean()
        ax.plot(mean.index, 100 * mean.values, style, label=label, ms=4)
    ax.plot(list(PAPER), [100 * v for v in PAPER.values()], "k*", ms=9, label="paper (props few-shot)")
    ax.axhline(100 / 48, color="grey", ls=":", lw=1, label="chance (48 classes)")
    ax.axhspan(80, 100, color="tab:green", alpha=0.07)
    ax.set_xscale("log")
    ax.set_xlabel("training episodes per class")
    ax.set_ylabel("test accuracy (%)")
    ax.set_ylim(0, 100)
    ax.set_title("48 props: touch-only classifier by episodes per class", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    save_figure(fig, Path(__file__).with_name("informativeness_props48"))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/informativeness")
