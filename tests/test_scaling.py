"""The scaling study: its runs, their kept checkpoints, the shuffled-pairs control, runs side by side."""

from __future__ import annotations

from pathlib import Path

import pytest
from fake_collection import write_collection
from notebook_builders import run_notebooks_in_order

from cmtouch import pretrain_scaling as ps
from cmtouch.train import PretrainConfig, list_checkpoints, load_checkpoint

TINY = dict(batch_size=2, seq_len=8, vision_steps=3, ckpt_every=0, latent_dim=16, vision_channels=(4,),
            touch_hidden=(16,), head_hidden=8, decoder_channels=(8, 8, 4, 4, 4), device="cpu", prefetch=0, num_threads=1)


def tiny_dataset(out: Path, dataset: str, classes=(0, 1, 2), per_class: int = 3, test_per_class: int = 1,
                 length: int = 10) -> Path:
    """Three classes of three 10-step random episodes, one held out (``fake_collection``)."""
    write_collection(out, dataset, classes, per_class, test_per_class, length=length)
    return out


def test_plan_lists_the_arms_and_refuses_a_run_twice() -> None:
    runs = ps.plan(["gen", "cmc"], [100, 101], 3200, control_seeds=[100], ycb_seeds=[100], ycb_steps=1600)
    assert [r.name for r in runs] == ["gen/props-seed100", "gen/props-seed101", "cmc/props-seed100",
                                      "cmc/props-seed101", "gen-shuffled/props-seed100", "gen/ycb-seed100"]
    assert runs[-1].steps == 1600 and runs[4].shuffled and not runs[0].shuffled
    assert ps.kept_steps(runs[-1], [0, 100, 800, 3200]) == (0, 100, 800, 1600)
    with pytest.raises(ValueError, match="twice"):
        ps.plan(["gen"], [1, 1], 10)


def test_runs_side_by_side_keep_their_checkpoints_and_the_control_its_flag(tmp_path: Path) -> None:
    tiny_dataset(tmp_path / "data" / "props", "props")
    runs = ps.plan(["gen"], [0], 4, control_seeds=[0])
    recipe = PretrainConfig(**TINY)
    got = ps.run_all(runs, recipe, tmp_path, [0, 2], workers=2, report=lambda _: None)
    assert set(got) == {"gen/props-seed0", "gen-shuffled/props-seed0"}
    for r in runs:
        assert [s for s, _ in list_checkpoints(r.directory(tmp_path))] == [0, 2, 4]
        config = load_checkpoint(got[r.name])["config"]
        assert config["shuffled_pairs"] is r.shuffled and config["objective"] == "gen" and config["seed"] == 0
    # Same seed, same init: the two arms' step 0 are the same encoder; training apart, they differ.
    a, b = (load_checkpoint(r.directory(tmp_path) / "ckpt-00000000.pt")["model"] for r in runs)
    assert all(bool((a[k] == b[k]).all()) for k in a)
    assert ps.run_all(runs, recipe, tmp_path, [0, 2], workers=1, report=lambda _: None) == got  # finished: at once


# --------------------------------------------------------------------------
# The score and its reading (docs/scaling.md).

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from cmtouch.evaluate import scaling  # noqa: E402

STEPS = (0, 100, 200, 400, 800, 1600, 3200)


def synthetic_results(slopes: dict[str, list[float]], noise: float = 0.0, seed: int = 0) -> pd.DataFrame:
    """Tidy results whose accuracy grows by ``slope`` points per doubling from step 100 on, per arm and seed."""
    rng = np.random.default_rng(seed)
    rows = []
    for shot in (1, 5):
        for fs in range(3):
            rows.append(dict(method="raw", shot=shot, seed=fs, accuracy=0.40, n_classes=48))
            for arm, per_seed in slopes.items():
                for p, b in enumerate(per_seed):
                    for t in STEPS:
                        gain = 0.0 if t == 0 else 0.02 + b / 100 * np.log2(t / 100)
                        rows.append(dict(method=f"{arm}/props-seed{p}@{t}", shot=shot, seed=fs, n_classes=48,
                                         accuracy=0.38 + gain + noise * rng.normal()))
    return scaling.annotate(pd.DataFrame(rows))


