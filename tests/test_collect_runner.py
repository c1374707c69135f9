"""Collection configuration, determinism, growth, refusal and instability handling.

Tiny collections (props, 8-step episodes, no frames unless stated) keep this
file fast; the YCB layout is tested as pure functions in test_data_layout.py
(building YCB scenes needs their collision parts, minutes on a cold cache).
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from cmtouch.collect import config as cfg
from cmtouch.collect.config import CollectConfig
from cmtouch.collect.runner import (
    CollectError,
    EpisodeWorker,
    collect,
    collection_episode_seeds,
    shard_paths,
)
from cmtouch.data import layout, schema
from cmtouch.data.manifest import ConfigMismatchError, Manifest, ManifestError
from cmtouch.data.tfrecord import read_episodes

TINY = {"dataset": "props", "per_class": 2, "classes": (0, 5, 7), "episode_steps": 8, "render": False,
        "test_per_class": 1}


def _shas(d: str) -> dict[str, str]:
    return {os.path.basename(p): hashlib.sha256(Path(p).read_bytes()).hexdigest()
            for p in sorted(glob.glob(os.path.join(d, "*.tfrecord")))}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> str:
    """The TINY collection, one worker (in process)."""
    d = str(tmp_path_factory.mktemp("ref"))
    collect(CollectConfig(**TINY, workers=1), d, progress=False)
    return d


# -- configuration ---------------------------------------------------------------


def test_parse_classes_and_config_errors():
    assert cfg.parse_classes("ycb", "mug, banana,2") == (0, 2, 4)
    assert cfg.parse_classes("ycb", "set2") == (5, 6, 7, 8, 9)
    assert cfg.parse_classes("props", "7,0,7") == (0, 7)
    assert cfg.parse_classes("props", None) is None
    with pytest.raises(ValueError, match="48"):
        cfg.parse_classes("props", "48")
    with pytest.raises(ValueError, match="unknown YCB object"):
        cfg.parse_classes("ycb", "teapot")
    with pytest.raises(ValueError, match="props class"):
        cfg.parse_classes("props", "cube")
    with pytest.raises(ValueError, match="ycb dataset only"):
        CollectConfig(dataset="props", per_pose=2)
    with pytest.raises(ValueError, match="disagree"):
        CollectConfig(dataset="ycb", per_class=100, per_pose=2)
    with pytest.raises(ValueError, match="test_per_class"):
        CollectConfig(dataset="props", per_class=5)  # Default test split is 20 per class.
    with pytest.raises(ValueError, match="executor"):
        CollectConfig(dataset="props", per_class=30, executor="slurm")
    with pytest.raises(ValueError, match="per_class"):
        CollectConfig(dataset="props")
    with pytest.raises(ValueError, match="workers"):
        CollectConfig(dataset="props", per_class=30, workers=0)
    # per_pose M is exactly per_class 60·M.
    assert CollectConfig(dataset="ycb", per_pose=3).count_per_class == 180


def test_episode_seeds():
    a = collection_episode_seeds("props", 0, 10)
    assert a == collection_episode_seeds("props", 0, 10)
    assert len({a, collection_episode_seeds("props", 0, 10, 1), collection_episode_seeds("props", 1, 10),
                collection_episode_seeds("ycb", 0, 10), collection_episode_seeds("props", 0, 11)}) == 5


# -- collection ------------------------------------------------------------------


@pytest.mark.slow  # a two-worker collection (~7 s)
def test_same_shards_for_one_and_two_workers(reference, tmp_path):
    collect(CollectConfig(**TINY, workers=2), tmp_path, progress=False)
    ref = _shas(reference)
    assert len(ref) == 6  # per class: one test shard (k = 0), one train shard (k = 1)
    assert sum(name.endswith("-test.tfrecord") for name in ref) == 3
    assert _shas(str(tmp_path)) == ref


def test_episode_contents_follow_spec(reference):
    m = Manifest.load(reference)
    eps = read_episodes(shard_paths(reference, m), check_dims=False)
    assert [(e["object_id"], e["episode_index"]) for e in eps] == [(0, 0), (0, 48), (5, 5), (5, 53), (7, 7), (7, 55)]
    for e in eps:
        assert e[schema.ACTIONS].shape == (8, 20) and e[schema.JOINTS_POS].shape == (8, 24)
        assert e[schema.SPATIAL_TOUCH_GRID].shape == (8, 240) and e[schema.CONTACTS].shape == (8, 5)
        assert e[schema.CAMERA].shape == (8, 1, 1, 3)  # No-render placeholder.
        assert e["orientation_id"] == -1
        # The 15 touch numbers are the abs-sum of the raw grid (5 × 16 taxels × 3).
        grid = e[schema.SPATIAL_TOUCH_GRID].reshape(8, 5, 16, 3)
        np.testing.assert_allclose(np.abs(grid).sum(2).reshape(8, 15), e[schema.SPATIAL_TOUCH], rtol=1e-5, atol=1e-6)
    # SPEC §7: o_t is the observation before a_t; replay the first episode by hand.
    from cmtouch.collect.policies import make_policy
    from cmtouch.collect.runner import make_env_config
    from cmtouch.sim.env import TouchEnv

    config = CollectConfig(**TINY)
    env = TouchEnv(make_env_config(config))
    pol = make_policy(m.identity["policy"])
    env_seed, pol_seed = collection_episode_seeds("props", 0, 0)
    ts = env.reset_to(env_seed, 0)
    pol.reset(pol_seed)
    for t in range(8):
        np.testing.assert_array_equal(eps[0][schema.JOINTS_POS][t], ts.observation[schema.JOINTS_POS])
        a = np.clip(pol(ts), -2.0, 2.0)
        np.testing.assert_array_equal(eps[0][schema.ACTIONS][t], a.astype(np.float32))
        ts = env.step(a)
    assert ts.last()
    env.close()


def test_manifest_records_counts_hashes_and_split(reference):
    data = json.loads(Path(reference, "manifest.json").read_text())
    assert data["complete"] is True
    assert data["counts"] == {"episodes": 6, "per_class": {"0": 2, "5": 2, "7": 2},
                              "per_class_pose": {"0": {"-1": 2}, "5": {"-1": 2}, "7": {"-1": 2}}}
    assert data["test_split"]["episode_indices"] == {"0": [0], "5": [5], "7": [7]}
    assert {"python", "numpy", "mujoco", "torch", "cmtouch"} <= set(data["versions"])
    assert data["identity"]["seed"] == 0 and data["seeds"]["root"] == 0
    assert data["instability"]["unstable_attempts"] == 0
    for name, shard in data["shards"].items():
        path = os.path.join(reference, name)
        assert hashlib.sha256(Path(path).read_bytes()).hexdigest() == shard["sha256"]
        # One test shard (k = 0) and one train shard (k = 1) per class.
        assert shard["count"] == 1 and shard["steps"] == 8
        assert name.endswith("-test.tfrecord") == (shard["start"] == 0)
    m = Manifest.load(reference)
    assert m.episode_indices(5) == [5, 53]


def test_class_subset_is_a_view_of_the_collection(reference, tmp_path):
    collect(CollectConfig(**{**TINY, "classes": (5,)}, workers=1), tmp_path, progress=False)
    assert _shas(str(tmp_path)) == {k: v for k, v in _shas(reference).items() if "-c05-" in k}


def test_growing_the_count_adds_episodes(tmp_path):
    base = dict(TINY, classes=(5,), shard_size=2, workers=1)
    small = tmp_path / "grow"
    collect(CollectConfig(**{**base, "per_class": 3}), small, progress=False)
    # k = 0 is the test shard; train shards of 2 follow.
    assert sorted(_shas(str(small))) == ["props-c05-k0000000-0000001-test.tfrecord",
                                         "props-c05-k0000001-0000003.tfrecord"]
    kept = small / "props-c05-k0000001-0000003.tfrecord"
    stat = os.stat(kept)
    m = collect(CollectConfig(**{**base, "per_class": 5}), small, progress=False)
    assert os.stat(kept).st_mtime_ns == stat.st_mtime_ns and os.stat(kept).st_ino == stat.st_ino  # Untouched.
    fresh = tmp_path / "fresh"
    collect(CollectConfig(**{**base, "per_class": 5}), fresh, progress=False)
    assert _shas(str(small)) == _shas(str(fresh))  # The partial shard was superseded, same bytes.
    assert m.counts_per_class() == {5: 5} and m.complete
    # A smaller request keeps what is there.
    m = collect(CollectConfig(**{**base, "per_class": 2}), small, progress=False)
    assert m.counts_per_class() == {5: 5} and _shas(str(small)) == _shas(str(fresh))


def test_other_config_is_refused_and_nothing_changes(reference):
    before = _shas(reference), Path(reference, "manifest.json").read_text()
    for change, field in (({"seed": 1}, "seed"), ({"policy": "random"}, "policy"), ({"episode_steps": 9}, "episode_steps"),
                          ({"render_samples": 4}, "render_samples")):
        with pytest.raises(ConfigMismatchError, match=field):
            collect(CollectConfig(**{**TINY, **change}, workers=1), reference, progress=False)
    assert (_shas(reference), Path(reference, "manifest.json").read_text()) == before


def test_foreign_or_modified_directories_are_refused(reference, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(CollectError, match="not a collection directory"):
        collect(CollectConfig(**TINY, workers=1), foreign, progress=False)
    assert os.listdir(foreign) == ["notes.txt"] and (foreign / "notes.txt").read_text() == "mine"
    # A listed shard whose bytes changed is reported, not silently rewritten.
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(reference, copy)
    shard = min(glob.glob(str(copy / "*.tfrecord")))
    with open(shard, "r+b") as f:
        f.seek(100)
        f.write(b"\xff")
    with pytest.raises(ManifestError, match="sha256"):
        collect(CollectConfig(**TINY, workers=1), copy, progress=False)


def test_rerun_cleans_crash_leftovers(reference, tmp_path):
    import shutil

    d = tmp_path / "crash"
    shutil.copytree(reference, d)
    m = Manifest.load(d)
    # As a kill leaves them: a temporary file, and a shard renamed but not yet listed.
    (d / ".props-c07-k0000001-0000002.tfrecord.tmp-123-abcd1234").write_bytes(b"partial")
    del m.shards["props-c07-k0000001-0000002.tfrecord"]
    m.write(d)
    collect(CollectConfig(**TINY, workers=1), d, progress=False)
    assert sorted(os.listdir(d)) == sorted(os.listdir(reference))
    assert _shas(str(d)) == _shas(reference)


def test_render_records_frames(tmp_path):
    m = collect(CollectConfig(dataset="props", per_class=2, classes=(3,), episode_steps=3, render=True,
                              test_per_class=1, workers=1), tmp_path, progress=False)
    eps = read_episodes(shard_paths(tmp_path, m))  # Full contract check, frames included.
    assert len(eps) == 2
    cam = eps[0][schema.CAMERA]
    assert cam.shape == (3, 64, 64, 3) and cam.dtype == np.uint8 and cam.std() > 1.0
    assert not np.array_equal(eps[0][schema.CAMERA], eps[1][schema.CAMERA])  # Placements differ.


# -- instability ------------------------------------------------------------------


class _DivergingPolicy:
    """Stands in for diverging physics: raises the env's error on chosen seeds."""

    name = "test-diverge"

    def __init__(self, always: bool = False):
        from cmtouch.collect.policies import RandomPolicy

        self.inner = RandomPolicy(scale=0.5)
        self.always = always

    def reset(self, seed: int) -> None:
        self.seed = seed
        self.inner.reset(seed)

    def __call__(self, ts):
        from cmtouch.sim.env import SimulationUnstableError

        if self.always or self.seed % 3 == 0:
            raise SimulationUnstableError("test divergence")
        return self.inner(ts)


