"""The compute curve's feature-space panels: the untrained and the final encoder of one objective."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from cmtouch.data.synthetic import synthetic_paired_episodes
from cmtouch.data.tfrecord import write_episodes
from cmtouch.evaluate import compute_curve as cc
from cmtouch.pretrain_plan import run_dir
from cmtouch.train import PretrainConfig, pretrain


def test_tsne_panels_are_the_step0_and_final_features_of_the_test_episodes(tmp_path: Path) -> None:
    episodes = synthetic_paired_episodes(12, 8, seed=0)  # stored frames are 64 px
    (tmp_path / "data" / "props").mkdir(parents=True)
    write_episodes(tmp_path / "data" / "props" / "props_train.tfrecord", episodes[:8])
    write_episodes(tmp_path / "data" / "props" / "props_val.tfrecord", episodes[8:])  # the held-out episodes
    cfg = PretrainConfig(objective="cmc", out_dir=str(run_dir(tmp_path / "pretrain", "cmc", "props", "all")), steps=2,
                         batch_size=2, seq_len=8, vision_steps=3, ckpt_every=0, keep_steps=(0,), latent_dim=16,
                         vision_channels=(4,), touch_hidden=(16,), head_hidden=8, image_size=16, lr=1e-3)
    pretrain(cfg, synthetic_paired_episodes(8, 8, seed=0, image_size=16), progress=False)  # a small vision net
    inputs = cc.CurveInputs(tmp_path / "data", tmp_path / "pretrain", tmp_path / "features")
    panels, labels = cc.tsne_panels(inputs, "cmc", "props", pooling="last")
    assert list(panels) == ["random encoder (step 0 of cmc)", "cmc, final checkpoint"]
    assert labels.tolist() == [int(e["object_id"]) for e in episodes[8:]]
    untrained, final = panels.values()
    assert untrained.shape == final.shape == (4, 16) and not np.allclose(untrained, final)


def test_a_curve_that_reads_the_within_cells_equals_one_that_refits_them(tmp_path: Path, monkeypatch) -> None:
    from cmtouch.evaluate import fewshot as FS
    from cmtouch.evaluate import run
    from cmtouch.evaluate.fewshot import FewShotConfig
    from cmtouch.evaluate.tasks import Protocol

    episodes = synthetic_paired_episodes(18, 8, seed=0, num_classes=3)
    (tmp_path / "data" / "props").mkdir(parents=True)
    write_episodes(tmp_path / "data" / "props" / "props_train.tfrecord", episodes[:12])
    write_episodes(tmp_path / "data" / "props" / "props_val.tfrecord", episodes[12:])
    cfg = PretrainConfig(objective="cmc", out_dir=str(run_dir(tmp_path / "pretrain", "cmc", "props", "all")), steps=2,
                         batch_size=2, seq_len=8, vision_steps=3, ckpt_every=0, keep_steps=(0,), latent_dim=16,
                         vision_channels=(4,), touch_hidden=(16,), head_hidden=8, image_size=16, lr=1e-3)
    pretrain(cfg, synthetic_paired_episodes(6, 8, seed=1, image_size=16), progress=False)
    config = FewShotConfig(hidden=(16,), lr=3e-3, steps=20, batch_size=4, eval_every=5, patience=2, pooling="mean")
    run.run_experiment("within", ["cmc", "random"], run.RunOptions(
        data=tmp_path / "data", checkpoints=tmp_path / "pretrain", out=tmp_path / "results", datasets=["props"],
        shots=[1, 2], seeds=2, config=config, cache=tmp_path / "features"))  # final = cmc, step 0 = random
    fitted: list[int] = []
    many = FS.fewshot_frozen_many
    monkeypatch.setattr(FS, "fewshot_frozen_many", lambda tasks, **k: fitted.append(len(tasks)) or many(tasks, **k))
    inputs = cc.CurveInputs(tmp_path / "data", tmp_path / "pretrain", tmp_path / "features")
    protocol = Protocol(shots=[1, 2], seeds=2, config=config)  # the within run's
    refit = cc.curve_results(inputs, ["cmc"], protocol=protocol, datasets=["props"])
    read = cc.curve_results(inputs, ["cmc"], protocol=protocol, datasets=["props"],
                            within=tmp_path / "results" / "within.csv")
    assert fitted == [2 * 2 * 2, 0]  # two checkpoints × two shots × two seeds refitted, then none
    pd.testing.assert_frame_equal(read, refit)
    assert sorted(set(refit["pretrain_step"])) == [0, 2] and refit["accuracy"].notna().all()