def test_run_table_pairs_each_checkpoint_with_its_step0_and_raw() -> None:
    table = scaling.run_table(synthetic_results({"gen": [1.0]}))
    row = table[(table["pretrain_step"] == 400)].iloc[0]
    assert row["accuracy"] == pytest.approx(38 + 2 + 2) and row["delta0"] == pytest.approx(4)
    assert row["delta_raw"] == pytest.approx(2)
    assert table[table["pretrain_step"] == 0]["delta0"].abs().max() == 0


def test_slopes_recover_the_points_per_doubling_and_the_rule_reads_them() -> None:
    results = synthetic_results({"gen": [1.0, 1.2, 0.9], "cmc": [0.1, -0.1, 0.0], "gen-shuffled": [0.05, -0.05]})
    per_run = scaling.slopes(scaling.run_table(results))
    got = per_run.set_index(["arm", "pretrain_seed"])["slope"]
    assert got["gen", 1] == pytest.approx(1.2) and got["cmc", 0] == pytest.approx(0.1)
    v = scaling.verdicts(per_run).set_index("arm")
    assert v.loc["gen", "slope_verdict"] == "grows with compute"
    assert v.loc["cmc", "slope_verdict"] == "flat"
    assert v.loc["gen", "delta0_verdict"] == "beats its random init"
    assert v.loc["gen − gen-shuffled (slope)", "slope_verdict"] == "needs the pairing"
    assert "pooled (gen + cmc)" in v.index


def test_the_rule_over_an_earlier_range_reads_only_its_checkpoints(tmp_path: Path) -> None:
    """up_to(1600) equals the rule on a study that stopped at 1 600 steps, and is written beside the full one."""
    results = synthetic_results({"gen": [1.0, 1.2, 0.9], "cmc": [0.1, -0.1, 0.0]}, noise=0.01)
    table = scaling.run_table(results)
    per_run, verdict_table = scaling.up_to(table, 1600)
    stopped = scaling.slopes(scaling.run_table(results[results["pretrain_step"] <= 1600]))
    pd.testing.assert_frame_equal(per_run, stopped)
    assert set(per_run["last_step"]) == {1600} and set(per_run["n_steps"]) == {5}
    full = scaling.slopes(table)
    assert not np.allclose(full["slope"], per_run["slope"])  # the 3 200-step points are left out
    paths = scaling.write(tmp_path, results, table, full, scaling.verdicts(full))
    paths |= scaling.write_earlier(tmp_path, {1600: (per_run, verdict_table)})
    assert "steps 100–1600); levels at step 1600" in paths["verdicts_to1600"].read_text()
    assert "steps 100–3200); levels at step 3200" in paths["verdicts"].read_text()
    with pytest.raises(ValueError, match="no checkpoint at step 1000"):
        scaling.up_to(table, 1000)


def test_the_slopes_read_back_give_the_verdict_table_to_the_digit(tmp_path: Path) -> None:
    """The findings recompute the verdicts from scaling_slopes.csv: the same strings as scaling_verdicts.md."""
    per_run = pd.DataFrame(dict(arm=["gen"] * 3 + ["gen-shuffled"] * 2, pretrain_seed=[0, 1, 2, 0, 1],
                                slope=[0.54332, 0.31228, 0.56938, -0.5734, -0.7433],  # mean 0.474993: a tie at 4 decimals
                                last_step=1600, delta0_last=[4.3889, 2.7361, 3.1667, -3.1, -4.5],
                                delta_raw_last=[4.7361, 4.2639, 3.9583, -2.8, -3.0], n_steps=5))
    results = synthetic_results({"gen": [1.0]})
    paths = scaling.write(tmp_path, results, scaling.run_table(results), per_run, scaling.verdicts(per_run))
    back = pd.read_csv(paths["slopes"])
    cols = ["arm", "slope", "delta0_last", "delta_raw_last"]
    assert scaling.verdicts(back)[cols].equals(scaling.verdicts(per_run)[cols])


