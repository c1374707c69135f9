"""Tests of cmtouch.data.layout: episode ids, YCB poses, shard names, the held-out rule."""

from __future__ import annotations

import numpy as np

from cmtouch.data import layout
from cmtouch.data.objects import NUM_CLASSES


def test_index_identity_round_trip_and_stability():
    for dataset in ("props", "ycb"):
        n = NUM_CLASSES[dataset]
        seen = set()
        for c in range(n):
            for k in range(130):
                i = layout.index_of(dataset, c, k)
                cls, pose, rep, kk = layout.identity_of(dataset, i)
                assert (cls, kk) == (c, k)
                assert (pose, rep) == layout.pose_of(dataset, k)
                seen.add(i)
        assert len(seen) == n * 130  # Unique ids.
    # The id does not depend on which classes were selected: it uses the full count.
    assert layout.index_of("props", 7, 3) == 3 * 48 + 7


def test_ycb_poses_spread_evenly_and_nest():
    poses = [layout.pose_of("ycb", k)[0] for k in range(60)]
    assert sorted(poses) == list(range(60))  # Every block of 60 visits every pose once.
    for n in (1, 7, 59, 60, 61, 130, 600):
        cells = layout.cell_counts("ycb", n)
        assert sum(cells.values()) == n
        assert max(cells.values()) - min(cells.values()) <= (0 if n % 60 == 0 else 1)
        # Counting the sequence directly agrees with the formula.
        direct = np.bincount([layout.pose_of("ycb", k)[0] for k in range(n)], minlength=60)
        assert [cells[p] for p in range(60)] == direct.tolist()
    # A partial block spreads over rotations rather than filling pose ids in order.
    first12 = {layout.pose_of("ycb", k)[0] // 5 for k in range(12)}
    assert len(first12) >= 8
    assert layout.cell_counts("ycb", 180) == {p: 3 for p in range(60)}


def test_shard_names_and_ranges():
    assert layout.shard_ranges(5, 2) == [(0, 2), (2, 4), (4, 5)]
    # Test episodes get shards of their own, named with a "test" token.
    assert layout.shard_ranges(7, 3, test_per_class=2) == [(0, 2), (2, 5), (5, 7)]
    test_name = layout.shard_name("props", 7, 0, 2, test=True)
    assert test_name.endswith("-test.tfrecord") and layout.parse_shard_name(test_name) == ("props", 7, 0, 2)
    name = layout.shard_name("props", 7, 0, 50)
    assert name == "props-c07-k0000000-0000050.tfrecord"
    assert layout.parse_shard_name(name) == ("props", 7, 0, 50)
    assert layout.parse_shard_name(".props-c07-k0000000-0000050.tfrecord.tmp-1-ab") is None


def test_held_out_rule_reads_the_test_token_and_the_release_val():
    assert layout.HELD_OUT_RE.search(layout.shard_name("ycb", 3, 0, 60, test=True))
    assert not layout.HELD_OUT_RE.search(layout.shard_name("ycb", 3, 60, 110))
    assert layout.HELD_OUT_RE.search("cmtouch_touch_props_all_im64_val.tfrecords")
    assert not layout.HELD_OUT_RE.search("cmtouch_touch_props_all_im64_train.tfrecords")
    assert not layout.HELD_OUT_RE.search("latest-props.tfrecord")
    assert layout.held_out_indices("props", [0, 5], 2) == {0: [0, 48], 5: [5, 53]}
