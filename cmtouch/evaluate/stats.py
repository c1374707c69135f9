"""Summary statistics and the paired-bootstrap verdict rule (SPEC §6).

* ``summarize``: mean, sample std and a t-based 95% confidence interval over
  seeds (``mean ± t_{0.975, n-1} · s / sqrt(n)``).
* ``paired_bootstrap``: percentile bootstrap CI of the mean of ``a − b`` over
  matched cells (same seed, shot, object, ...), resampling cells with
  replacement, seeded so the same inputs give the same interval.
* ``verdict``: "confirmed" if the CI lies above 0, "refuted" if below 0,
  "inconclusive" otherwise; ``best_verdict`` combines one-vs-each-other
  comparisons ("best" = better than every other method by that rule).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd
from scipy import stats as _sps

CONFIRMED = "confirmed"
REFUTED = "refuted"
INCONCLUSIVE = "inconclusive"

# Columns that identify one few-shot cell in a results table; ``method`` and
# ``accuracy`` are what varies inside a cell.
CELL_KEYS: tuple[str, ...] = ("experiment", "source", "target", "object", "shot", "seed")


@dataclasses.dataclass(frozen=True)
class Summary:
    """Mean, spread and t-based confidence interval of a sample.

    Attributes:
      mean: sample mean.
      std: sample standard deviation (ddof=1); 0.0 when n == 1.
      n: sample size.
      ci_low: lower end of the CI (equals ``mean`` when n == 1: no spread to estimate).
      ci_high: upper end of the CI.
      level: confidence level of the interval.
    """

    mean: float
    std: float
    n: int
    ci_low: float
    ci_high: float
    level: float = 0.95


@dataclasses.dataclass(frozen=True)
class BootstrapResult:
    """Paired bootstrap of the mean difference ``a − b``.

    Attributes:
      mean_diff: observed mean of ``a − b`` over the matched cells.
      ci_low: lower percentile bound.
      ci_high: upper percentile bound.
      n_cells: number of matched cells.
      n_boot: number of bootstrap resamples.
      level: confidence level.
      verdict: ``verdict(ci_low, ci_high)``.
    """

    mean_diff: float
    ci_low: float
    ci_high: float
    n_cells: int
    n_boot: int
    level: float
    verdict: str


def _finite_1d(values: Iterable[float], name: str) -> np.ndarray:
    arr = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-d sample, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name}: empty sample")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: sample contains non-finite values")
    return arr


def t_interval(values: Iterable[float], level: float = 0.95) -> Summary:
    """Mean, std and two-sided t confidence interval of a sample.

    Args:
      values: finite 1-d sample (e.g. accuracies over seeds).
      level: confidence level in (0, 1).

    Returns:
      A ``Summary``. With one value the interval collapses to the mean (there is
      no spread to estimate); callers that report it should show n.

    Raises:
      ValueError: empty or non-finite sample, or level outside (0, 1).
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    arr = _finite_1d(values, "t_interval")
    n = arr.size
    mean = float(arr.mean())
    if n == 1:
        return Summary(mean, 0.0, 1, mean, mean, level)
    std = float(arr.std(ddof=1))
    half = float(_sps.t.ppf(0.5 + level / 2.0, df=n - 1)) * std / math.sqrt(n)
    return Summary(mean, std, n, mean - half, mean + half, level)


summarize = t_interval


def verdict(ci_low: float, ci_high: float) -> str:
    """SPEC §6 rule: confirmed if CI > 0, refuted if CI < 0, else inconclusive.

    Args:
      ci_low: lower CI bound of ``A − B``.
      ci_high: upper CI bound of ``A − B``.

    Returns:
      One of ``CONFIRMED``, ``REFUTED``, ``INCONCLUSIVE``.
    """
    if not (math.isfinite(ci_low) and math.isfinite(ci_high)):
        raise ValueError(f"verdict needs a finite CI, got ({ci_low}, {ci_high})")
    if ci_low > 0.0:
        return CONFIRMED
    if ci_high < 0.0:
        return REFUTED
    return INCONCLUSIVE


RUN_STRIDE = 1000  # run id = pretrain_seed × RUN_STRIDE + few-shot seed


def with_run_ids(results: pd.DataFrame) -> pd.DataFrame:
    """Results whose ``seed`` names the whole run: (pretraining seed, few-shot seed) → one id.

    A run is the unit of replication: a pretrained checkpoint and one few-shot
    draw on it. Tables take mean ± std over runs; claims resample runs as
    clusters. Results without ``pretrain_seed`` (one pretraining seed) are unchanged.
    """
    if "pretrain_seed" not in results.columns:
        return results
    ps = results["pretrain_seed"].fillna(0).astype(int)
    return results.assign(seed=ps * RUN_STRIDE + results["seed"].astype(int))