def test_unstable_episodes_are_retried_and_counted(tmp_path):
    from cmtouch.collect.policies import register_policy

    register_policy("test-diverge", _DivergingPolicy)
    register_policy("test-diverge-always", lambda: _DivergingPolicy(always=True))
    classes, n = (0, 1, 2, 3), 4
    m = collect(CollectConfig(dataset="props", per_class=n, classes=classes, episode_steps=4, render=False,
                              test_per_class=1, workers=1, policy="test-diverge", max_attempts=8),
                tmp_path / "retry", progress=False)
    # Expected attempts from the seed rule alone.
    expected = {}
    for c in classes:
        for k in range(n):
            i = layout.index_of("props", c, k)
            a = 0
            while collection_episode_seeds("props", 0, i, a)[1] % 3 == 0:
                a += 1
            if a:
                expected[i] = a + 1
    assert expected, "the seed rule should make some episode diverge"
    inst = m.instability()
    assert inst["unstable_attempts"] == sum(a - 1 for a in expected.values())
    assert {int(k): v for k, v in inst["retried"].items()} == expected
    assert m.num_episodes() == len(classes) * n  # Nothing dropped.
    with pytest.raises(CollectError, match="diverged in all 2 attempts"):
        collect(CollectConfig(dataset="props", per_class=2, classes=(0,), episode_steps=4, render=False,
                              test_per_class=1, workers=1, policy="test-diverge-always", max_attempts=2),
                tmp_path / "fail", progress=False)
    assert not glob.glob(str(tmp_path / "fail" / "*.tfrecord*")) and not glob.glob(str(tmp_path / "fail" / ".*.tmp-*"))


def test_worker_episode_is_independent_of_history():
    config = CollectConfig(**TINY)
    a = EpisodeWorker(config, "scripted")
    b = EpisodeWorker(config, "scripted")
    first = a.episode(7, 1)[0]
    for c, k in ((0, 0), (5, 1), (3, 0), (1, 0), (2, 0), (4, 0)):  # Also evicts class 7's env.
        b.episode(c, k)
    again = b.episode(7, 1)[0]
    for key in first:
        np.testing.assert_array_equal(np.asarray(first[key]), np.asarray(again[key]), err_msg=key)
    a.close()
    b.close()


# -- Ray (only where it is installed) -----------------------------------------------


@pytest.mark.slow  # starts a local Ray cluster when ray is installed (~11 s)
def test_ray_executor_matches_local(reference, tmp_path, one_ray_at_a_time):
    pytest.importorskip("ray")
    collect(CollectConfig(**TINY, workers=2, executor="ray"), tmp_path, progress=False)
    assert _shas(str(tmp_path)) == _shas(reference)
