"""Tests of cmtouch.data.splits: (object, pose) cells, splits, N-shot subsets, release names."""

from __future__ import annotations

import numpy as np
import pytest

from cmtouch.data import splits


def test_pose_cell_labels():
    labels = splits.pose_cell_labels([0, 2, 9], [0, 59, 7])
    assert labels.tolist() == [0, 2 * 60 + 59, 9 * 60 + 7]


def _labels(n_classes=6, per_class=20, seed=0):
    rng = np.random.default_rng(seed)
    labels = np.repeat(np.arange(n_classes), per_class)
    return rng.permutation(labels)


def test_train_test_split_is_fixed_per_class_disjoint_and_deterministic():
    labels = _labels()
    split = splits.train_test_split(labels, 4, seed=7)
    assert not set(split.test) & set(split.train)
    assert sorted(np.concatenate([split.train, split.test])) == list(range(labels.size))
    assert np.bincount(labels[split.test]).tolist() == [4] * 6
    again = splits.train_test_split(labels, 4, seed=7)
    assert np.array_equal(split.test, again.test) and np.array_equal(split.train, again.train)
    assert not np.array_equal(split.test, splits.train_test_split(labels, 4, seed=8).test)


def test_split_depends_on_episode_ids_not_input_order():
    labels = _labels()
    ids = np.arange(100, 100 + labels.size)
    order = np.random.default_rng(3).permutation(labels.size)
    a = splits.train_test_split(labels, 3, seed=1, episode_ids=ids)
    b = splits.train_test_split(labels[order], 3, seed=1, episode_ids=ids[order])
    assert np.array_equal(a.test, b.test)
    # A class's draw ignores which other classes exist.
    keep = labels != 0
    c = splits.train_test_split(labels[keep], 3, seed=1, episode_ids=ids[keep])
    assert set(c.test) == set(a.test) - set(ids[labels == 0])


def test_split_errors():
    with pytest.raises(ValueError, match="class 1 has 3 episodes"):
        splits.train_test_split([0, 0, 0, 0, 1, 1, 1], 3, seed=0)
    with pytest.raises(ValueError, match="duplicates"):
        splits.train_test_split([0, 0], 0, seed=0, episode_ids=[1, 1])
    with pytest.raises(ValueError, match="seed must be >= 0"):
        splits.train_test_split([0, 0], 1, seed=-1)


def test_nshot_subsets_nested_balanced_disjoint_from_test():
    labels = _labels(per_class=30)
    split = splits.train_test_split(labels, 5, seed=0)
    shots = (1, 3, 5, 10, 25)
    subsets = splits.nshot_subsets(labels, shots, seed=11, pool=split.train)
    assert sorted(subsets) == list(shots)
    prev = set()
    for k in shots:
        ids = subsets[k]
        assert np.bincount(labels[ids], minlength=6).tolist() == [k] * 6  # Class-balanced.
        assert not set(ids) & set(split.test)  # Never a test episode.
        assert prev <= set(ids)  # Nested.
        prev = set(ids)
    # Deterministic per seed, independent of the other shot counts asked for.
    assert np.array_equal(splits.nshot_subsets(labels, [10], seed=11, pool=split.train)[10], subsets[10])
    other = splits.nshot_subsets(labels, shots, seed=12, pool=split.train)
    assert not np.array_equal(other[5], subsets[5])
    with pytest.raises(ValueError, match="26 shots requested"):
        splits.nshot_subsets(labels, [26], seed=0, pool=split.train)
    with pytest.raises(ValueError, match="shots must be >= 1"):
        splits.nshot_subsets(labels, [0], seed=0)


def test_pose_shots_are_per_object_pose_cell():
    rng = np.random.default_rng(5)
    objects = np.repeat([1, 4], 60 * 4)
    poses = np.tile(np.repeat(np.arange(60), 4), 2)
    order = rng.permutation(objects.size)
    cells = splits.pose_cell_labels(objects[order], poses[order])
    split = splits.train_test_split(cells, 1, seed=0)
    sub = splits.nshot_subsets(cells, (1, 2), seed=0, pool=split.train)
    assert np.unique(cells[sub[2]], return_counts=True)[1].tolist() == [2] * 120


@pytest.mark.parametrize(
    "name,expected",
    [
        ("cmtouch_touch_props_all_im64_train48.tfrecords", ("props", "object", None, "train", 48, 48, 1)),
        ("/data/cmtouch_touch_props_all_im64_train4800.tfrecords", ("props", "object", None, "train", 48, 4800, 100)),
        ("cmtouch_touch_props_all_im64_train.tfrecords", ("props", "object", None, "train", 48, None, None)),
        ("cmtouch_touch_props_all_im64_val.tfrecords", ("props", "object", None, "val", 48, None, None)),
        ("cmtouch_touch_objects_ycb_all_im64_train250.tfrecords", ("ycb", "object", None, "train", 10, 250, 25)),
        ("objects_ycb_obj3_im64_train600", ("ycb", "pose", 3, "train", 60, 600, 10)),
        ("cmtouch_touch_objects_ycb_obj9_im64_val.tfrecords", ("ycb", "pose", 9, "val", 60, None, None)),
    ],
)
def test_parse_release_name(name, expected):
    r = splits.parse_release_name(name)
    assert (r.dataset, r.task, r.object_index, r.split, r.num_classes, r.num_episodes, r.shots) == expected
    assert r.image_size == 64


@pytest.mark.parametrize(
    "name,match",
    [
        ("shard-00000.tfrecord", "not a release file name"),
        ("cmtouch_touch_props_all_im64_train49.tfrecords", "not a positive multiple of 48"),
        ("cmtouch_touch_props_obj3_im64_train60.tfrecords", "YCB objects 0..9 only"),
        ("cmtouch_touch_objects_ycb_obj10_im64_train60.tfrecords", "YCB objects 0..9 only"),
        ("cmtouch_touch_props_all_im64_val48.tfrecords", "not a positive multiple"),
    ],
)
def test_parse_release_name_errors(name, match):
    with pytest.raises(ValueError, match=match):
        splits.parse_release_name(name)
