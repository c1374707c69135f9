"""A fair evaluation (issue: pretraining that learns): episode features, the validation-only feature choice,
checkpoint selection by the configured step, like-for-like paper means, runs of both seeds."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from test_report import METHODS, make_results

from cmtouch.data.synthetic import synthetic_paired_episodes
from cmtouch.evaluate import experiments as ex
from cmtouch.evaluate import feature_choice
from cmtouch.evaluate.features import pool, raw_features
from cmtouch.evaluate.run import find_checkpoint
from cmtouch.evaluate.stats import with_run_ids
from cmtouch.pretrain_plan import log_spaced_steps, run_dir
from cmtouch.report import tables
from cmtouch.train import PretrainConfig, list_checkpoints, pretrain


def test_episode_features_last_mean_and_both() -> None:
    per_step = torch.arange(24, dtype=torch.float32).reshape(2, 3, 4)
    both = pool(per_step, "last+mean")
    assert torch.equal(both, torch.cat([per_step[:, -1], per_step.mean(1)], 1))
    x = np.random.default_rng(0).normal(size=(5, 7, 3)).astype(np.float32)
    assert np.array_equal(raw_features(x, "last"), x[:, -1])
    assert raw_features(x).shape == (5, 6)
    with pytest.raises(ValueError, match="unknown raw feature"):
        raw_features(x, "median")


def test_the_validation_carve_never_holds_a_test_episode() -> None:
    obj = np.repeat(np.arange(4), 10)
    is_test = np.tile(np.r_[np.ones(3, bool), np.zeros(7, bool)], 4)
    p = ex.EpisodePool("props", obj, is_test, inputs=np.zeros((40, 2, 63), np.float32))
    vpool, rows = feature_choice.validation_pool(p)
    assert not is_test[rows].any() and len(rows) == 28
    assert all(1 <= int(vpool.is_test[vpool.object_id == c].sum()) < 7 for c in range(4))


def test_choose_takes_the_best_mean_and_breaks_ties_in_order() -> None:
    v = pd.DataFrame({"pooling": ["last", "last", "mean", "mean", "last+mean"], "accuracy": [0.2, 0.4, 0.5, 0.5, 0.5]})
    assert feature_choice.choose(v, ("last", "mean", "last+mean")) == "mean"
    assert feature_choice.choose(v[v.pooling == "last"], ("last", "mean")) == "last"


def _run(out: Path, objective: str, steps: int = 4, seed: int = 0, keep=(0, 2)) -> PretrainConfig:
    cfg = PretrainConfig(objective=objective, out_dir=str(out), steps=steps, seed=seed, batch_size=2, seq_len=8,
                         vision_steps=3, ckpt_every=0, keep_steps=keep, latent_dim=16, vision_channels=(4,),
                         touch_hidden=(16,), head_hidden=8, decoder_channels=(8, 8, 4), image_size=16, lr=1e-3)
    pretrain(cfg, synthetic_paired_episodes(4, 10, seed=0, image_size=16), progress=False)
    return cfg


def test_kept_checkpoints_and_selection_by_the_configured_step(tmp_path: Path) -> None:
    root = tmp_path / "pretrain"
    _run(run_dir(root, "cmc", "props", "all"), "cmc")
    assert [s for s, _ in list_checkpoints(run_dir(root, "cmc", "props", "all"))] == [0, 2, 4]
    assert find_checkpoint(root, "cmc", "props", "all").name == "ckpt-00000004.pt"
    assert find_checkpoint(root, "cmc", "props", "all", 0).name == "ckpt-00000000.pt"
    # A stray higher file is not "the" checkpoint: the run's configured step is.
    shutil.copy(run_dir(root, "cmc", "props", "all") / "ckpt-00000002.pt", run_dir(root, "cmc", "props", "all") / "ckpt-00000009.pt")
    assert find_checkpoint(root, "cmc", "props", "all").name == "ckpt-00000004.pt"
    with pytest.raises(FileNotFoundError, match="no checkpoint of step 7"):
        find_checkpoint(root, "cmc", "props", "all", 7)
    # A checkpoint placed under another objective's name is refused, not evaluated as that objective.
    shutil.copytree(run_dir(root, "cmc", "props", "all"), run_dir(root, "l3", "props", "all"))
    (run_dir(root, "l3", "props", "all") / "ckpt-00000009.pt").unlink()
    with pytest.raises(ValueError, match="written by objective 'cmc'"):
        find_checkpoint(root, "l3", "props", "all")
    # Step 0 is the untrained encoder: the same touch init for every objective of a seed.
    _run(run_dir(root, "tcn", "props", "all"), "tcn")
    a = torch.load(find_checkpoint(root, "cmc", "props", "all", 0), weights_only=True)["model"]
    b = torch.load(find_checkpoint(root, "tcn", "props", "all", 0), weights_only=True)["model"]
    touch = [k for k in a if k.startswith("touch.")]
    assert touch and all(torch.equal(a[k], b[k]) for k in touch)
    assert run_dir(root, "cmc", "props", "all", 1).name == "props-all-seed1"


def test_log_spaced_steps() -> None:
    assert log_spaced_steps(2000, 5) == (0, 31, 125, 500, 2000)
    assert log_spaced_steps(3, 3)[0] == 0 and log_spaced_steps(3, 3)[-1] == 3


def test_paper_means_are_compared_over_the_shots_both_ran() -> None:
    df = make_results()
    df = df[df.shot.isin([1, 5, 20])]
    comp = tables.compare_with_paper(df, shots=[1, 5, 20])
    row = comp[(comp.table == "Table 1") & (comp.method == "CM-CPC") & comp.column.str.startswith("mean")].iloc[0]
    assert row.column == "mean (1,5)"
    block = [b for b in tables.SUPPLEMENT_BLOCKS if b.table == "Table 1"][0]
    paper = np.mean([block.values["CM-CPC"][block.columns.index(c)] for c in ("1", "5")])
    assert row.paper == pytest.approx(paper)
    ours = df[(df.experiment == "unseen") & (df.source == block.source) & (df.method == "cpc") & df.shot.isin([1, 5])]
    assert row.ours == pytest.approx(ours.groupby("shot").accuracy.mean().mean() * 100)
    assert "1…100 mean is 66.1" in row.note


def test_runs_combine_pretraining_and_few_shot_seeds() -> None:
    df = pd.DataFrame({"seed": [0, 1, 0, 1], "pretrain_seed": [0, 0, 1, 1]})
    assert with_run_ids(df)["seed"].tolist() == [0, 1, 1000, 1001]
    assert with_run_ids(df.drop(columns="pretrain_seed"))["seed"].tolist() == [0, 1, 0, 1]


def test_no_table_is_written_whose_every_cell_is_na(tmp_path: Path) -> None:
    df = make_results()
    df = df[df.shot.isin([1, 2, 5])]
    with pytest.raises(ValueError, match="pose_object_shot 10 was not run"):
        tables.write_all(df, tmp_path, shots=[1, 5], pose_shots=[1, 5], pose_object_shot=10)
    written = tables.write_all(df, tmp_path, shots=[1, 5], pose_shots=[1, 5], pose_object_shot=None)
    assert "pose_objects_5shot" in written and not (tmp_path / "pose_objects_10shot.csv").exists()


def test_learning_checks_name_the_goals() -> None:
    from cmtouch.report import claims

    df = make_results(effect={"within": {"gen": 0.10, "cmc": 0.05, "random-frozen": -0.02}}, noise=0.005,
                      pretrain_seeds=(0, 1, 2), methods=(*METHODS, "random-frozen"))
    checks = claims.learning_checks(df, "gen")
    assert set(checks["check"]) == {"best vs raw @1", "best vs random-frozen @1", "best vs raw @5",
                                    "best vs random-frozen @5", "objective vs random"}
    assert (checks[checks.check.str.startswith("best")]["verdict"] == "confirmed").all()
    md = claims.learning_checks_markdown(checks, "gen")
    assert "**gen**" in md and "of 7**" in md
