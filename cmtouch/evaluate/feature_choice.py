"""The headline episode feature, chosen once on validation episodes carved from the training split.

SPEC §7 (revised): last step, mean over steps and their concatenation are
reported for every method; which of them is the *headline* (the plain method
names of every table and claim) is decided here, before any test episode is
scored: for each dataset, a quarter of every class's training episodes plays
the test set, few-shot classifiers train on k-shot subsets of the rest, and
the pooling with the best mean validation accuracy over the cross-modal
objectives, shots, seeds and datasets wins. The choice and its evidence go to
``<results>/feature_choice/`` and are reused by every later experiment. It is
made on the first pretraining seed's checkpoints, whose test scores then enter
the verdicts too (a mild winner's curse, said in the findings); so is
:func:`best_objective`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cmtouch.evaluate import experiments as ex
from cmtouch.files import atomic_write_text
from cmtouch.seeding import derive_seed

VAL_FRACTION = 0.25
CHOICE_DIR = "feature_choice"


def validation_pool(pool: ex.EpisodePool, val_fraction: float = VAL_FRACTION, seed: int = 0) -> tuple[ex.EpisodePool, np.ndarray]:
    """The training episodes of ``pool`` with a per-class validation carve as the "test" mask.

    Args:
      pool: the dataset's episodes; its test rows are dropped.
      val_fraction: share of each class's training episodes held out (at least one).
      seed: seed of the carve.

    Returns:
      (validation pool, the rows of ``pool`` it holds, for slicing features).
    """
    rows = np.flatnonzero(~np.asarray(pool.is_test))
    obj = np.asarray(pool.object_id)[rows]
    rng = np.random.default_rng(derive_seed(seed, "feature-choice", pool.name))
    is_val = np.zeros(rows.size, dtype=bool)
    for c in np.unique(obj):
        idx = np.flatnonzero(obj == c)
        n = max(1, int(round(idx.size * val_fraction)))
        is_val[rng.permutation(idx)[:n]] = True
    ori = None if pool.orientation_id is None else np.asarray(pool.orientation_id)[rows]
    inputs = None if pool.inputs is None else pool.inputs[rows]
    return ex.EpisodePool(pool.name, obj, is_val, ori, inputs), rows


def choose(validation: pd.DataFrame, poolings: Sequence[str]) -> str:
    """The pooling with the highest mean validation accuracy (ties: the first in ``poolings``).

    Args:
      validation: tidy results with a ``pooling`` column.
      poolings: candidates, in order of preference on ties.
    """
    means = validation.dropna(subset=["accuracy"]).groupby("pooling")["accuracy"].mean()
    scored = [p for p in poolings if p in means.index]
    if not scored:
        raise ValueError("feature choice: no validation results")
    return max(scored, key=lambda p: (round(float(means[p]), 12), -list(poolings).index(p)))


def write_choice(results_dir: str | os.PathLike[str], headline: str, validation: pd.DataFrame) -> Path:
    """Writes ``choice.json`` (the headline and the mean per pooling) and ``validation.csv``."""
    out = Path(results_dir) / CHOICE_DIR
    atomic_write_text(out / "validation.csv", validation.to_csv(index=False))
    means = validation.dropna(subset=["accuracy"]).groupby("pooling")["accuracy"].mean()
    payload = {"headline": headline, "mean_validation_accuracy": {k: float(v) for k, v in means.items()},
               "rule": "best mean validation accuracy of the cross-modal objectives' frozen features over "
                       "datasets, shots and seeds; validation = a quarter of each class's training episodes"}
    return atomic_write_text(out / "choice.json", json.dumps(payload, indent=2) + "\n")


def read_choice(results_dir: str | os.PathLike[str]) -> str:
    """The headline pooling chosen by the ``within`` experiment.

    Raises:
      FileNotFoundError: no choice yet (run the within experiment first, or pass a pooling).
    """
    path = Path(results_dir) / CHOICE_DIR / "choice.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no headline feature chosen yet; run the 'within' experiment first "
                                "(it chooses on validation episodes) or pass pooling last/mean/last+mean")
    return str(json.loads(path.read_text())["headline"])


def validation_results(pool: ex.EpisodePool, features: Mapping[str, Mapping[str, np.ndarray]], **run_kw: Any) -> pd.DataFrame:
    """Few-shot accuracy on the validation carve for each pooling.

    Args:
      pool: the dataset's episodes (test rows are never touched).
      features: pooling → method → features aligned with ``pool``'s rows.
      **run_kw: ``shots`` (those the carve cannot hold are skipped), ``seeds``, ``config``, ``root_seed``.

    Returns:
      Tidy results (``experiment`` = "feature-choice") with a ``pooling`` column.
    """
    vpool, rows = validation_pool(pool)
    train_counts = pd.Series(np.asarray(vpool.object_id)[~vpool.is_test]).value_counts()
    shots = [k for k in run_kw.pop("shots") if k <= int(train_counts.min())]
    frames = []
    for pooling, methods in features.items():
        sliced = {m: ex.FrozenFeatures(np.asarray(f)[rows]) for m, f in methods.items()}
        df = ex.run_within(vpool, sliced, shots=shots, **run_kw)
        frames.append(df.assign(experiment="feature-choice", pooling=pooling))
    return pd.concat(frames, ignore_index=True)


def best_objective(results_dir: str | os.PathLike[str], pooling: str | None = None) -> str:
    """The objective with the best mean validation accuracy under ``pooling`` (default: the headline).

    Chosen on the validation carve (never on test), e.g. to pick the encoder a figure shows.
    """
    pooling = pooling or read_choice(results_dir)
    v = pd.read_csv(Path(results_dir) / CHOICE_DIR / "validation.csv")
    v = v[v["pooling"] == pooling].dropna(subset=["accuracy"])
    if v.empty:
        raise ValueError(f"no validation results for pooling {pooling!r}")
    return str(v.groupby("method")["accuracy"].mean().idxmax())
