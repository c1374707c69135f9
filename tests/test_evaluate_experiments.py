"""Tests of cmtouch.evaluate.experiments (and the fewshot CLI) on synthetic pools."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from cmtouch.evaluate import experiments as ex
from cmtouch.evaluate.fewshot import FewShotConfig
from cmtouch.seeding import derive_seed

torch.set_num_threads(1)
FAST = FewShotConfig(hidden=(32,), lr=3e-3, steps=120, eval_every=20, patience=3, encoder_steps=1,
                     encoder_batch_size=10_000)


def make_pool(name: str, n_classes: int, n_train: int, n_test: int, d: int = 8, sep: float = 6.0, seed: int = 0,
              t: int = 3) -> tuple[ex.EpisodePool, np.ndarray]:
    rng = np.random.default_rng(seed)
    y = np.repeat(np.arange(n_classes), n_train + n_test)
    is_test = np.tile(np.r_[np.zeros(n_train, bool), np.ones(n_test, bool)], n_classes)
    feats = (rng.normal(size=(n_classes, d)) * sep)[y] + rng.normal(size=(y.size, d))
    inputs = rng.normal(size=(y.size, t, 63)).astype(np.float32)
    inputs[:, :, 0] = np.arange(y.size)[:, None]  # channel 0 carries the row id (see RowSpy)
    return ex.EpisodePool(name, y, is_test, inputs=inputs), feats.astype(np.float32)


class RowSpy(nn.Module):
    """Encoder that records the row ids it sees while training (channel 0 of its input)."""

    seen: list[np.ndarray] = []

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(63, 4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            RowSpy.seen.append(x[:, 0, 0].detach().numpy().astype(int))
        return self.lin(x)


def test_subsets_avoid_test_rows_are_balanced_and_nested():
    pool, _ = make_pool("ycb", 10, n_train=12, n_test=3)
    y = np.asarray(pool.object_id)
    cfg = FewShotConfig(hidden=(8,), encoder_steps=1, encoder_batch_size=10_000, val_fraction=0.0)
    seen_by_shot = {}
    for k in (1, 3, 10):
        RowSpy.seen = []
        ex.run_within(pool, {"spy": ex.TrainedEncoder(RowSpy)}, shots=(k,), seeds=[4], config=cfg)
        rows = np.unique(np.concatenate(RowSpy.seen))
        assert not pool.is_test[rows].any()
        assert np.all(np.bincount(y[rows], minlength=10) == k)
        seen_by_shot[k] = set(rows.tolist())
    assert seen_by_shot[1] <= seen_by_shot[3] <= seen_by_shot[10]


def test_within_separable_vs_noise_and_capped_shots():
    pool, feats = make_pool("ycb", 5, n_train=10, n_test=6)
    noise = np.random.default_rng(1).normal(size=feats.shape).astype(np.float32)
    df = ex.run_within(pool, {"good": feats, "noise": noise, "good-knn": ex.FrozenFeatures(feats, "knn")},
                       shots=(3, 10, 25), seeds=2, config=FAST)
    assert list(df.columns) == list(ex.RESULT_COLUMNS)
    assert set(df["source"]) == {"ycb:all"} and set(df["target"]) == {"ycb:all"}
    assert len(df) == 3 * 3 * 2
    capped = df[df["shot"] == 25]
    assert capped["accuracy"].isna().all() and capped["note"].str.contains("fewer than 25").all()
    ok = df[df["shot"] == 10].groupby("method")["accuracy"].mean()
    assert ok["good"] >= 0.95 and ok["good-knn"] >= 0.95
    assert abs(ok["noise"] - 0.2) < 0.2
    assert (df.loc[df["shot"] == 10, "n_test"] == 30).all()


def test_same_seeds_give_same_results():
    pool, feats = make_pool("ycb", 4, n_train=6, n_test=3, sep=1.0)
    a = ex.run_within(pool, {"m": feats}, shots=(1, 5), seeds=2, config=FAST, root_seed=3)
    b = ex.run_within(pool, {"m": feats}, shots=(1, 5), seeds=2, config=FAST, root_seed=3)
    pd.testing.assert_frame_equal(a, b)
    assert derive_seed(3, "subset", "ycb:all", "", "0") == derive_seed(3, "subset", "ycb:all", "", "0")
    assert derive_seed(3, "subset", "ycb:all", "", "0") != derive_seed(3, "subset", "ycb:all", "", "1")


def test_unseen_uses_only_the_other_sets_classes():
    pool, feats = make_pool("props", 48, n_train=2, n_test=1, d=4)
    df = ex.run_unseen(pool, {"set1": {"m": feats}, "set2": {"m": feats}}, shots=(1,), seeds=1, config=FAST)
    assert set(zip(df["source"], df["target"])) == {("props:set1", "props:set2"), ("props:set2", "props:set1")}
    assert (df["n_classes"] == 24).all() and (df["n_test"] == 24).all()
    with pytest.raises(ValueError, match="set1"):
        ex.run_unseen(pool, {"all": {"m": feats}})
    ycb, yf = make_pool("ycb", 10, n_train=2, n_test=1, d=4)
    d2 = ex.run_unseen(ycb, {"set1": {"m": yf}}, shots=(1,), seeds=1, config=FAST)
    assert (d2["n_classes"] == 5).all() and set(d2["target"]) == {"ycb:set2"}


def test_cross_dataset_names_and_checks():
    pool, feats = make_pool("ycb", 10, n_train=2, n_test=1, d=4)
    df = ex.run_cross("props", pool, {"m": feats}, shots=(1,), seeds=1, config=FAST)
    assert set(df["experiment"]) == {"cross"} and set(df["source"]) == {"props:all"} and set(df["target"]) == {"ycb:all"}
    assert (df["n_classes"] == 10).all()
    with pytest.raises(ValueError, match="two datasets"):
        ex.run_cross("ycb", pool, {"m": feats})


def test_pose_is_60_way_per_object_with_confusions():
    rng = np.random.default_rng(5)
    objs, per_pose = (0, 8), 3  # 2 train + 1 test per pose
    obj = np.repeat(objs, 60 * per_pose)
    ori = np.tile(np.repeat(np.arange(60), per_pose), len(objs))
    is_test = np.tile(np.array([False, False, True]), 60 * len(objs))
    pool = ex.EpisodePool("ycb", obj, is_test, orientation_id=ori)
    feats = (rng.normal(size=(60, 6)) * 8)[ori] + rng.normal(size=(ori.size, 6))
    conf: dict = {}
    df = ex.run_pose(pool, {"m": feats.astype(np.float32)}, shots=(1, 2, 5), seeds=2, config=FAST, confusions=conf)
    assert set(df["object"]) == {"banana", "scissors"}
    assert (df["n_classes"] == 60).all() and set(df["target"]) == {"ycb:pose"}
    assert df.loc[df["shot"] == 5, "accuracy"].isna().all()
    cm = conf[("m", "banana", 2)]
    assert cm.shape == (60, 60) and cm.sum() == 60 * 2  # 60 test episodes × 2 seeds
    assert df.loc[df["shot"] == 2, "accuracy"].mean() > 0.8
    with pytest.raises(ValueError, match="orientation_id"):
        ex.run_pose(ex.EpisodePool("ycb", obj, is_test), {"m": feats})


def test_missing_test_class_and_misaligned_features_are_errors():
    pool, feats = make_pool("ycb", 3, n_train=3, n_test=1)
    with pytest.raises(ValueError, match="rows"):
        ex.run_within(pool, {"m": feats[:-1]}, shots=(1,), seeds=1, config=FAST)
    bad = ex.EpisodePool("ycb", pool.object_id, np.zeros(len(pool), bool))
    with pytest.raises(ValueError, match="no test episodes"), \
            pytest.warns(UserWarning, match=r"classes \[0, 1, 2\] have no test episodes"):   # said, then refused
        ex.run_within(bad, {"m": feats}, shots=(1,), seeds=1, config=FAST)
    # One class without test episodes: the others are evaluated, with a warning, and n_classes says so.
    partial = np.asarray(pool.is_test).copy()
    partial[np.asarray(pool.object_id) == 2] = False
    with pytest.warns(UserWarning, match=r"classes \[2\] have no test episodes"):
        df = ex.run_within(ex.EpisodePool("ycb", pool.object_id, partial), {"m": feats}, shots=(1,), seeds=1,
                           config=FAST)
    assert set(df["n_classes"]) == {2}


def test_results_roundtrip_keeps_nan_and_notes(tmp_path):
    pool, feats = make_pool("ycb", 3, n_train=3, n_test=2)
    df = ex.run_within(pool, {"m": feats}, shots=(1, 5), seeds=1, config=FAST)
    path = ex.write_results(df, tmp_path / "r" / "within.csv")
    back = ex.read_results(path)
    assert back["accuracy"].isna().sum() == 1 and back.loc[back["shot"] == 5, "note"].iloc[0].startswith("n/a")
    assert (back["object"] == "").all()
    np.testing.assert_allclose(back["accuracy"].to_numpy(), df["accuracy"].to_numpy())
    conf = {("m", "banana", 1): np.eye(3, dtype=int)}
    assert ex.load_confusions(ex.save_confusions(conf, tmp_path / "c.npz"))[("m", "banana", 1)].sum() == 3


def test_cli_rejects_unknown_experiment_and_runs_baselines(tmp_path, capsys):
    from cmtouch.data.tfrecord import write_episodes
    from cmtouch.evaluate import cli

    assert cli.main(["--experiment", "nope", "--objective", "raw", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "within" in err and "pose" in err
    assert cli.main(["--experiment", "within", "--objective", "bogus", "--out", str(tmp_path), "--data", "x"]) == 2
    assert "raw" in capsys.readouterr().err

    rng = np.random.default_rng(0)

    def episodes(n_per: int) -> list[dict]:
        out = []
        for c in range(10):
            for _ in range(n_per):
                out.append({
                    "camera": np.zeros((4, 64, 64, 3), np.uint8),
                    "shadowhand_motor/joints_pos": (rng.normal(size=(4, 24)) + c).astype(np.float32),
                    "shadowhand_motor/joints_vel": rng.normal(size=(4, 24)).astype(np.float32),
                    "shadowhand_motor/spatial_touch": rng.normal(size=(4, 15)).astype(np.float32),
                    "actions": np.zeros((4, 20), np.float32),
                    "object_id": c,
                })
        return out

    (tmp_path / "data" / "ycb").mkdir(parents=True)
    write_episodes(tmp_path / "data" / "ycb" / "ycb_train.tfrecord", episodes(3))
    write_episodes(tmp_path / "data" / "ycb" / "ycb_val.tfrecord", episodes(1))
    from cmtouch.report import fewshot_cli  # cmtouch fewshot: the run, then with --report its report

    rc = fewshot_cli.main(["--experiment", "within", "--dataset", "ycb", "--objective", "raw", "--objective", "random",
                           "--shots", "1", "3", "--seeds", "1", "--steps", "20", "--out", str(tmp_path / "out"),
                           "--data", str(tmp_path / "data"), "--report"])
    assert rc == 0
    res = ex.read_results(tmp_path / "out" / "within.csv")
    assert set(res["method"]) == {"raw", "random-frozen"} and (res["n_test"] == 10).all()
    assert (tmp_path / "out" / "report" / "fewshot_main.md").exists()


def test_the_experiment_table_gives_each_tasks_sets_rows_and_labels():
    from cmtouch.data.objects import YCB_NAMES, YCB_SET2

    obj, is_test, ori = np.repeat(np.arange(10), 2), np.tile([False, True], 10), np.tile([3, 7], 10)
    ycb = ex.EpisodePool("ycb", obj, is_test, ori)
    specs = ex.EXPERIMENT_SPECS
    assert tuple(specs) == ex.EXPERIMENTS == ("within", "unseen", "cross", "pose")
    [within] = specs["within"].tasks("ycb", "all", ycb)
    assert (within.source, within.target) == ("ycb:all", "ycb:all") and within.rows.tolist() == list(range(20))
    [unseen] = specs["unseen"].tasks("ycb", "set1", ycb)  # Set1 → Set2: only Set2's classes
    assert (unseen.source, unseen.target) == ("ycb:set1", "ycb:set2") and set(obj[unseen.rows]) == set(YCB_SET2)
    [cross] = specs["cross"].tasks("props", "all", ycb)
    assert (cross.source, cross.target, len(cross.rows)) == ("props:all", "ycb:all", 20)
    assert specs["cross"].target_dataset("props") == "ycb" and specs["unseen"].target_dataset("ycb") == "ycb"
    assert [s for s in ex.EXPERIMENTS if specs[s].transfers] == ["unseen", "cross"]  # the ~src variant's experiments
    pose = specs["pose"].tasks("ycb", "all", ycb)
    assert [t.object_name for t in pose] == list(YCB_NAMES[:10]) and all(t.labels is not None for t in pose)
    assert all(set(np.asarray(t.labels)[t.rows]) == {3, 7} and t.target == "ycb:pose" for t in pose)
    assert specs["pose"].blocks(["props"]) == ["ycb"] and specs["unseen"].blocks(["props", "ycb"]) == ["props", "ycb"]
    with pytest.raises(ValueError, match="unknown experiment 'nope'; valid: within, unseen, cross, pose"):
        ex.experiment_spec("nope")
