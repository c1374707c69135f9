"""The pretraining-compute curve: few-shot accuracy of frozen features against pretraining steps.

For each objective, the kept checkpoints of its ``<dataset>-all`` runs
(``PretrainConfig.keep_steps``: step 0 is the untrained encoder, the frozen
random baseline with the very init the objective started from, then
log-spaced steps up to the preset's budget) are evaluated like the within
experiment (same subsets, classifier seeds and recipe, the headline episode
feature, the same input rule: the target pool's training statistics), on
every pretraining seed. Checkpoints with identical encoder weights (step 0 of
every objective of a seed) are extracted and classified once, the MLP fits of
one dataset and seed run together (``fewshot_frozen_many``), and cells the
within experiment already fitted identically are read from its results. Raw features
and scratch, from the within experiment, are the reference lines. Each point
carries its pretraining compute (touch steps and its share of the paper's).
The CSV lands under ``figures/<preset>/``, the figure
(``cmtouch.report.compute_curve.plot``, with the paper's method names) beside it.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from cmtouch.evaluate import experiments as ex
from cmtouch.evaluate.features import FeatureCache, cached_feature_set, weights_digest
from cmtouch.evaluate.fewshot import FewShotConfig
from cmtouch.evaluate.run import find_checkpoint, load_pool, load_source_encoder, target_statistics, train_inputs
from cmtouch.evaluate.scaling import PAPER_TOUCH_STEPS
from cmtouch.evaluate.tasks import Protocol
from cmtouch.files import atomic_write_text
from cmtouch.models.touch import Normalizer
from cmtouch.pretrain_plan import run_dir


@dataclasses.dataclass(frozen=True)
class CurveInputs:
    """Where the compute curve and its t-SNE panels read from.

    Attributes:
      data: dataset root (``load_pool``).
      checkpoints: pretraining root; the ``<dataset>-all`` runs are used.
      cache: feature cache.
    """

    data: Path
    checkpoints: Path
    cache: Path


def curve_results(
    inputs: CurveInputs,
    objectives: Sequence[str],
    *,
    protocol: Protocol,
    datasets: Sequence[str] = ex.DATASETS,
    pretrain_seeds: Sequence[int] = (0,),
    within: Path | None = None,
) -> pd.DataFrame:
    """Within-experiment accuracy of every kept checkpoint.

    Args:
      inputs: the datasets, the checkpoints and the feature cache.
      objectives: whose checkpoints.
      protocol: the few-shot protocol of the within fits (shots, seeds, recipe, root seed); its ``progress``
        shows one bar over the (dataset, seed, objective) runs.
      datasets: the datasets evaluated.
      pretrain_seeds: the pretraining seeds evaluated.
      within: the within experiment's results CSV; its MLP cells (per-episode
        sidecar, ``experiments.known_cells``) that are identical to a curve
        cell (same features, subset, seed and recipe: one fit key) are taken
        from it instead of refitted, with the same outcome. None: fit every cell.

    Returns:
      Tidy results (``RESULT_COLUMNS``) with ``pretrain_step``, ``pretrain_seed``
      and ``pretrain_touch_steps``; checkpoints with identical encoder weights
      (step 0 shares one init across objectives) are classified once and their rows copied.
    """
    from tqdm.auto import tqdm

    known = ex.known_cells(ex.episodes_path(within)) if within is not None else None
    frames = []
    bar = tqdm(total=len(datasets) * len(pretrain_seeds) * len(objectives), desc="compute curve (runs)",
               disable=not protocol.progress)
    for ds in datasets:
        pool = load_pool(inputs.data, ds)
        assert pool.inputs is not None
        stats = target_statistics(train_inputs(pool))
        for seed in pretrain_seeds:
            # Every distinct encoder of this (dataset, seed) is one method of one within run, so its fits batch.
            features, points = _kept_encoders(inputs.checkpoints, objectives, (ds, seed), (pool, stats),
                                              (inputs.cache, protocol.config), bar.update)
            res = ex.run_within(pool, features, shots=protocol.shots, seeds=protocol.seeds, config=protocol.config,
                                root_seed=protocol.root_seed, known=known)
            by_key = dict(tuple(res.groupby("method", sort=False)))
            frames += [by_key[key].assign(method=obj, pretrain_step=step, pretrain_seed=seed, pretrain_touch_steps=touch)
                       for obj, step, touch, key in points]
    bar.close()
    curve = pd.concat(frames, ignore_index=True)
    return curve.assign(paper_compute_share=curve["pretrain_touch_steps"] / PAPER_TOUCH_STEPS)


def _kept_encoders(checkpoints: Path, objectives: Sequence[str], run: tuple[str, int],
                   target: tuple[ex.EpisodePool, Normalizer], features_at: tuple[Path, FewShotConfig],
                   done: Callable[[int], object]) -> tuple[dict[str, ex.Method], list[tuple[str, int, int, str]]]:
    """The frozen features of every distinct kept encoder of (dataset, seed) ``run``, and each checkpoint's point.

    Returns:
      (weights digest → features, [(objective, step, touch steps, weights digest)]); ``done(1)`` after each objective.
    """
    from cmtouch.train import list_checkpoints

    (ds, seed), (pool, stats), (cache, config) = run, target, features_at
    assert pool.inputs is not None
    features: dict[str, ex.Method] = {}
    points: list[tuple[str, int, int, str]] = []
    for obj in objectives:
        kept = list_checkpoints(run_dir(checkpoints, obj, ds, "all", seed))
        if not kept:
            raise FileNotFoundError(f"compute curve: no checkpoints of {obj} {ds}:all seed {seed}")
        for step, path in kept:
            enc = load_source_encoder(path)
            module = enc.frozen(stats)
            key = weights_digest(module)
            if key not in features:
                feats = cached_feature_set(module, pool.inputs, FeatureCache(cache, device=config.device), source=path)
                features[key] = ex.FrozenFeatures(feats[config.pooling])
            points.append((obj, step, enc.touch_steps, key))
        done(1)
    return features, points


def summarize(curve: pd.DataFrame) -> pd.DataFrame:
    """Mean and the 95 % interval per point over pretraining × few-shot seeds as crossed factors.

    The interval is ``stats.crossed_interval`` of the ``[pretraining seed,
    few-shot seed]`` accuracies (the test episodes are fixed here; the verdicts
    resample them too). With one pretraining seed it cannot be estimated: NaN.
    """
    from cmtouch.evaluate.stats import crossed_interval

    rows = []
    keys = ["target", "method", "pretrain_step", "shot"]
    for key, d in curve.dropna(subset=["accuracy"]).groupby(keys):
        grid = d.pivot_table(index="pretrain_seed", columns="seed", values="accuracy", aggfunc="mean").dropna(axis=1)
        est = crossed_interval(grid.to_numpy(), ("P", "S")) if grid.size else None
        rows.append(dict(zip(keys, key), mean=float(d["accuracy"].mean()), std=float(d["accuracy"].std()),
                         n=int(d["accuracy"].count()), ci_low=est.ci_low if est else np.nan,
                         ci_high=est.ci_high if est else np.nan, design=est.design if est else "",
                         paper_compute_share=float(d["paper_compute_share"].max()) if "paper_compute_share" in d else np.nan))
    return pd.DataFrame(rows)


def reference_lines(within: pd.DataFrame, methods: Sequence[str] = ("raw", "scratch")) -> pd.DataFrame:
    """Mean accuracy of the reference methods per (target, shot) from the within results."""
    w = within[(within["experiment"] == "within") & within["method"].isin(methods)].dropna(subset=["accuracy"])
    return w.groupby(["target", "method", "shot"])["accuracy"].mean().reset_index()


def write(curve: pd.DataFrame, summary: pd.DataFrame, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Writes ``compute_curve.csv`` (every run) and ``compute_curve_summary.csv``."""
    out = Path(out_dir)
    return {"runs": atomic_write_text(out / "compute_curve.csv", curve.to_csv(index=False)),
            "summary": atomic_write_text(out / "compute_curve_summary.csv", summary.to_csv(index=False))}


