"""Summary statistics and the verdict rule over the whole design (SPEC §6, issue 18).

* ``summarize``: mean, sample std and a t-based 95% confidence interval over
  seeds (``mean ± t_{0.975, n-1} · s / sqrt(n)``).
* ``crossed_interval``: the t interval of the grand mean of a paired difference
  ``d[p, s, e]`` over *crossed* random factors — pretraining seeds (P),
  few-shot seeds (S) and test episodes (E) — from the mean squares of the
  balanced array (``mean_squares``), see "The estimator" below.
* ``verdict`` / ``design_verdict``: "confirmed" if the CI lies above 0, "refuted"
  if below 0; otherwise "insufficient replication" when the level that
  dominates the variance has fewer than ``MIN_UNITS`` units, else
  "inconclusive". A factor the comparison depends on with a single level
  (one pretraining seed, one few-shot seed) cannot be estimated: "insufficient
  replication" whatever the mean. ``best_verdict`` combines
  one-vs-each-other comparisons ("best" = better than every other method).

The estimator. For a balanced array over factors ``F1, …, Fk`` (P first,
the anchor) with N cells, the variance of the grand mean under the crossed
random-effects model is ``Σ_T σ²_T / L_T`` over every term T (main effects
and interactions; ``L_T`` the product of T's level counts). Grouping the
terms by their last factor, ``N · Var = Σ_j B_j`` with
``B_j = Σ_{U ⊆ {F1..F(j-1)}} (−1)^|U| E[MS_{Fj ∪ U}]``: ``B_1 = E[MS_P]``
(everything that varies with the pretraining seed, interactions and
residual included), ``B_2 = E[MS_S − MS_PS]`` (the few-shot-seed effects the
anchor misses) and ``B_3 = E[MS_E − MS_PE − MS_SE + MS_PSE]`` (the
test-episode effects). Each ``B_j`` (j > 1) is a non-negative multiple of a
variance component; its estimate is truncated at 0. The t interval uses the
Satterthwaite degrees of freedom of that combination of mean squares. On
null data this rule's false-positive rate at a nominal 5 % is 3.9–6.2 % when
one level (P, S or E) dominates and 1.3–3.4 % (conservative) when the
per-episode residual dominates (``tests/test_stats_null.py`` measures it for
each preset's design); the cluster bootstrap over run ids it replaces gave
14–52 % (issue 18).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd
from scipy import stats as _sps

CONFIRMED = "confirmed"
REFUTED = "refuted"
INCONCLUSIVE = "inconclusive"
INSUFFICIENT = "insufficient replication"
EXPLAINED = "explained by the architecture"  # beats its baseline, but not the frozen random encoder
VERDICTS = (CONFIRMED, REFUTED, INCONCLUSIVE, INSUFFICIENT, EXPLAINED)
#: Fewer units than this at the dominant level of an interval that spans 0: "insufficient replication".
MIN_UNITS = 3
#: The crossed factors, anchor first: pretraining seed, few-shot seed, test episode.
FACTORS: tuple[str, ...] = ("P", "S", "E")
FACTOR_NAMES = {"P": "pretraining seeds", "S": "few-shot seeds", "E": "test episodes"}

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


def _finite_1d(values: Iterable[float], name: str) -> np.ndarray:
    arr = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-d sample, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name}: empty sample")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: sample contains non-finite values")
    return arr


def t_interval(values: Iterable[float], level: float = 0.95, *, unbounded_single: bool = False) -> Summary:
    """Mean, std and two-sided t confidence interval of a sample.

    Args:
      values: finite 1-d sample (e.g. accuracies over seeds).
      level: confidence level in (0, 1).
      unbounded_single: with one value, return (−inf, inf) instead of the
        collapsed interval (for a verdict that must not read one value as certain).

    Returns:
      A ``Summary``. With one value the interval collapses to the mean (there is
      no spread to estimate; or is unbounded, see above); callers that report it should show n.

    Raises:
      ValueError: empty or non-finite sample, or level outside (0, 1).
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    arr = _finite_1d(values, "t_interval")
    n = arr.size
    mean = float(arr.mean())
    if n == 1:
        return Summary(mean, 0.0, 1, -math.inf if unbounded_single else mean, math.inf if unbounded_single else mean,
                       level)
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


# ----------------------------------------------------------------------------- crossed designs

Term = tuple[int, ...]  # axes of a term (a main effect or an interaction), sorted


def _terms(k: int) -> list[Term]:
    """Every non-empty subset of ``k`` axes, by size then order."""
    return [t for r in range(1, k + 1) for t in itertools.combinations(range(k), r)]


