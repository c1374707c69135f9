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

    Lines: the mean over pretraining × few-shot seeds. Error bars at the last step only: the 95 % interval
    over those seeds crossed (``summarize``); with two pretraining seeds they span tens of points, and a
    band per objective at every step hid the lines under one another. The y range follows the means (bars
    may run past it, they are clipped at the panel's edge). The x label gives the last step's share of the
    paper's pretraining compute where the summary has it.
    """
    import matplotlib.pyplot as plt

    from cmtouch.files import save_figure

    targets = sorted(summary["target"].unique())
    shots = sorted(summary["shot"].unique())
    fig, axes = plt.subplots(len(targets), len(shots), figsize=(3.6 * len(shots), 2.9 * len(targets)), squeeze=False)
    colours = plt.get_cmap("tab10")
    methods = list(dict.fromkeys(summary["method"]))
    for i, tgt in enumerate(targets):
        steps = sorted(summary.loc[summary["target"] == tgt, "pretrain_step"].unique())
        for j, k in enumerate(shots):
            ax = axes[i][j]
            levels: list[float] = []
            for c, m in enumerate(methods):
                d = summary[(summary["target"] == tgt) & (summary["shot"] == k) & (summary["method"] == m)].sort_values("pretrain_step")
                if d.empty:
                    continue
                x = d["pretrain_step"].clip(lower=0) + 1  # log axis: step 0 is drawn at 1
                ax.plot(x, d["mean"] * 100, "o-", ms=3, lw=1.2, color=colours(c % 10), label=display_name(m))
                levels += list(d["mean"] * 100)
                last = d.iloc[-1]
                if np.isfinite(last["ci_low"]) and np.isfinite(last["ci_high"]):
                    xb = (last["pretrain_step"] + 1) * 1.06 ** (c + 1)  # dodged right of the last step
                    ax.errorbar(xb, last["mean"] * 100, yerr=[[(last["mean"] - last["ci_low"]) * 100],
                                                              [(last["ci_high"] - last["mean"]) * 100]],
                                fmt="none", ecolor=colours(c % 10), elinewidth=0.9, capsize=1.5)
            for m, style in (("raw", "--"), ("scratch", ":")):
                r = references[(references["target"] == tgt) & (references["shot"] == k) & (references["method"] == m)]
                if not r.empty:
                    ax.axhline(float(r["accuracy"].iloc[0]) * 100, ls=style, c="k", lw=1, label=m)
                    levels.append(float(r["accuracy"].iloc[0]) * 100)
            ax.set_xscale("log")
            ticks = _spaced(steps)
            ax.set_xticks([s + 1 for s in ticks], [str(s) for s in ticks])
            ax.minorticks_off()
            if levels:
                ax.set_ylim(max(0.0, min(levels) - 10), min(100.0, max(levels) + 10))
            ax.set_title(f"{tgt} · {k}-shot", fontsize=9)
            ax.set_xlabel(_x_label(summary, tgt, steps[-1]) if steps else "pretraining steps", fontsize=8)
            ax.set_ylabel("accuracy %", fontsize=8)
            ax.tick_params(labelsize=7)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize=7, frameon=False)
    fig.suptitle(title or "Frozen-feature few-shot accuracy against pretraining compute (step 0 = frozen random init)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.87, 0.96))
    return save_figure(fig, stem)


def _spaced(steps: list[int], min_decades: float = 0.2) -> list[int]:
    """The steps to label on a log axis (step 0 at 1): the first, the last, and those in between at least
    ``min_decades`` from their labelled neighbours, so that 400 / 500 / 600 do not print over each other."""
    if len(steps) <= 2:
        return list(steps)
    pos = {s: np.log10(s + 1) for s in steps}
    out = [steps[0]]
    for s in steps[1:-1]:
        if pos[s] - pos[out[-1]] >= min_decades and pos[steps[-1]] - pos[s] >= min_decades:
            out.append(s)
    return [*out, steps[-1]]


def _x_label(summary: pd.DataFrame, target: str, step: int) -> str:
    """The x label; with the last step's share of the paper's compute when known (``1/4,000``)."""
    base = "pretraining steps (log scale; 0 = untrained)"
    share = _share(summary, target, step)
    return base if share is None else f"{base}\n{step} steps = {share} of the paper's compute"


def _share(summary: pd.DataFrame, target: str, step: int) -> str | None:
    """``"1/4,000"``: ``step``'s share of the paper's pretraining compute, or None when the summary lacks it."""
    share = summary.loc[(summary["target"] == target) & (summary["pretrain_step"] == step)].get("paper_compute_share")
    if share is None or not np.isfinite(share.max()) or share.max() <= 0:
        return None
    return f"1/{1 / share.max():,.0f}"
