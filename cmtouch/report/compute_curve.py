"""The pretraining-compute figure: accuracy against pretraining steps, one panel per (dataset, shot).

``cmtouch.evaluate.compute_curve`` computes the curve; this draws it with the
paper's method names. Its computing half is re-exported here, so notebook 06
reads the whole curve from one module.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from cmtouch.evaluate.compute_curve import (
    CurveInputs,
    curve_results,
    reference_lines,
    summarize,
    tsne_figure,
    tsne_panels,
    write,
)
from cmtouch.report.tables import display_name

__all__ = ["CurveInputs", "curve_results", "plot", "reference_lines", "summarize", "tsne_figure", "tsne_panels", "write"]


def plot(summary: pd.DataFrame, references: pd.DataFrame, stem: str | os.PathLike[str], title: str = "") -> list[Path]:
    """One panel per (dataset, shot): accuracy vs pretraining steps per objective.

    Bands: the 95 % interval over pretraining × few-shot seeds (``summarize``); tick labels
    give each step's share of the paper's pretraining compute where the summary has it.
    """
    import matplotlib.pyplot as plt

    from cmtouch.files import save_figure

    targets = sorted(summary["target"].unique())
    shots = sorted(summary["shot"].unique())
    fig, axes = plt.subplots(len(targets), len(shots), figsize=(3.6 * len(shots), 2.9 * len(targets)), squeeze=False)
    colours = plt.get_cmap("tab10")
    methods = list(dict.fromkeys(summary["method"]))
    for i, tgt in enumerate(targets):
        for j, k in enumerate(shots):
            ax = axes[i][j]
            for c, m in enumerate(methods):
                d = summary[(summary["target"] == tgt) & (summary["shot"] == k) & (summary["method"] == m)].sort_values("pretrain_step")
                if d.empty:
                    continue
                x = d["pretrain_step"].clip(lower=0) + 1  # log axis: step 0 is drawn at 1
                ax.plot(x, d["mean"] * 100, "o-", ms=3, lw=1.2, color=colours(c % 10), label=display_name(m))
                ax.fill_between(x, (d["ci_low"] * 100).clip(0, 100), (d["ci_high"] * 100).clip(0, 100),
                                color=colours(c % 10), alpha=0.08, lw=0)
            for m, style in (("raw", "--"), ("scratch", ":")):
                r = references[(references["target"] == tgt) & (references["shot"] == k) & (references["method"] == m)]
                if not r.empty:
                    ax.axhline(float(r["accuracy"].iloc[0]) * 100, ls=style, c="k", lw=1, label=m)
            ax.set_xscale("log")
            steps = sorted(summary.loc[summary["target"] == tgt, "pretrain_step"].unique())
            ax.set_xticks([s + 1 for s in steps], [_tick(summary, tgt, s) for s in steps])
            ax.minorticks_off()
            ax.set_ylim(0, 100)
            ax.set_title(f"{tgt} · {k}-shot", fontsize=9)
            ax.set_xlabel("pretraining steps (log scale; 0 = untrained)", fontsize=8)
            ax.set_ylabel("accuracy %", fontsize=8)
            ax.tick_params(labelsize=7)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize=7, frameon=False)
    fig.suptitle(title or "Frozen-feature few-shot accuracy against pretraining compute (step 0 = frozen random init)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.87, 0.96))
    return save_figure(fig, stem)


def _tick(summary: pd.DataFrame, target: str, step: int) -> str:
    """``"600"`` and, when known, its share of the paper's compute below (``"1/4000"``)."""
    share = summary.loc[(summary["target"] == target) & (summary["pretrain_step"] == step)].get("paper_compute_share")
    if share is None or not np.isfinite(share.max()) or share.max() <= 0:
        return str(step)
    return f"{step}\n1/{1 / share.max():,.0f}"