def mean_squares(d: np.ndarray, k: int) -> dict[Term, tuple[np.ndarray, int]]:
    """Mean squares of every term of a balanced array whose last ``k`` axes are crossed factors.

    Args:
      d: ``[..., n1, …, nk]`` (leading axes are independent arrays, e.g. simulations).
      k: number of factor axes.

    Returns:
      term (axes, 0-based among the k) → (mean square ``[...]``, degrees of freedom).
    """
    sizes = d.shape[-k:]
    axes = tuple(range(d.ndim - k, d.ndim))
    margin: dict[Term, np.ndarray] = {}
    for r in range(k + 1):
        for keep in itertools.combinations(range(k), r):
            drop = tuple(axes[i] for i in range(k) if i not in keep)
            margin[keep] = d.mean(axis=drop, keepdims=True) if drop else d
    out: dict[Term, tuple[np.ndarray, int]] = {}
    for t in _terms(k):
        effect = sum((-1) ** (len(t) - len(u)) * margin[u] for r in range(len(t) + 1) for u in itertools.combinations(t, r))
        dof = math.prod(sizes[i] - 1 for i in t)
        per_cell = math.prod(sizes) // math.prod(sizes[i] for i in t)
        ss = per_cell * np.sum(effect ** 2, axis=axes)  # effect is singleton on the axes outside t
        out[t] = (ss / max(dof, 1), dof)
    return out


def crossed_variance(d: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[Term, np.ndarray]]:
    """Grand mean, its variance, Satterthwaite df and the variance components of crossed arrays.

    Args:
      d: ``[..., n1, …, nk]``, every ``n >= 2``; the first factor is the anchor (module doc).
      k: number of factor axes.

    Returns:
      (mean, variance of the mean, df, term → its non-negative share of that
      variance ``max(0, σ̂²_T) / L_T``, from the expected mean squares), each ``[...]``.
    """
    sizes = d.shape[-k:]
    n = math.prod(sizes)
    ms = mean_squares(d, k)
    total = np.zeros(d.shape[:-k])
    coef: dict[Term, np.ndarray] = {t: np.zeros(d.shape[:-k]) for t in ms}
    for j in range(k):
        lower = [u for r in range(j + 1) for u in itertools.combinations(range(j), r)]
        bracket = [(tuple(sorted((j, *u))), (-1) ** len(u)) for u in lower]
        value = sum(c * ms[t][0] for t, c in bracket)
        keep = np.ones(value.shape, bool) if j == 0 else value > 0
        total = total + np.where(keep, value, 0.0)
        for t, c in bracket:
            coef[t] = coef[t] + np.where(keep, c, 0.0)
    denom = sum((coef[t] * ms[t][0]) ** 2 / ms[t][1] for t in ms)
    with np.errstate(divide="ignore", invalid="ignore"):
        df = np.where(denom > 0, total ** 2 / np.where(denom > 0, denom, 1.0), np.inf)
    shares = {}
    for t in ms:  # σ²_T = Σ_{T' ⊇ T} (−1)^{|T' \ T|} MS_T' / (N / L_T)
        level_count = math.prod(sizes[i] for i in t)
        sigma = sum((-1) ** (len(u) - len(t)) * ms[u][0] for u in ms if set(t) <= set(u)) / (n / level_count)
        shares[t] = np.maximum(sigma, 0.0) / level_count
    return d.mean(axis=tuple(range(d.ndim - k, d.ndim))), total / n, np.maximum(df, 1.0), shares


@dataclasses.dataclass(frozen=True)
class CrossedEstimate:
    """The t interval of a grand mean over crossed factors, with the design behind it.

    Attributes:
      mean: the grand mean (of a paired difference: A − B).
      se: its standard error (nan when a factor has one level).
      df: Satterthwaite degrees of freedom.
      ci_low, ci_high: the t interval (nan when it cannot be estimated).
      levels: factor name → level count (factors of the design, single-level ones included).
      dominant: the term with the largest variance share, e.g. "P", "PSE" ("" when none).
      dominant_units: that term's level count (product over its factors).
      verdict: ``design_verdict``.
      level: confidence level.
    """

    mean: float
    se: float
    df: float
    ci_low: float
    ci_high: float
    levels: dict[str, int]
    dominant: str
    dominant_units: int
    verdict: str
    level: float = 0.95

    @property
    def design(self) -> str:
        """E.g. ``"P2 × S3 × E1080"``."""
        return " × ".join(f"{f}{n}" for f, n in self.levels.items())


def design_verdict(ci_low: float, ci_high: float, dominant_units: int, unestimable: bool) -> str:
    """The verdict rule (module doc): CI above / below 0, else replication decides between two words."""
    if unestimable:
        return INSUFFICIENT
    v = verdict(ci_low, ci_high)
    if v == INCONCLUSIVE and dominant_units < MIN_UNITS:
        return INSUFFICIENT
    return v


