"""The verdicts on per-episode outcomes: cells stacked over shared test episodes, the crossed design they
report, the mean they agree on with the run accuracies, and the source-statistics view of both."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from cmtouch.evaluate import experiments as ex
from cmtouch.report import claims

N_TEST = {"props:all": 20, "ycb:all": 30}
SKILL = {"gen": 0.75, "raw": 0.5, "random-frozen": 0.55, "gen~src": 0.3}


def _study(seed: int = 0, cross: bool = False) -> tuple[pd.DataFrame, ex.EpisodeOutcomes]:
    """Within props and YCB (``cross``: props → YCB), 2 shots, 3 few-shot seeds, 2 pretraining seeds; raw has none."""
    rng = np.random.default_rng(seed)
    rows, outcomes = [], {}
    for target, n in N_TEST.items():
        exp, source = ("cross", "props:all") if cross and target == "ycb:all" else ("within", target)
        for method, skill in SKILL.items():
            for ps in ([None] if method == "raw" else [0, 1]):
                for shot in (1, 5):
                    for s in range(3):
                        correct = rng.random(n) < skill + 0.05 * (shot == 5)
                        rows.append(dict(experiment=exp, source=source, target=target, object="", method=method,
                                         shot=shot, seed=s, accuracy=float(correct.mean()), n_classes=4, n_train=shot * 4,
                                         n_test=n, steps=10, note="", pretrain_seed=np.nan if ps is None else ps,
                                         pretrain_touch_steps=np.nan if ps is None else 240_000))
                        key = (exp, source, target, "", method, shot, s, ex.NO_PRETRAIN if ps is None else ps)
                        outcomes[key] = (np.arange(100, 100 + n), correct)
    return pd.DataFrame(rows, columns=list(ex.RESULT_COLUMNS)), ex.EpisodeOutcomes(outcomes)


def _comparison(a: str, b: str, **kw) -> claims.Comparison:
    return claims.Comparison(f"{a} vs {b}", ("within",), claims.Side((a,)), claims.Side((b,)), **kw)


def test_episodes_shared_by_shots_are_one_unit_and_the_mean_is_the_accuracies() -> None:
    df, episodes = _study()
    comp = _comparison("gen", "raw", control=True)
    with_e = claims.evaluate_comparison(df, comp, episodes=episodes)[0]
    runs = claims.evaluate_comparison(df, comp)[0]
    # Props and YCB episodes: 20 + 30 units, each shared by the 1- and 5-shot cells (not 100).
    assert with_e["design"] == "P2 × S3 × E50" and runs["design"] == "P2 × S3"
    assert with_e["diff"] == pytest.approx(runs["diff"]) and with_e["mean_a"] == pytest.approx(runs["mean_a"])
    assert with_e["verdict"] == "confirmed" and with_e["vs_random"] == "confirmed" and with_e["n_cells"] == 4
    assert runs["note"] == "no per-episode outcomes: test episodes not resampled" and with_e["note"] == ""


def test_different_targets_stack_with_opposite_signs() -> None:
    df, episodes = _study()
    comp = claims.Comparison("props vs YCB", ("within",), claims.Side(("gen",), filters=(("target", ("props:all",)),)),
                             claims.Side(("gen",), filters=(("target", ("ycb:all",)),)), match_on=("method", "shot", "seed"))
    row = claims.evaluate_comparison(df, comp, episodes=episodes)[0]
    acc = df[df.method == "gen"].groupby("target")["accuracy"].mean()
    assert row["design"] == "P2 × S3 × E50"
    assert row["diff"] == pytest.approx(acc["props:all"] - acc["ycb:all"])


def test_the_source_view_swaps_rows_and_outcomes_only_where_a_twin_exists() -> None:
    df, episodes = _study(cross=True)
    keep = ~((df.target == "props:all") & (df.method == "gen~src"))  # props → YCB has the twin, props within not
    view, eps = claims.under_source_statistics(df[keep], episodes)
    assert "gen~src" not in set(view.method)
    ycb = view[(view.target == "ycb:all") & (view.method == "gen")]
    assert ycb.accuracy.mean() == pytest.approx(df[(df.target == "ycb:all") & (df.method == "gen~src")].accuracy.mean())
    props = view[(view.target == "props:all") & (view.method == "gen")]
    assert props.accuracy.mean() == pytest.approx(df[(df.target == "props:all") & (df.method == "gen")].accuracy.mean())
    r = ycb.iloc[0]
    rows, correct = eps.get(("cross", "props:all", "ycb:all", "", "gen", int(r.shot), int(r.seed), int(r.pretrain_seed)))
    assert correct.mean() == pytest.approx(r.accuracy)


def test_a_missing_outcome_leaves_the_cell_out_rather_than_mixing_sources() -> None:
    df, episodes = _study()
    dropped = {k: v for k, v in episodes.outcomes.items() if not (k[2] == "ycb:all" and k[5] == 5)}
    row = claims.evaluate_comparison(df, _comparison("gen", "raw"), episodes=ex.EpisodeOutcomes(dropped))[0]
    assert row["n_cells"] == 3 and row["design"] == "P2 × S3 × E50"
