"""Figures: pose radar plots, few-shot accuracy curves, pose confusion matrices.

* ``pose_radar``: one polar panel per shot count (paper: 1, 10, 50, 100), the
  ten YCB objects as axes, one polygon per method (pose accuracy, mean over
  seeds). Larger area is better.
* ``accuracy_curves``: accuracy vs shots (log axis) per method with a ±1 std
  band over seeds, one panel per (experiment, source → target).
* ``pose_confusion``: per object, the confusion matrix (rows true pose,
  columns predicted, row-normalised) of one method at one shot count.

Every figure is written as PNG and PDF, atomically. Matplotlib runs on the
Agg backend (no display needed).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from cmtouch.evaluate.stats import with_run_ids  # noqa: E402
from cmtouch.files import atomic_write_text, save_figure  # noqa: E402
from cmtouch.report.paper_numbers import YCB_OBJECT_COLUMNS  # noqa: E402
from cmtouch.report.tables import display_name, is_variant, order_methods  # noqa: E402

RADAR_SHOTS: tuple[int, ...] = (1, 10, 50, 100)


def _colors(methods: Sequence[str]) -> dict[str, tuple]:
    cmap = plt.get_cmap("tab10" if len(methods) <= 10 else "tab20")
    return {m: cmap(i % cmap.N) for i, m in enumerate(methods)}


def pose_radar(
    results: pd.DataFrame,
    stem: str | os.PathLike[str],
    shots: Sequence[int] = RADAR_SHOTS,
    methods: Sequence[str] | None = None,
) -> list[Path]:
    """Radar plots of per-object pose accuracy, one panel per shot count.

    Args:
      results: tidy results with experiment "pose".
      stem: output path without extension.
      shots: one panel each (missing shots are drawn as empty panels, titled why).
      methods: polygons (default: every pose method, paper order first).

    Returns:
      PNG and PDF paths.

    Raises:
      ValueError: no pose results.
    """
    pose_all = results[results["experiment"] == "pose"]
    pose = pose_all.dropna(subset=["accuracy"])
    if pose.empty:
        raise ValueError("pose_radar: no pose results")
    methods = list(methods) if methods is not None else order_methods(pose["method"].unique().tolist())
    objects = [o for o in YCB_OBJECT_COLUMNS if o in set(pose["object"])]
    if len(objects) < 3:
        raise ValueError(f"pose_radar needs >= 3 objects for a polygon, got {objects}")
    angles = np.linspace(0, 2 * np.pi, len(objects), endpoint=False)
    closed = np.concatenate([angles, angles[:1]])
    colors = _colors(methods)
    fig, axes = plt.subplots(1, len(shots), subplot_kw={"projection": "polar"}, figsize=(5.2 * len(shots), 5.0))
    axes = np.atleast_1d(axes)
    means = pose.groupby(["method", "shot", "object"])["accuracy"].mean()
    top = max(0.05, float(means.max()))
    for ax, k in zip(axes, shots):
        drawn = False
        for m in methods:
            vals = [means.get((m, k, o), np.nan) for o in objects]
            if np.all(np.isnan(vals)):
                continue
            v = np.nan_to_num(np.asarray(vals, dtype=float), nan=0.0)
            v = np.concatenate([v, v[:1]])
            ax.plot(closed, v, color=colors[m], lw=1.5, label=display_name(m))
            ax.fill(closed, v, color=colors[m], alpha=0.08)
            drawn = True
        ax.set_xticks(angles)
        ax.set_xticklabels([o.replace("_", " ") for o in objects], fontsize=7)
        ax.set_ylim(0, top * 1.05)
        ax.tick_params(axis="y", labelsize=6)
        ax.set_rlabel_position(180.0 / len(objects))  # between the first two object axes
        if drawn:
            ax.set_title(f"{k}-shot", fontsize=10, pad=14)
        else:
            notes = [n for n in pose_all.loc[pose_all["shot"] == k, "note"] if isinstance(n, str) and n]
            why = notes[0] if notes else "n/a: not run"
            ax.set_title(f"{k}-shot\n{why}", fontsize=8, pad=14)
    handles, labels = axes[0].get_legend_handles_labels()
    for ax in axes[1:]:
        if not handles:
            handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 9) or 1, fontsize=8, frameon=False)
    fig.suptitle("Pose estimation accuracy of YCB objects (larger area is better)")
    fig.subplots_adjust(bottom=0.18, wspace=0.55)
    return save_figure(fig, stem)


def accuracy_curves(
    results: pd.DataFrame,
    stem: str | os.PathLike[str],
    experiment: str,
    methods: Sequence[str] | None = None,
) -> list[Path]:
    """Accuracy vs shots with ±1 std bands over seeds, one panel per source → target.

    For pose, accuracy is first averaged over objects per (method, shot, seed).

    Args:
      results: tidy results.
      stem: output path without extension.
      experiment: which experiment.
      methods: curves (default: all of the experiment).

    Returns:
      PNG and PDF paths.

    Raises:
      ValueError: no results for the experiment.
    """
    df = with_run_ids(results)  # runs = pretraining seed × few-shot seed
    df = df[df["experiment"] == experiment].dropna(subset=["accuracy"])
    if df.empty:
        raise ValueError(f"accuracy_curves: no results for experiment {experiment!r}")
    if experiment == "pose":
        df = df.groupby(["source", "target", "method", "shot", "seed"], as_index=False)["accuracy"].mean()
    methods = list(methods) if methods is not None else order_methods(df["method"].unique().tolist())
    colors = _colors(methods)
    pairs = list(dict.fromkeys(zip(df["source"], df["target"])))
    fig, axes = plt.subplots(1, len(pairs), figsize=(5.0 * len(pairs), 3.8), squeeze=False)
    for ax, (src, tgt) in zip(axes[0], pairs):
        d = df[(df["source"] == src) & (df["target"] == tgt)]
        stats = d.groupby(["method", "shot"])["accuracy"].agg(["mean", "std"]).reset_index()
        for m in methods:
            s = stats[stats["method"] == m].sort_values("shot")
            if s.empty:
                continue
            x, y, e = s["shot"].to_numpy(), s["mean"].to_numpy() * 100, np.nan_to_num(s["std"].to_numpy()) * 100
            ax.plot(x, y, marker="o", ms=3, color=colors[m], label=display_name(m))
            ax.fill_between(x, y - e, y + e, color=colors[m], alpha=0.15, lw=0)
        ax.set_xscale("log")
        shots = sorted(d["shot"].unique())
        ax.set_xticks(shots)
        ax.set_xticklabels([str(s) for s in shots])
        ax.set_xlabel("shots per class")
        ax.set_ylabel("accuracy (%)")
        ax.set_title(f"{src} → {tgt}", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Few-shot accuracy: {experiment} (mean ± std over runs)")
    with warnings.catch_warnings():  # many methods: the legend can crowd one panel; the layout is still fine
        warnings.filterwarnings("ignore", message="Tight layout not applied")
        fig.tight_layout()
    return save_figure(fig, stem)


def pose_confusion(
    confusions: Mapping[tuple[str, str, int], np.ndarray],
    stem: str | os.PathLike[str],
    method: str,
    shot: int,
) -> list[Path]:
    """Row-normalised pose confusion matrices of one method at one shot, one panel per object.

    Args:
      confusions: (method, object, shot) → counts [c, c] (see ``experiments.run_pose``).
      stem: output path without extension.
      method: which method.
      shot: which shot count.

    Returns:
      PNG and PDF paths.

    Raises:
      ValueError: no matrix for (method, shot).
    """
    objs = [o for o in YCB_OBJECT_COLUMNS if (method, o, shot) in confusions]
    objs += sorted(o for (m, o, k) in confusions if m == method and k == shot and o not in objs)
    if not objs:
        have = sorted({(m, k) for m, _, k in confusions})
        raise ValueError(f"pose_confusion: no matrices for method {method!r} at {shot} shots (have {have})")
    ncol = min(5, len(objs))
    nrow = math.ceil(len(objs) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(2.8 * ncol, 2.9 * nrow), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, o in zip(axes.ravel(), objs):
        cm = np.asarray(confusions[(method, o, shot)], dtype=float)
        rows = cm.sum(axis=1, keepdims=True)
        norm = np.divide(cm, rows, out=np.zeros_like(cm), where=rows > 0)
        ax.axis("on")
        ax.imshow(norm, cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
        acc = np.trace(cm) / max(cm.sum(), 1)
        ax.set_title(f"{o.replace('_', ' ')} ({acc * 100:.0f}%)", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"Pose confusion, {display_name(method)}, {shot}-shot (rows: true pose id = rotation·5 + tilt)", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, stem)


def write_all(
    results: pd.DataFrame,
    out_dir: str | os.PathLike[str],
    confusions: Mapping[tuple[str, str, int], np.ndarray] | None = None,
    confusion_shot: int = 10,
) -> list[Path]:
    """Every figure the results allow: curves per experiment, pose radar, confusions.

    Returns:
      Paths written (PNG and PDF of each figure, plus an index.md).
    """
    out = Path(out_dir)
    paths: list[Path] = []
    for exp in ("within", "unseen", "cross", "pose"):
        if (results["experiment"] == exp).any() and results.loc[results["experiment"] == exp, "accuracy"].notna().any():
            # The headline rows; feature and input-rule variants are in their tables.
            headline = [m for m in results.loc[results["experiment"] == exp, "method"].unique() if not is_variant(m)]
            paths += accuracy_curves(results, out / f"curves_{exp}", exp, order_methods(headline))
    if (results["experiment"] == "pose").any() and results.loc[results["experiment"] == "pose", "accuracy"].notna().any():
        paths += pose_radar(results, out / "pose_radar")
    if confusions:
        for m in sorted({m for m, _, k in confusions if k == confusion_shot}):
            paths += pose_confusion(confusions, out / f"pose_confusion_{m}_{confusion_shot}shot", m, confusion_shot)
    index = "\n".join(f"- {p.name}" for p in paths if p.suffix == ".png")
    paths.append(atomic_write_text(out / "figures_index.md", index + "\n"))
    return paths