def tsne_panels(inputs: CurveInputs, objective: str, dataset: str, *, pooling: str,
                pretrain_seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Frozen features of one objective's untrained (step 0) and final encoders on a dataset's test episodes.

    Args:
      inputs: the datasets, the checkpoints (the ``<dataset>-all`` run of ``pretrain_seed``) and the feature cache.
      objective: whose encoders.
      dataset: whose test episodes.
      pooling: the episode feature.
      pretrain_seed: which pretraining run.

    Returns:
      (panel title → ``[N, F]`` features, ``[N]`` class ids): the input of :func:`tsne_figure`.
    """
    pool = load_pool(inputs.data, dataset)
    assert pool.inputs is not None
    test = np.flatnonzero(pool.is_test)
    stats = target_statistics(train_inputs(pool))
    panels = {}
    for title, step in ((f"random encoder (step 0 of {objective})", 0), (f"{objective}, final checkpoint", None)):
        path = find_checkpoint(inputs.checkpoints, objective, dataset, "all", step, pretrain_seed)
        module = load_source_encoder(path).frozen(stats)
        panels[title] = cached_feature_set(module, pool.inputs, FeatureCache(inputs.cache), source=path)[pooling][test]
    return panels, np.asarray(pool.object_id)[test]


def tsne_figure(features: dict[str, np.ndarray], labels: np.ndarray, stem: str | os.PathLike[str], seed: int = 0) -> list[Path]:
    """t-SNE (scikit-learn) of episode features, one panel per encoder, coloured by class.

    Args:
      features: panel title → ``[N, F]`` features of the same episodes.
      labels: ``[N]`` class ids.
      stem: output path without extension.
      seed: t-SNE seed.
    """
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE
    from sklearn.preprocessing import StandardScaler

    from cmtouch.files import save_figure

    fig, axes = plt.subplots(1, len(features), figsize=(4.2 * len(features), 4), squeeze=False)
    for ax, (title, f) in zip(axes[0], features.items()):
        z = TSNE(n_components=2, init="pca", random_state=seed, perplexity=min(30.0, max(5.0, len(f) / 10))).fit_transform(
            StandardScaler().fit_transform(f))
        ax.scatter(z[:, 0], z[:, 1], c=labels, cmap="nipy_spectral", s=6, alpha=0.8)
        ax.set_title(title, fontsize=9)
        ax.set_xticks([]); ax.set_yticks([])  # noqa: E702
    fig.suptitle("t-SNE of test-episode features, coloured by class", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, stem)
