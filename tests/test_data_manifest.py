"""Tests of cmtouch.data.manifest's in-memory counts (the files and their checks: test_reliability.py)."""

from __future__ import annotations

from cmtouch.data import layout
from cmtouch.data.manifest import Manifest, ShardRecord
from cmtouch.data.objects import NUM_POSES


def _manifest(dataset: str, counts: dict[int, int], shard_size: int = 25) -> Manifest:
    """A manifest of ``counts[c]`` episodes of each class c, in shards as the collector writes them."""
    shards = {}
    for c, count in counts.items():
        for start, end in layout.shard_ranges(count, shard_size):
            poses: dict[int, int] = {}
            for k in range(start, end):
                p = layout.pose_of(dataset, k)[0]
                poses[p] = poses.get(p, 0) + 1
            name = layout.shard_name(dataset, c, start, end)
            shards[name] = ShardRecord(name=name, class_id=c, start=start, end=end, sha256="", bytes=0, poses=poses)
    return Manifest(identity={"dataset": dataset, "test_per_class": 0, "policy": "random", "seed": 0}, env={},
                    versions={}, config={}, requested=dict(counts), shards=shards, complete=True)


def test_counts_per_pose_sums_the_classes_and_keeps_every_ycb_pose():
    m = _manifest("ycb", {2: 70, 7: 13})
    per_pose = m.counts_per_pose()
    assert list(per_pose) == list(range(NUM_POSES))  # every bin, in order, the empty ones too
    assert sum(per_pose.values()) == 83 == m.num_episodes()
    for p in range(NUM_POSES):
        assert per_pose[p] == sum(cells.get(p, 0) for cells in m.counts_per_class_pose().values())
        assert per_pose[p] == layout.cell_counts("ycb", 70)[p] + layout.cell_counts("ycb", 13)[p]
    assert min(per_pose.values()) == 1 and max(per_pose.values()) == 3


def test_counts_per_pose_of_props_is_one_bin():
    assert _manifest("props", {0: 5, 47: 3}).counts_per_pose() == {-1: 8}
    assert _manifest("props", {}).counts_per_pose() == {}
    assert _manifest("ycb", {}).counts_per_pose() == dict.fromkeys(range(NUM_POSES), 0)
