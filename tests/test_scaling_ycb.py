"""The scaling study's YCB arm: its runs, the pose-matched split, and notebooks 07 (YCB only) and 09 end to end."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from notebook_builders import run_notebooks_in_order

from cmtouch.evaluate import scaling_ycb as sy


def tiny_ycb(out: Path, classes: tuple[int, ...] = (0, 1, 2), poses: int = 3, train_per_pose: int = 2,
             length: int = 10) -> Path:
    """A YCB collection shaped like the small preset's: per object one test and ``train_per_pose`` train episodes a pose.

    Episode k of an object has pose k mod ``poses``; the first ``poses`` are held out (one a pose).
    """
    from cmtouch.data import layout
    from cmtouch.data import tfrecord as tfr
    from cmtouch.data.manifest import Manifest, ShardRecord, package_versions
    from cmtouch.data.synthetic import random_episode

    out.mkdir(parents=True, exist_ok=True)
    per_class, shards = poses * (1 + train_per_pose), {}
    for c in classes:
        for start, end in layout.shard_ranges(per_class, per_class, poses):
            name = layout.shard_name("ycb", c, start, end, test=end <= poses)
            eps = [random_episode(seed=layout.index_of("ycb", c, k), length=length, object_id=c,
                                  orientation_id=k % poses, episode_index=layout.index_of("ycb", c, k))
                   for k in range(start, end)]
            sha = tfr.write_episodes(out / name, eps)
            shards[name] = ShardRecord(name=name, class_id=c, start=start, end=end, sha256=sha,
                                       bytes=(out / name).stat().st_size, poses={-1: end - start})
    Manifest(identity={"dataset": "ycb", "test_per_class": poses, "policy": "random", "seed": 0}, env={},
             versions=package_versions(), config={}, requested={c: per_class for c in classes}, shards=shards,
             complete=True).write(out)
    return out


def test_the_arm_is_cmgen_on_ycb_only() -> None:
    runs = sy.ycb_runs([100, 101], 1600)
    assert [r.name for r in runs] == ["gen/ycb-seed100", "gen/ycb-seed101"]
    assert sy.final_methods(runs) == ["gen/ycb-seed100@1600", "gen/ycb-seed101@1600"]


def test_pose_matched_splits_test_episodes_by_the_poses_of_their_objects_training_shots() -> None:
    # Rows 0-3 train: object 0 in poses 5 and 6, object 1 in pose 5. Rows 4-8 test.
    object_id = np.array([0, 0, 1, 1, 0, 0, 1, 1, 0])
    orientation = np.array([5, 6, 5, 9, 5, 7, 5, 6, 6])
    train = np.array([0, 1, 2])  # row 3 (object 1, pose 9) is not among the shots
    test = np.array([4, 5, 6, 7, 8])
    correct = np.array([True, False, True, True, False])
    got = sy.pose_matched(test, correct, train, object_id, orientation)
    # matched: row 4 (0, 5) ✓, row 6 (1, 5) ✓, row 8 (0, 6) ✗; cross: row 5 (0, 7) ✗, row 7 (1, 6: object 0's pose) ✓
    assert got == dict(matched=pytest.approx(2 / 3), cross=0.5, n_matched=3.0, n_cross=2.0)
    none = sy.pose_matched(test, correct, np.array([3]), object_id, orientation)
    assert np.isnan(none["matched"]) and none["cross"] == pytest.approx(3 / 5)


def test_pose_split_uses_the_identity_cells_own_subsets(tmp_path: Path) -> None:
    from cmtouch.evaluate.features import raw_features
    from cmtouch.evaluate.fewshot import FewShotConfig
    from cmtouch.evaluate.run import load_pool

    tiny_ycb(tmp_path / "ycb")
    pool = load_pool(tmp_path, "ycb")
    assert sy.largest_shot(pool, sy.IDENTITY) == 6 and sy.largest_shot(pool, sy.POSE) == 2
    protocol = sy.fewshot_protocol(FewShotConfig(steps=10, lr=1e-3, batch_size=8, num_threads=1), [1, 6], 2)
    methods = {"raw": raw_features(pool.inputs)}
    split = sy.pose_split(pool, methods, protocol)
    plain = sy.identity(pool, methods, protocol).set_index(["shot", "seed"])["accuracy"]
    # The same cells as the identity score, and every pose seen once every training episode is a shot.
    assert split.set_index(["shot", "seed"])["accuracy"].to_dict() == pytest.approx(plain.to_dict())
    full = split[split["shot"] == 6]
    assert (full["n_cross"] == 0).all() and (full["n_matched"] == 9).all()
    one = split[split["shot"] == 1]
    assert ((one["n_matched"] == 3) & (one["n_cross"] == 6)).all()  # one shot: one of three poses an object


def test_task_cells_average_pose_over_objects() -> None:
    rows = [dict(method=m, shot=1, seed=0, object=o, accuracy=a, n_classes=60, n_test=60, task="pose")
            for m, base in (("raw", 0.2), ("gen/ycb-seed100@0", 0.1)) for o, a in (("a", base), ("b", base + 0.2))]
    cells = sy.task_cells(pd.DataFrame(rows), sy.POSE).set_index("method")
    assert cells.loc["raw", "accuracy"] == pytest.approx(0.3) and cells.loc["raw", "objects"] == 2
    assert cells.loc["gen/ycb-seed100@0", "pretrain_step"] == 0 and cells.loc["raw", "arm"] == "raw"


@pytest.mark.slow  # two papermill runs of tiny runs: ~2 min on 2 cores
def test_notebooks_07_and_09_run_the_ycb_arm_end_to_end_on_tiny_data(tmp_path: Path) -> None:
    tiny_ycb(tmp_path / "art" / "data" / "ycb")
    common = dict(artifacts_dir=str(tmp_path / "art"), out_dir=str(tmp_path / "fig"), keep_steps=[0, 2, 4],
                  seq_len=8, vision_steps=3, batch_size=2)
    runs = {"07_scaling_pretrain.ipynb": dict(common, objectives=[], seeds=[], control_seeds=[], steps=4,
                                              ycb_seeds=[100, 101], ycb_steps=4, ckpt_every=0),
            "09_scaling_ycb.ipynb": dict(common, seeds=[100, 101], steps=4, shots=[1, 2], fewshot_seeds=2,
                                         pose_shots=[1, 2], pose_seeds=2, classifier_steps=10, encoder_steps=4,
                                         encoder_batch_size=4, scratch_seeds=2, slope_min_step=1)}
    run_notebooks_in_order(runs, tmp_path)
    assert not (tmp_path / "art" / "data" / "props").exists()
    tables = tmp_path / "fig" / "tables"
    verdicts = (tables / "ycb_scaling_verdicts.md").read_text()
    assert "| identity | gen |" in verdicts and "| pose | gen |" in verdicts
    slopes = pd.read_csv(tables / "ycb_scaling_slopes.csv")
    assert set(slopes["task"]) == {"identity", "pose"} and np.isfinite(slopes["slope"]).all()
    assert set(slopes["shots"].astype(str)) == {"all", "1", "2"}
    runs_table = pd.read_csv(tables / "ycb_scaling_runs.csv")
    assert np.isfinite(runs_table[["accuracy", "delta0", "delta_raw"]].to_numpy()).all()
    ceiling = pd.read_csv(tables / "ycb_ceiling.csv")
    assert {"raw", sy.SCRATCH, sy.VISION, "gen/ycb-seed101@4"} <= set(ceiling["method"])
    assert np.isfinite(ceiling["accuracy"]).all() and (tables / "ycb_ceiling.md").is_file()
    assert ceiling[ceiling["method"] == sy.VISION]["shot"].tolist() == [1, 2, 6]
    for f in ("scaling_pretrain_loss.png", "ycb_scaling_accuracy_identity.png", "ycb_scaling_accuracy_pose.png",
              "ycb_scaling_slopes_identity.png", "ycb_scaling_slopes_pose.png"):
        assert (tmp_path / "fig" / f).is_file(), f