def paired_bootstrap(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    *,
    n_boot: int = 10_000,
    level: float = 0.95,
    seed: int = 0,
    clusters: Sequence[object] | np.ndarray | None = None,
) -> BootstrapResult:
    """Percentile bootstrap CI of mean(a − b) over matched cells.

    Args:
      a: values of method A, one per matched cell.
      b: values of method B in the same cell order.
      n_boot: bootstrap resamples.
      level: confidence level.
      seed: seed of the resampling (same seed, same interval).
      clusters: optional cluster id per cell (e.g. the run: pretraining seed ×
        few-shot seed); whole clusters are resampled, so cells that share a
        checkpoint or a subset draw are not counted as independent.

    Returns:
      A ``BootstrapResult`` with the verdict by ``verdict``.

    Raises:
      ValueError: different lengths, empty or non-finite input, n_boot < 1.
    """
    a_arr = _finite_1d(a, "paired_bootstrap a")
    b_arr = _finite_1d(b, "paired_bootstrap b")
    if a_arr.shape != b_arr.shape:
        raise ValueError(f"paired_bootstrap: a has {a_arr.size} cells, b has {b_arr.size}; they must be matched")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    diff = a_arr - b_arr
    n = diff.size
    rng = np.random.default_rng(seed)
    if clusters is not None:
        ids = np.asarray(clusters)
        if ids.shape[0] != n:
            raise ValueError(f"paired_bootstrap: {ids.shape[0]} cluster ids for {n} cells")
        _, inverse = np.unique(ids, return_inverse=True)
        sums = np.bincount(inverse, weights=diff)
        counts = np.bincount(inverse).astype(np.float64)
        g = sums.size
        means = np.empty(n_boot, dtype=np.float64)
        chunk = max(1, min(n_boot, 2_000_000 // max(g, 1)))
        for start in range(0, n_boot, chunk):
            stop = min(n_boot, start + chunk)
            idx = rng.integers(0, g, size=(stop - start, g))
            means[start:stop] = sums[idx].sum(axis=1) / counts[idx].sum(axis=1)
        alpha = (1.0 - level) / 2.0
        lo, hi = (float(q) for q in np.quantile(means, [alpha, 1.0 - alpha]))
        return BootstrapResult(float(diff.mean()), lo, hi, n, n_boot, level, verdict(lo, hi))
    # Chunked so 10k × many cells never builds a huge index matrix at once.
    means = np.empty(n_boot, dtype=np.float64)
    chunk = max(1, min(n_boot, 2_000_000 // max(n, 1)))
    for start in range(0, n_boot, chunk):
        stop = min(n_boot, start + chunk)
        idx = rng.integers(0, n, size=(stop - start, n))
        means[start:stop] = diff[idx].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    lo, hi = float(lo), float(hi)
    return BootstrapResult(float(diff.mean()), lo, hi, n, n_boot, level, verdict(lo, hi))


def matched_cells(
    results: pd.DataFrame,
    method_a: str,
    method_b: str,
    keys: Sequence[str] | None = None,
) -> pd.DataFrame:
    """Pairs the rows of two methods on the cell keys.

    Args:
      results: tidy results with a ``method`` and ``accuracy`` column.
      method_a: method A.
      method_b: method B.
      keys: columns that identify a cell; default: those of ``CELL_KEYS``
        present in ``results``.

    Returns:
      DataFrame with the key columns and ``a``, ``b`` (rows with missing
      accuracy on either side are dropped).

    Raises:
      ValueError: a method is absent, or a cell appears twice for one method.
    """
    keys = list(keys) if keys is not None else [k for k in CELL_KEYS if k in results.columns]
    for m in (method_a, method_b):
        if not (results["method"] == m).any():
            raise ValueError(f"method {m!r} not in results (have {sorted(results['method'].unique())})")
    sides = []
    for m, col in ((method_a, "a"), (method_b, "b")):
        part = results.loc[results["method"] == m, keys + ["accuracy"]].dropna(subset=["accuracy"])
        if part.duplicated(subset=keys).any():
            raise ValueError(f"method {m!r} has duplicate cells on keys {keys}")
        sides.append(part.rename(columns={"accuracy": col}))
    # Object may be NaN/None for non-pose experiments; fill so merge matches.
    left, right = (s.fillna({k: "" for k in keys}) for s in sides)
    return left.merge(right, on=keys, how="inner")


def compare_methods(
    results: pd.DataFrame,
    method_a: str,
    method_b: str,
    *,
    keys: Sequence[str] | None = None,
    n_boot: int = 10_000,
    level: float = 0.95,
    seed: int = 0,
) -> BootstrapResult:
    """Paired bootstrap of method A − method B over their matched cells.

    Args:
      results: tidy results (see ``matched_cells``).
      method_a: method A.
      method_b: method B.
      keys: cell keys (default ``CELL_KEYS`` present).
      n_boot: bootstrap resamples.
      level: confidence level.
      seed: bootstrap seed.

    Returns:
      The ``BootstrapResult``.

    Raises:
      ValueError: no matched cells.
    """
    cells = matched_cells(results, method_a, method_b, keys)
    if cells.empty:
        raise ValueError(f"no matched cells between {method_a!r} and {method_b!r}")
    return paired_bootstrap(cells["a"].to_numpy(), cells["b"].to_numpy(), n_boot=n_boot, level=level, seed=seed)


def best_verdict(pairwise: Sequence[str]) -> str:
    """Combines "A better than X" verdicts over every other X into "A is best".

    Confirmed only if every comparison is confirmed; refuted if any other
    method is confirmed better than A (a refuted comparison); inconclusive
    otherwise.

    Args:
      pairwise: verdicts of A − X for every other method X.

    Returns:
      The combined verdict.
    """
    if not pairwise:
        raise ValueError("best_verdict needs at least one comparison")
    for v in pairwise:
        if v not in (CONFIRMED, REFUTED, INCONCLUSIVE):
            raise ValueError(f"unknown verdict {v!r}")
    if all(v == CONFIRMED for v in pairwise):
        return CONFIRMED
    if any(v == REFUTED for v in pairwise):
        return REFUTED
    return INCONCLUSIVE