def test_the_slope_rule_on_null_data_errs_at_its_nominal_rate() -> None:
    """No growth, noisy cells: the rule says "grows" or "shrinks" in ~5 % of studies of 3 seeds."""
    rng = np.random.default_rng(0)
    steps = np.array(STEPS[1:], dtype=float)
    words = []
    for _ in range(2000):
        seed_offsets = rng.normal(0, 2.0, size=(3, 1))  # a pretraining seed's level: cancels in the slope
        delta0 = seed_offsets + rng.normal(0, 1.5, size=(3, steps.size))
        words.append(scaling.slope_verdict(scaling.t_interval([scaling.ols_slope(steps, d) for d in delta0])))
    wrong = np.mean([w in ("grows with compute", "shrinks with compute") for w in words])
    assert 0.02 <= wrong <= 0.08, wrong


def test_verdict_words() -> None:
    assert scaling.slope_verdict(scaling.Interval(1, 0.2, 1.8, 3)) == "grows with compute"
    assert scaling.slope_verdict(scaling.Interval(-1, -1.8, -0.2, 3)) == "shrinks with compute"
    assert scaling.slope_verdict(scaling.Interval(0, -0.4, 0.45, 3)) == "flat"
    assert scaling.slope_verdict(scaling.Interval(0, -0.6, 0.45, 3)) == "inconclusive"
    assert scaling.level_verdict(scaling.Interval(1, 0.1, 2, 3), "raw") == "beats raw"


def test_intervals_against_scipy() -> None:
    from scipy import stats as sps

    a, b = [1.0, 2.0, 4.0], [0.0, 0.5, -0.5, 1.0]
    ci = scaling.t_interval(a)
    ref = sps.t.interval(0.95, 2, loc=np.mean(a), scale=sps.sem(a))
    assert (ci.low, ci.high) == pytest.approx(ref)
    w = scaling.welch_interval(a, b)
    res = sps.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert (w.low, w.high) == pytest.approx((res.low, res.high))
    assert scaling.ols_slope([100, 200, 400], [1.0, 2.0, 3.0]) == pytest.approx(1.0)


def test_scoring_side_by_side_gives_the_numbers_of_one_process(tmp_path: Path) -> None:
    from cmtouch.evaluate.fewshot import FewShotConfig
    from cmtouch.evaluate.run import load_pool
    from cmtouch.evaluate.tasks import Protocol

    tiny_dataset(tmp_path / "data" / "props", "props", per_class=4)
    runs = ps.plan(["cmc"], [0], 2)
    ps.run_all(runs, PretrainConfig(**TINY), tmp_path, [0, 2], workers=1, report=lambda _: None)
    pool = load_pool(tmp_path / "data", "props")
    checkpoints = scaling.KeptCheckpoints(runs, tmp_path, [0, 2])
    feats = scaling.checkpoint_features(pool, checkpoints, tmp_path / "cache", progress=False)
    assert set(feats) == {"cmc/props-seed0@0", "cmc/props-seed0@2"}
    protocol = Protocol(shots=[1, 2], seeds=2, config=FewShotConfig(steps=10, lr=1e-3, batch_size=8))
    one, two = (scaling.score(pool, feats, protocol, workers=w, report=lambda _: None) for w in (1, 2))
    key = ["method", "shot", "seed"]
    pd.testing.assert_frame_equal(one.sort_values(key, ignore_index=True), two.sort_values(key, ignore_index=True))
    assert set(one["arm"]) == {"raw", "cmc"} and set(one["pretrain_step"]) == {-1, 0, 2}


