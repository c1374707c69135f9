"""Draws docs/informativeness_props48.png from the informativeness CLI's CSVs.

Usage (after the runs named in docs/informativeness.md):
``python docs/informativeness_figure.py runs/informativeness``
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import pandas as pd  # noqa: E402

from cmtouch.evaluate.informativeness import PlotOptions, plot_curves  # noqa: E402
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
    curves = []
    for name, label, style in CURVES:
        path = Path(runs) / name
        if not path.exists():
            print(f"skipping {path} (not measured here)")
            continue
        curves.append((label, pd.read_csv(path), style))
    fig = plot_curves(curves, 1 / 48, PlotOptions(
        chance_label="chance (48 classes)", chance_style={"color": "grey", "ls": ":", "lw": 1}, percent=True,
        reference=("paper (props few-shot)", PAPER), goal=(0.80, 1.0),
        title="48 props: touch-only classifier by episodes per class", figsize=(5.0, 3.4),
        marker_size=4, legend={"fontsize": 7, "loc": "upper left"}))
    fig.tight_layout()
    save_figure(fig, Path(__file__).with_name("informativeness_props48"))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/informativeness")
