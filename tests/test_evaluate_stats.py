"""Tests of cmtouch.evaluate.stats: t intervals, the crossed-design interval, verdicts."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from cmtouch.evaluate import stats


def test_t_interval_matches_scipy_and_hand_formula():
    x = np.array([0.61, 0.65, 0.58, 0.70, 0.63])
    s = stats.t_interval(x)
    lo, hi = sps.t.interval(0.95, df=4, loc=x.mean(), scale=sps.sem(x))
    assert s.ci_low == pytest.approx(lo, rel=1e-12) and s.ci_high == pytest.approx(hi, rel=1e-12)
    # Hand formula with the tabulated t_{0.975, 4} = 2.776445.
    half = 2.7764451051977987 * x.std(ddof=1) / math.sqrt(5)
    assert s.ci_high - s.mean == pytest.approx(half, rel=1e-9)
    assert s.std == pytest.approx(x.std(ddof=1)) and s.n == 5


def test_t_interval_single_value_and_bad_input():
    s = stats.t_interval([0.5])
    assert (s.mean, s.std, s.ci_low, s.ci_high, s.n) == (0.5, 0.0, 0.5, 0.5, 1)
    with pytest.raises(ValueError, match="empty"):
        stats.t_interval([])
    with pytest.raises(ValueError, match="non-finite"):
        stats.t_interval([0.1, float("nan")])


def test_mean_squares_partition_the_total_sum_of_squares():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(2, 3, 5)) + rng.normal(size=(2, 1, 1))
    ms = stats.mean_squares(d, 3)
    assert sum(v * dof for v, dof in ms.values()) == pytest.approx(((d - d.mean()) ** 2).sum())
    assert ms[(0,)][1] == 1 and ms[(0, 1, 2)][1] == 8
    # The pretraining-seed mean square by hand: S · E · Σ_p (mean_p − mean)² / (P − 1).
    assert ms[(0,)][0] == pytest.approx(15 * ((d.mean(axis=(1, 2)) - d.mean()) ** 2).sum())


def test_one_factor_interval_is_the_classic_t_interval():
    x = np.array([0.61, 0.65, 0.58, 0.70, 0.63])
    e = stats.crossed_interval(x, ("S",))
    lo, hi = sps.t.interval(0.95, df=4, loc=x.mean(), scale=sps.sem(x))
    assert (e.ci_low, e.ci_high) == (pytest.approx(lo), pytest.approx(hi)) and e.df == pytest.approx(4)


def test_the_anchor_carries_what_varies_with_the_pretraining_seed():
    rng = np.random.default_rng(2)
    d = 0.02 + 0.05 * rng.normal(size=(3, 1, 1)) + 0.001 * rng.normal(size=(3, 4, 50))
    e = stats.crossed_interval(d, "PSE")
    p_means = d.mean(axis=(1, 2))
    assert e.dominant == "P" and e.dominant_units == 3 and e.design == "P3 × S4 × E50"
    # Pretraining seeds dominate: the interval is (nearly) the t interval of the three seed means.
    lo, hi = sps.t.interval(0.95, df=2, loc=p_means.mean(), scale=sps.sem(p_means))
    assert e.ci_low == pytest.approx(lo, rel=0.05) and e.ci_high == pytest.approx(hi, rel=0.05)


def test_verdicts_of_the_design_rule():
    rng = np.random.default_rng(3)
    noise = 0.01 * rng.normal(size=(3, 3, 40))
    assert stats.crossed_interval(0.05 + noise, "PSE").verdict == stats.CONFIRMED
    assert stats.crossed_interval(-0.05 + noise, "PSE").verdict == stats.REFUTED
    assert stats.crossed_interval(noise - noise.mean(), "PSE").verdict == stats.INCONCLUSIVE
    # Spanning 0 with a dominant level of two units: more replication is what it lacks.
    wide = np.array([1.0, -1.0])[:, None, None] + noise[:2]
    assert stats.crossed_interval(wide, "PSE").verdict == stats.INSUFFICIENT
    assert stats.crossed_interval(0.05 + noise[:1], "PSE").verdict == stats.INSUFFICIENT  # one pretraining seed
    with pytest.raises(ValueError, match="non-finite"):
        stats.crossed_interval(np.full((2, 2, 2), np.nan), "PSE")


def test_verdict_rule_and_best():
    assert stats.verdict(0.01, 0.2) == "confirmed"
    assert stats.verdict(-0.2, -0.01) == "refuted"
    assert stats.verdict(-0.1, 0.1) == "inconclusive"
    assert stats.best_verdict(["confirmed", "confirmed"]) == "confirmed"
    assert stats.best_verdict(["confirmed", "inconclusive"]) == "inconclusive"
    assert stats.best_verdict(["confirmed", "refuted", "inconclusive"]) == "refuted"
    assert stats.best_verdict(["confirmed", stats.EXPLAINED]) == stats.EXPLAINED
    assert stats.best_verdict([stats.INSUFFICIENT, "inconclusive"]) == stats.INSUFFICIENT
    with pytest.raises(ValueError):
        stats.best_verdict([])


def test_the_random_encoder_control():
    assert stats.controlled_verdict("confirmed", "confirmed") == "confirmed"
    assert stats.controlled_verdict("confirmed", "inconclusive") == stats.EXPLAINED
    assert stats.controlled_verdict("confirmed", "refuted") == stats.EXPLAINED
    assert stats.controlled_verdict("confirmed", stats.INSUFFICIENT) == stats.INSUFFICIENT
    assert stats.controlled_verdict("refuted", "confirmed") == "refuted"


def test_strata_combine_conservatively():
    rng = np.random.default_rng(4)
    a = stats.crossed_interval(0.05 + 0.01 * rng.normal(size=(2, 3, 30)), "PSE")
    b = stats.crossed_interval(0.02 + 0.01 * rng.normal(size=(3, 3, 30)), "PSE")
    both = stats.combine_strata([a, b], [1, 3])
    assert both.mean == pytest.approx((a.mean + 3 * b.mean) / 4)
    assert both.se == pytest.approx((a.se + 3 * b.se) / 4) and both.df == min(a.df, b.df)
    one = stats.crossed_interval(0.05 + 0.01 * rng.normal(size=(1, 3, 30)), "PSE")
    assert stats.combine_strata([a, one], [1, 1]).verdict == stats.INSUFFICIENT


def test_runs_count_raw_once():
    df = pd.DataFrame({"seed": [0, 1, 0, 1, 0, 1], "pretrain_seed": [0, 0, 1, 1, np.nan, np.nan]})
    assert stats.with_run_ids(df)["seed"].tolist() == [0, 1, 1000, 1001, 0, 1]