def test_released_encoder_loads_in_one_line_and_matches_its_checkpoint(tmp_path: Path) -> None:
    import torch

    import cmtouch
    from cmtouch.evaluate.run import load_frozen_encoder
    from cmtouch.pretrained import export_touch_encoder

    tiny_dataset(tmp_path / "data" / "props", "props")
    (run,) = ps.plan(["gen"], [3], 2)
    ps.run_all([run], PretrainConfig(**TINY), tmp_path, [0], workers=1, report=lambda _: None)
    ckpt = run.directory(tmp_path) / "ckpt-00000002.pt"
    released = export_touch_encoder(ckpt, tmp_path / "gen.pt", data={"dataset": "props"})
    x = torch.randn(2, 5, 63)
    module = cmtouch.load_pretrained(path=released)
    assert torch.equal(module(x), load_frozen_encoder(ckpt)(x))
    assert not any(p.requires_grad for p in module.parameters())
    assert torch.load(released, weights_only=True)["config"]["seed"] == 3
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        cmtouch.load_pretrained(path=tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError, match="PRESET=scaling"):
        cmtouch.load_pretrained("gen", preset="no-such-preset")


@pytest.mark.slow  # two papermill runs of tiny runs: ~1.5 min on 2 cores
def test_notebooks_07_and_08_run_the_study_end_to_end_on_tiny_data(tmp_path: Path) -> None:
    tiny_dataset(tmp_path / "art" / "data" / "props", "props")
    common = dict(artifacts_dir=str(tmp_path / "art"), out_dir=str(tmp_path / "fig"), steps=4, keep_steps=[0, 2, 4],
                  seeds=[100], control_seeds=[100], seq_len=8, vision_steps=3, batch_size=2)
    runs = {"07_scaling_pretrain.ipynb": dict(common, ycb_seeds=[]),
            "08_scaling.ipynb": dict(common, shots=[1, 2], fewshot_seeds=2, classifier_steps=20, slope_min_step=1)}
    run_notebooks_in_order(runs, tmp_path)
    verdicts = (tmp_path / "fig" / "tables" / "scaling_verdicts.md").read_text()
    assert "gen − gen-shuffled (slope)" in verdicts and "pooled (gen + cmc)" in verdicts
    for f in ("scaling_pretrain_loss.png", "scaling_accuracy.png", "scaling_slopes.png", "pretrained/gen.pt",
              "pretrained/cmc.md"):
        assert (tmp_path / "fig" / f).is_file(), f


def test_a_released_encoder_is_scored_like_any_frozen_encoder_without_pretraining(tmp_path: Path) -> None:
    """``released-gen`` in notebook 03's methods: the committed CM-GEN encoder on a task, no checkpoint needed."""
    import torch

    import cmtouch
    from cmtouch.evaluate.fewshot import FewShotConfig
    from cmtouch.evaluate.run import RunOptions, canonical_method, released_encoder, released_methods, run_experiment

    assert canonical_method("released-CM-GEN") == "released-gen"
    assert released_methods("gen, CMC") == released_methods(["gen", "released-cmc"]) == ["released-gen", "released-cmc"]
    assert released_methods([]) == released_methods("") == []
    with pytest.raises(ValueError, match="released-<objective>"):
        canonical_method("released-nope")
    tiny_dataset(tmp_path / "data" / "props", "props", per_class=4)
    config = FewShotConfig(steps=5, batch_size=4, pooling="mean", num_threads=1)
    results, _ = run_experiment("within", ["raw", "released-gen"], RunOptions(
        data=tmp_path / "data", checkpoints=None, out=tmp_path / "results", datasets=["props"], shots=[1], seeds=2,
        config=config, pretrain_seeds=[0, 1]))
    released = results[results["method"] == "released-gen"]
    assert len(released) == 2 and released["pretrain_seed"].isna().all()  # once, like raw: no preset seed in it
    assert released["accuracy"].between(0, 1).all()
    enc = released_encoder("released-gen")
    x = torch.randn(2, 5, 63)
    assert torch.equal(enc.frozen(enc.source_stats)(x), cmtouch.load_pretrained("gen")(x))
    assert enc.touch_steps == 3200 * 8 * 50  # the committed release: the props arm's 3 200-step encoder
