"""The verdict rule on null data shaped like each preset's design (issue 18).

A paired difference ``d[p, s, e]`` with true mean 0 is drawn from a crossed
random-effects model (pretraining seed P, few-shot seed S, test episode E,
their interactions and a residual) with one level dominating the variance in
turn; the rule (``stats.crossed_interval``) must call it confirmed or refuted
in 2–8 % of datasets at a nominal 5 %. Designs: small (2 pretraining × 3
few-shot seeds, the real test sets: 480 props / 600 YCB episodes), scaling
(3 × 5 on props), and the one-pretraining-seed designs of unseen and pose,
where the pretraining-seed level cannot be estimated: every verdict must be
"insufficient replication". The measured rates are printed (``pytest -s``).
"""

from __future__ import annotations

import numpy as np
import pytest

from cmtouch.evaluate import stats

N_SIM = 1000
SMALL = {"small props (within, YCB→props)": (2, 3, 480), "small YCB (within, props→YCB)": (2, 3, 600)}
SCALING = {"scaling props within": (3, 5, 480)}
ONE_SEED = {"unseen props (small)": (1, 3, 240), "unseen YCB (small)": (1, 3, 300), "pose, one object (small)": (1, 3, 60)}
SMALL_SD = 0.02  # every other term, relative to the dominant one
DOMINANT = {"P": {"P": 1.0}, "S": {"S": 1.0}, "E": {"E": 6.0}}


def null_data(rng: np.random.Generator, design: tuple[int, int, int], sd: dict[str, float], n: int = N_SIM) -> np.ndarray:
    """``n`` null datasets ``[n, P, S, E]``: a zero-mean normal effect per term (``sd``: term → sd; others ``SMALL_SD``)."""
    sizes = dict(zip("PSE", design))
    d = np.zeros((n, *design))
    for term in ("P", "S", "E", "PS", "PE", "SE", "PSE"):
        shape = [n] + [sizes[f] if f in term else 1 for f in "PSE"]
        d = d + sd.get(term, SMALL_SD) * rng.normal(size=shape)
    return d


def binary_null(rng: np.random.Generator, design: tuple[int, int, int], n: int = N_SIM) -> np.ndarray:
    """Correct-or-not of two methods of equal skill, per episode: A depends on every factor, B (raw-like) not on P."""
    n_p, n_s, n_e = design
    difficulty = rng.normal(0, 1.5, (n, 1, 1, n_e))
    a = (difficulty + rng.normal(0, 0.2, (n, n_p, 1, 1)) + rng.normal(0, 0.2, (n, 1, n_s, 1))
         + rng.normal(0, 0.2, (n, n_p, n_s, 1)))
    b = difficulty + rng.normal(0, 0.2, (n, 1, n_s, 1))
    correct_a = rng.random((n, n_p, n_s, n_e)) < 1 / (1 + np.exp(-a))
    correct_b = rng.random((n, 1, n_s, n_e)) < 1 / (1 + np.exp(-b))
    return correct_a.astype(float) - correct_b.astype(float)


def false_positive_rate(data: np.ndarray) -> float:
    """Share of datasets the rule calls confirmed or refuted (``crossed_intervals`` is ``crossed_interval`` per dataset)."""
    verdicts = [e.verdict for e in stats.crossed_intervals(data, "PSE")]
    return sum(v in (stats.CONFIRMED, stats.REFUTED) for v in verdicts) / len(verdicts)


@pytest.mark.parametrize("dominant", sorted(DOMINANT))
@pytest.mark.parametrize("name", sorted(SMALL | SCALING))
def test_false_positive_rate_is_nominal_when_one_level_dominates(name: str, dominant: str) -> None:
    design = (SMALL | SCALING)[name]
    rate = false_positive_rate(null_data(np.random.default_rng(sum(design) + ord(dominant)), design, DOMINANT[dominant]))
    print(f"\nnull FPR, {name} {design}, {dominant} dominant: {rate:.1%}")
    assert 0.02 <= rate <= 0.08, (name, dominant, rate)


@pytest.mark.parametrize("name", sorted(SMALL | SCALING))
def test_false_positive_rate_stays_below_nominal_when_the_residual_dominates(name: str) -> None:
    """Per-episode noise and interactions: the rule is conservative there (it must never exceed 8 %)."""
    design = (SMALL | SCALING)[name]
    residual = false_positive_rate(null_data(np.random.default_rng(7), design, {"PSE": 1.0}))
    binary = false_positive_rate(binary_null(np.random.default_rng(8), design))
    print(f"\nnull FPR, {name} {design}: residual dominant {residual:.1%}, binary outcomes {binary:.1%}")
    assert residual <= 0.08 and binary <= 0.08, (name, residual, binary)


@pytest.mark.parametrize("name", sorted(ONE_SEED))
def test_one_pretraining_seed_is_insufficient_replication(name: str) -> None:
    design = ONE_SEED[name]
    rng = np.random.default_rng(3)
    for sd in (*DOMINANT.values(), {"PSE": 1.0}):
        assert {e.verdict for e in stats.crossed_intervals(null_data(rng, design, sd, 200), "PSE")} == {stats.INSUFFICIENT}
    # The same holds with a large true effect: one pretraining run cannot speak for the method.
    one = stats.crossed_interval(null_data(rng, design, {"PSE": 0.01}, 1)[0] + 1.0, "PSE")
    assert one.verdict == stats.INSUFFICIENT and one.mean == pytest.approx(1.0, abs=0.1) and one.design.startswith("P1")