def crossed_intervals(d: np.ndarray, factors: Sequence[str], *, level: float = 0.95) -> list[CrossedEstimate]:
    """``crossed_interval`` of many arrays at once: ``d`` is ``[n_arrays, *one axis per factor]``."""
    arr = np.asarray(d, dtype=np.float64)
    if arr.ndim != len(factors) + 1 or arr.size == 0:
        raise ValueError(f"crossed_interval: array of shape {arr.shape[1:]} for factors {list(factors)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("crossed_interval: non-finite values")
    k = len(factors)
    levels = dict(zip(factors, arr.shape[1:]))
    means = arr.mean(axis=tuple(range(1, k + 1)))
    if min(arr.shape[1:]) < 2:  # a factor with one level: its variance cannot be estimated
        return [CrossedEstimate(float(m), math.nan, math.nan, math.nan, math.nan, levels, "", 0, INSUFFICIENT, level)
                for m in means]
    _, var, df, shares = crossed_variance(arr, k)
    se = np.sqrt(np.maximum(var, 0.0))
    half = _sps.t.ppf(0.5 + level / 2.0, df) * se
    terms = list(shares)
    stacked = np.stack([shares[t] for t in terms])
    top = np.argmax(stacked, axis=0)
    out = []
    for i, m in enumerate(means):
        t = terms[int(top[i])] if stacked[:, i].max() > 0 else None
        name = "".join(factors[j] for j in t) if t else ""
        units = math.prod(arr.shape[1 + j] for j in t) if t else math.prod(arr.shape[1:])
        lo, hi = float(m - half[i]), float(m + half[i])
        out.append(CrossedEstimate(float(m), float(se[i]), float(df[i]), lo, hi, levels, name, units,
                                   design_verdict(lo, hi, units, False), level))
    return out


def crossed_interval(d: np.ndarray, factors: Sequence[str], *, level: float = 0.95) -> CrossedEstimate:
    """The t interval and verdict of the grand mean of one balanced array over crossed factors.

    Args:
      d: an array with one axis per factor, in ``factors``' order (the anchor first).
      factors: names of the axes (``FACTORS`` letters); an axis of size 1 is a
        factor with one level: its variance cannot be estimated, so the
        verdict is "insufficient replication" (the mean is still reported).
      level: confidence level.

    Raises:
      ValueError: shape and factors disagree, empty or non-finite input.
    """
    return crossed_intervals(np.asarray(d)[None], factors, level=level)[0]


def combine_strata(estimates: Sequence[CrossedEstimate], weights: Sequence[float], *, level: float = 0.95) -> CrossedEstimate:
    """The weighted mean of independent-or-not estimates (strata of one comparison with different designs).

    The strata share pretraining and few-shot seeds, so they are not assumed
    independent: the standard error is the bound ``Σ w_g se_g`` (perfect
    correlation) and the degrees of freedom the smallest of the strata's.
    One stratum that cannot be estimated makes the whole "insufficient replication".
    """
    if not estimates or len(estimates) != len(weights):
        raise ValueError("combine_strata: need one weight per estimate")
    w = np.asarray(weights, dtype=np.float64) / float(np.sum(weights))
    mean = float(np.dot(w, [e.mean for e in estimates]))
    levels = {f: max(e.levels.get(f, 1) for e in estimates) for f in dict.fromkeys(f for e in estimates for f in e.levels)}
    if any(e.verdict == INSUFFICIENT and not math.isfinite(e.se) for e in estimates):
        return CrossedEstimate(mean, math.nan, math.nan, math.nan, math.nan, levels, "", 0, INSUFFICIENT, level)
    se = float(np.dot(w, [e.se for e in estimates]))
    df = min(e.df for e in estimates)
    half = float(_sps.t.ppf(0.5 + level / 2.0, df)) * se if se > 0 else 0.0
    worst = min(estimates, key=lambda e: e.dominant_units)
    lo, hi = mean - half, mean + half
    return CrossedEstimate(mean, se, df, lo, hi, levels, worst.dominant, worst.dominant_units,
                           design_verdict(lo, hi, worst.dominant_units, False), level)


def best_verdict(pairwise: Sequence[str]) -> str:
    """Combines verdicts (e.g. "A better than X" over every other X into "A is best").

    Refuted if any comparison is refuted; else "insufficient replication" if
    any is; else inconclusive if any is; else "explained by the architecture"
    if any is; confirmed only if every comparison is confirmed.

    Args:
      pairwise: verdicts of A − X for every other method X.

    Returns:
      The combined verdict.
    """
    if not pairwise:
        raise ValueError("best_verdict needs at least one comparison")
    for v in pairwise:
        if v not in VERDICTS:
            raise ValueError(f"unknown verdict {v!r}")
    for v in (REFUTED, INSUFFICIENT, INCONCLUSIVE, EXPLAINED):
        if v in pairwise:
            return v
    return CONFIRMED


def controlled_verdict(vs_baseline: str, vs_random: str) -> str:
    """A learned-vs-baseline verdict with the frozen random encoder as control.

    A gain over the baseline counts ("confirmed") only if the learned features
    also beat the random encoder of the same architecture; if they do not, the
    gain is "explained by the architecture". A control that cannot be
    estimated leaves the claim "insufficient replication". Other baseline
    verdicts stand as they are.
    """
    if vs_baseline != CONFIRMED:
        return vs_baseline
    if vs_random == CONFIRMED:
        return CONFIRMED
    return INSUFFICIENT if vs_random == INSUFFICIENT else EXPLAINED
