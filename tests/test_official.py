"""The official preset's data path, on small files written in the release's schema and names."""

import numpy as np
import pytest

from cmtouch import pipeline
from cmtouch.data import schema, tfrecord
from cmtouch.data.official import link_release


def _write_release(d):
    rng = np.random.default_rng(0)
    classes = [4, 29, 8, 42]  # two of Set1, two of Set2
    files = {
        "cmtouch_touch_props_all_im64_train.tfrecords": (classes, 3, None),
        "cmtouch_touch_props_all_im64_val.tfrecords": (classes, 1, None),
        "cmtouch_touch_props_all_im64_train48.tfrecords": (classes, 1, None),  # a subset file: not linked
        "cmtouch_touch_objects_ycb_all_im64_train.tfrecords": ([0, 5], 3, 7),
        "cmtouch_touch_objects_ycb_all_im64_val.tfrecords": ([0, 5], 1, 7),
        "cmtouch_touch_objects_ycb_obj0_im64_train60.tfrecords": ([0], 1, 7),  # a pose file: not linked
    }
    for name, (ids, per_class, pose) in files.items():
        eps = [schema.random_episode(int(rng.integers(1 << 30)), 10, object_id=c, orientation_id=pose)
               for c in ids for _ in range(per_class)]
        tfrecord.write_episodes(d / name, eps)


def test_link_release_and_pretrain_and_evaluate(tmp_path):
    release = tmp_path / "release"
    release.mkdir()
    _write_release(release)
    root = tmp_path / "artifacts"
    linked = link_release(release, root / "data")
    assert sorted(p.name for p in linked["props"]) == [
        "cmtouch_touch_props_all_im64_train.tfrecords", "cmtouch_touch_props_all_im64_val.tfrecords"]
    assert len(linked["ycb"]) == 2 and all(p.is_symlink() for p in linked["ycb"])
    assert link_release(release, root / "data") == linked  # idempotent

    from cmtouch.evaluate.fewshot import FewShotConfig
    from cmtouch.evaluate.run import RunOptions, load_pool, run_experiment
    from cmtouch.train import PretrainConfig, load_train_episodes, pretrain

    pool = load_pool(root / "data", "props")
    assert int(np.sum(pool.is_test)) == 4 and len(pool.is_test) == 16  # val = held out; train48 not read
    train = load_train_episodes(root / "data" / "props")
    assert len(train) == 12  # the val file is never used for pretraining
    ckpt_dir = root / "pretrain" / "tcn" / "props-all"
    pretrain(PretrainConfig(objective="tcn", out_dir=str(ckpt_dir), steps=2, batch_size=2, seq_len=8,
                            vision_steps=4, ckpt_every=0, device="cpu", data_dir=str(root / "data" / "props")),
             progress=False)
    results, _ = run_experiment("within", ["tcn", "raw"], RunOptions(
        data=root / "data", checkpoints=root / "pretrain", out=root / "results", datasets=["props"], shots=[1],
        seeds=1, config=FewShotConfig(steps=5)))
    assert set(results["method"]) == {"tcn", "raw"} and results["accuracy"].notna().all()


def test_missing_release_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.delenv("CMTOUCH_OFFICIAL_DIR", raising=False)
    with pytest.raises(FileNotFoundError, match="CMTOUCH_OFFICIAL_DIR"):
        link_release(None, tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no full release file"):
        link_release(tmp_path / "empty", tmp_path / "out")


def test_official_preset_is_valid():
    names = [s.name for s in pipeline.load_preset("official")]
    assert names[0] == "01_official_data" and "02_pretraining-gen" in names and names[-1] == "05_radar_plots"
