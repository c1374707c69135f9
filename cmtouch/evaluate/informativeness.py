"""Data informativeness: how much a collection's touch says about the object.

:func:`informativeness_curve` is the test accuracy of a supervised touch-only
classifier by training episodes per class: the paper's touch encoder
(MLP [256, 256, 256, 128] → LSTM 128 with skip) + MLP [256, 256, c], trained
from scratch on the labels (``classifier="encoder"``), or the cheap
raw-feature proxy (mean, max and last step of the 63 inputs + the same MLP,
``classifier="raw"``) used for quick sweeps. Its input is a dict of
``inputs`` [N, T, 63], ``labels`` and ``index`` (the episode's index within
its class): :func:`cmtouch.collect.exploration.generate_episodes` makes
one from episodes generated in-process, :func:`informativeness_inputs` from
stored episodes (a collected dataset). :func:`plot_curves` draws it (notebook
01, the command line below, ``docs/informativeness_figure.py``).

    python -m cmtouch.evaluate.informativeness --per-class 40 --test 10 --shots 1,10,30 --classifier raw --out OUT
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from cmtouch.data.schema import OBJECT_ID, TOUCH_INPUT_KEYS, touch_input
from cmtouch.evaluate.features import raw_features
from cmtouch.files import atomic_write_text

if TYPE_CHECKING:
    import argparse

    from matplotlib.figure import Figure

    from cmtouch.evaluate.fewshot import FewShotConfig, FrozenTask

# ---------------------------------------------------------------------------
# Classifier inputs
# ---------------------------------------------------------------------------


def informativeness_inputs(episodes: Iterable[Mapping[str, Any]], keys: Sequence[str] = TOUCH_INPUT_KEYS) -> dict[str, np.ndarray]:
    """The classifier's input from stored episodes (e.g. a collection's shards, read in order).

    Args:
      episodes: equally long episodes with ``keys`` and ``object_id``.
      keys: the per-step arrays concatenated into the input, in order (default: the touch encoder's).

    Returns:
      ``inputs`` float32 [N, T, D] (63 with the default keys), ``labels``
      int64 [N] (object ids), ``index`` int64 [N]: each episode's index within
      its class in reading order (the collector writes a class's episodes in
      episode order, so its test split, the first ``test_per_class``, comes first).
    """
    eps = list(episodes)
    if not eps:
        raise ValueError("informativeness_inputs: no episodes")
    labels = np.array([int(e[OBJECT_ID]) for e in eps], dtype=np.int64)
    index = np.zeros(len(eps), np.int64)
    for c in np.unique(labels):
        index[labels == c] = np.arange(np.count_nonzero(labels == c))
    return {"inputs": np.stack([touch_input(e, keys) for e in eps]), "labels": labels, "index": index}


def usable_shots(labels: np.ndarray, shots: Sequence[int], n_test: int) -> list[int]:
    """The ``shots`` every class has enough episodes for (``n_test`` test + the shots), in order."""
    smallest = int(np.bincount(np.unique(np.asarray(labels), return_inverse=True)[1]).min()) if len(labels) else 0
    return [int(k) for k in shots if smallest >= n_test + k]


def raw_classifier_features(inputs: np.ndarray) -> np.ndarray:
    """The evaluation's raw baseline (mean and max over time) plus the last step.

    Args:
      inputs: [N, T, D].

    Returns:
      float32 [N, 3 D]: mean, max, last.
    """
    x = np.asarray(inputs, np.float32)
    return np.concatenate([raw_features(x, "mean+max"), raw_features(x, "last")], axis=1)


# ---------------------------------------------------------------------------
# The curve
# ---------------------------------------------------------------------------

def split_train_test(labels: np.ndarray, index: np.ndarray, n_test: int) -> tuple[np.ndarray, np.ndarray]:
    """Test = the first ``n_test`` episode indices of every class; train = the rest."""
    test = index < n_test
    return np.flatnonzero(~test), np.flatnonzero(test)


@dataclass(frozen=True)
class ClassifierRecipe:
    """The classifier of :func:`informativeness_curve` and how it is trained.

    Attributes:
      classifier: ``"encoder"`` (touch encoder + MLP from scratch) or ``"raw"`` (raw-feature MLP).
      encoder_steps: optimisation steps of the encoder classifier.
      lr: Adam learning rate.
      time_stride: keep every ``time_stride``-th step (encoder only; 1 = all).
      raw_steps: optimisation steps of the raw-feature MLP.
    """

    classifier: str = "encoder"
    encoder_steps: int = 600
    lr: float = 1e-3
    time_stride: int = 1
    raw_steps: int = 2000

    def __post_init__(self) -> None:
        if self.classifier not in ("encoder", "raw"):
            raise ValueError(f"unknown classifier {self.classifier!r}; valid: encoder, raw")


def informativeness_curve(
    data: Mapping[str, np.ndarray],
    shots: Sequence[int] = (1, 10, 100),
    n_test: int = 10,
    seeds: Sequence[int] = (0,),
    recipe: ClassifierRecipe = ClassifierRecipe(),
    workers: int = 1,
) -> pd.DataFrame:
    """Test accuracy of a supervised touch-only classifier by episodes per class.

    Args:
      data: ``inputs``, ``labels``, ``index`` (module doc).
      shots: training episodes per class (the first k train episodes of each class).
      n_test: test episodes per class (indices 0..n_test-1, never trained on).
      seeds: classifier seeds (init and minibatch order).
      recipe: the classifier and its training.
      workers: processes for the (shots, seed) fits, one torch thread each, at most one per core;
        the accuracies equal one process's (each fit is seeded by its own task).

    Returns:
      Rows of (shots, seed, accuracy, n_train, n_test, n_classes, chance, classifier).
    """
    from cmtouch.evaluate.fewshot import FewShotConfig, FrozenTask

    classifier, lr = recipe.classifier, recipe.lr
    labels, index = np.asarray(data["labels"]), np.asarray(data["index"])
    classes = np.unique(labels)
    remap = {c: i for i, c in enumerate(classes)}
    y_all = np.array([remap[c] for c in labels])
    train_idx, test_idx = split_train_test(labels, index, n_test)
    x = np.asarray(data["inputs"], np.float32)[:, ::recipe.time_stride]
    if classifier == "raw":
        cfg = FewShotConfig(lr=lr, steps=recipe.raw_steps, val_fraction=0.0, batch_size=256, num_threads=1)
    else:
        cfg = FewShotConfig(lr=lr, encoder_steps=recipe.encoder_steps, encoder_batch_size=32, val_fraction=0.0,
                            num_threads=1)  # one thread: no oversubscription stalls
    rows, tasks = [], []
    for k in shots:
        tr = train_idx[index[train_idx] < n_test + k]
        per = np.bincount(y_all[tr], minlength=len(classes))
        if per.min() < k:
            raise ValueError(f"{k} shots need {n_test + k} episodes per class; the smallest class has "
                             f"{per.min() + n_test}")
        for s in seeds:
            tasks.append(FrozenTask(x[tr], y_all[tr], x[test_idx], y_all[test_idx], len(classes), s))
            rows.append({"shots": k, "seed": s, "n_train": len(tr),
                         "n_test": len(test_idx), "n_classes": len(classes), "chance": 1 / len(classes),
                         "classifier": classifier})
    for row, acc in zip(rows, _classify_all(tasks, classifier, cfg, workers), strict=True):
        row["accuracy"] = acc
    columns = ["shots", "seed", "accuracy", "n_train", "n_test", "n_classes", "chance", "classifier"]
    return pd.DataFrame(rows, columns=columns)


def _classify_all(tasks: list[FrozenTask], classifier: str, cfg: FewShotConfig, workers: int) -> list[float]:
    """``_classify`` of each task, in order, in up to ``workers`` spawned processes (one per core at most).

    Beside the collection notebook's single-threaded fits the machine's other cores would idle (the
    curve runs after the collection's workers have finished).
    """
    processes = min(workers, len(tasks), os.cpu_count() or 1)
    if processes <= 1:
        return [_classify(t, classifier, cfg) for t in tasks]
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    with ProcessPoolExecutor(max_workers=processes, mp_context=get_context("spawn")) as executor:
        return list(executor.map(_classify, tasks, [classifier] * len(tasks), [cfg] * len(tasks)))


def _classify(task: FrozenTask, classifier: str, cfg: FewShotConfig) -> float:
    """Test accuracy of the raw-feature MLP or the encoder classifier on ``task``'s touch inputs."""
    import torch

    from cmtouch.evaluate.fewshot import fewshot_encoder, fewshot_frozen
    from cmtouch.models.touch import Normalizer, TouchEncoder

    if classifier == "raw":
        raw = dataclasses.replace(task, train_x=raw_classifier_features(task.train_x),
                                  test_x=raw_classifier_features(task.test_x))
        return fewshot_frozen(raw, config=cfg).accuracy
    norm = Normalizer.from_arrays(task.train_x)
    with torch.no_grad():
        normalised = dataclasses.replace(task, train_x=norm(torch.from_numpy(task.train_x)).numpy(),
                                         test_x=norm(torch.from_numpy(task.test_x)).numpy())
    return fewshot_encoder(TouchEncoder, normalised, config=cfg).accuracy


# ---------------------------------------------------------------------------
# The figure
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class PlotOptions:
    """How :func:`plot_curves` draws its figure.

    Attributes:
      chance_label: the chance line's legend entry.
      chance_style: keyword arguments of its ``Axes.axhline`` (None: dotted black, ``{"ls": ":", "c": "k"}``).
      percent: accuracy in percent on a 0–100 axis (else 0–1, axis fitted to the data).
      reference: (label, {shots: accuracy}) drawn as black stars, e.g. the paper's numbers.
      goal: (low, high) accuracy band shaded green, e.g. the target range.
      title: axes title.
      figsize: figure size in inches.
      marker_size: the curves' marker size (None: matplotlib's).
      legend: keyword arguments of ``Axes.legend`` (e.g. ``fontsize``, ``loc``).
    """

    chance_label: str = "chance"
    chance_style: Mapping[str, Any] | None = None
    percent: bool = False
    reference: tuple[str, Mapping[int, float]] | None = None
    goal: tuple[float, float] | None = None
    title: str | None = None
    figsize: tuple[float, float] = (4.5, 3.0)
    marker_size: float | None = None
    legend: Mapping[str, Any] | None = None


def plot_curves(curves: Sequence[tuple[str, pd.DataFrame, str]], chance: float,
                options: PlotOptions = PlotOptions()) -> Figure:
    """Test accuracy by training episodes per class (log scale), one line per curve.

    Args:
      curves: (label, :func:`informativeness_curve` rows, matplotlib format
        such as ``"o-"``) per line; a shot's accuracy is the mean over its seeds.
      chance: the chance accuracy (0–1), a horizontal line.
      options: labels, styles and extras of the figure.

    Returns:
      The matplotlib figure (save it with :func:`cmtouch.files.save_figure`).
    """
    import matplotlib.pyplot as plt

    o = options
    scale = 100 if o.percent else 1
    fig, ax = plt.subplots(figsize=o.figsize)
    marker: dict[str, Any] = {"ms": o.marker_size} if o.marker_size is not None else {}
    for label, curve, style in curves:
        mean = curve.groupby("shots")["accuracy"].mean()
        ax.plot(mean.index, scale * mean.values, style, label=label, **marker)
    if o.reference is not None:
        name, points = o.reference
        ax.plot(list(points), [scale * v for v in points.values()], "k*", ms=9, label=name)
    ax.axhline(scale * chance, **(o.chance_style if o.chance_style is not None else {"ls": ":", "c": "k"}),
               label=o.chance_label)
    if o.goal is not None:
        ax.axhspan(scale * o.goal[0], scale * o.goal[1], color="tab:green", alpha=0.07)
    ax.set_xscale("log")
    ax.set_xlabel("training episodes per class")
    ax.set_ylabel("test accuracy (%)" if o.percent else "test accuracy")
    if o.percent:
        ax.set_ylim(0, 100)
    if o.title is not None:
        ax.set_title(o.title, fontsize=9)
    ax.legend(**(o.legend or {}))
    return fig


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------

def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cmtouch.evaluate.informativeness``: generate episodes, write the curve.

    Writes ``informativeness_<dataset>_<classifier>.csv`` (one row per shot and
    seed) and a ``.png``/``.pdf`` plot of accuracy by episodes per class into
    ``--out``; episodes are cached (and extended) under ``--out/cache``.
    """
    import time

    from cmtouch.collect.exploration import GenerationConfig, generate_episodes
    from cmtouch.data.objects import object_set
    from cmtouch.files import save_figure

    p = _parser()
    a = p.parse_args(argv)

    classes = list(object_set(a.dataset, "all")) if a.classes == "all" else [int(c) for c in a.classes.split(",")]
    shots = [int(s) for s in a.shots.split(",")]
    if max(shots) + a.test > a.per_class:
        p.error(f"--shots up to {max(shots)} need --per-class >= {max(shots) + a.test}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = GenerationConfig(policy=a.policy, policy_kwargs=a.policy_kwargs, env_kwargs=a.env_kwargs,
                           dataset=a.dataset, episode_steps=a.episode_steps, seed=a.seed)
    t0 = time.time()
    data = generate_episodes(cfg, classes, a.per_class, workers=a.workers, cache_dir=out / "cache")
    t1 = time.time()
    recipe = ClassifierRecipe(classifier=a.classifier, encoder_steps=a.encoder_steps, time_stride=a.time_stride)
    curve = informativeness_curve(data, shots=shots, n_test=a.test, seeds=range(a.seeds), recipe=recipe)
    t2 = time.time()
    k = data["contacts"].sum(-1)
    curve["frac_ge1"], curve["frac_ge3"] = float(np.mean(k >= 1)), float(np.mean(k >= 3))
    curve["generate_s"], curve["classify_s"] = round(t1 - t0, 1), round(t2 - t1, 1)
    curve["config"] = cfg.tag()
    stem = out / f"informativeness_{a.dataset}_{a.classifier}"
    atomic_write_text(stem.with_suffix(".csv"), curve.to_csv(index=False))
    import matplotlib

    matplotlib.use("Agg")
    fig = plot_curves([(f"{a.classifier} classifier", curve, "o-")], 1 / len(classes),
                      PlotOptions(chance_style={"color": "grey", "ls": ":"}, figsize=(4.2, 3.0), legend={"fontsize": 8},
                                  title=f"{a.dataset}: {len(classes)} classes, {a.policy} policy"))
    fig.tight_layout()
    save_figure(fig, stem)
    print(curve.groupby("shots")["accuracy"].agg(["mean", "std", "count"]).to_string())
    print(f"generation {t1 - t0:.0f} s, classifier {t2 - t1:.0f} s → {stem}.csv")
    return 0


def _parser() -> argparse.ArgumentParser:
    """The command line of :func:`main`."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m cmtouch.evaluate.informativeness", description=main.__doc__)
    p.add_argument("--dataset", default="props", choices=("props", "ycb"))
    p.add_argument("--classes", default="all", help="comma-separated class ids, or 'all'")
    p.add_argument("--per-class", type=int, required=True, help="episodes per class (test + train)")
    p.add_argument("--test", type=int, default=10, help="test episodes per class (indices 0..test-1)")
    p.add_argument("--shots", default="1,10,100", help="training episodes per class, comma-separated")
    p.add_argument("--classifier", default=ClassifierRecipe.classifier, choices=("encoder", "raw"))
    p.add_argument("--encoder-steps", type=int, default=ClassifierRecipe.encoder_steps)
    p.add_argument("--time-stride", type=int, default=ClassifierRecipe.time_stride,
                   help="encoder classifier: keep every k-th step (1 = all)")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--policy", default="mpo")
    p.add_argument("--policy-kwargs", default="{}", help="JSON of the policy's keyword arguments")
    p.add_argument("--env-kwargs", default="{}", help="JSON of extra EnvConfig fields, e.g. '{\"position_jitter\": 0.004}'")
    p.add_argument("--episode-steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", required=True)
    return p


if __name__ == "__main__":
    raise SystemExit(main())
