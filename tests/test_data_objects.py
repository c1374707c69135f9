"""Tests of cmtouch.data.objects: class counts, object sets, YCB names, the pose grid and pose id."""

from __future__ import annotations

import numpy as np
import pytest

from cmtouch.data import objects


def test_counts():
    assert objects.NUM_CLASSES == {"props": 48, "ycb": 10}
    assert objects.NUM_POSES == len(objects.YCB_ROTATIONS_DEG) * len(objects.YCB_TILTS_DEG) == 60


def test_props_sets_partition_the_48_classes():
    s1, s2 = objects.object_set("props", "set1"), objects.object_set("props", "set2")
    assert len(s1) == len(s2) == 24 and not set(s1) & set(s2)
    assert sorted(s1 + s2) == list(range(48)) == list(objects.object_set("props"))
    assert s1[:3] == (29, 4, 26) and s2[-2:] == (0, 44)  # SPEC §2 order.


def test_ycb_ids_follow_the_supplement_order():
    assert objects.YCB_NAMES == (
        "banana", "bleach", "cracker_box", "driller", "mug",
        "mustard_bottle", "pitcher", "potted_meat", "scissors", "sugar_box",
    )
    assert [objects.YCB_NAMES[i] for i in objects.YCB_SET1] == ["banana", "bleach", "cracker_box", "driller", "mug"]
    assert set(objects.YCB_SET1) | set(objects.YCB_SET2) == set(range(10))
    assert not set(objects.YCB_SET1) & set(objects.YCB_SET2)


def test_ycb_sets_and_names():
    assert objects.object_set("ycb", "set1") == (0, 1, 2, 3, 4)
    assert objects.object_set("ycb", "set2") == (5, 6, 7, 8, 9)
    set1_names = {"banana", "bleach", "cracker box", "driller", "mug"}  # SPEC §2 words.
    assert {objects.ycb_object_id(n) for n in set1_names} == set(objects.YCB_SET1)
    set2_names = {"mustard bottle", "pitcher", "potted meat", "scissors", "sugar box"}
    assert {objects.ycb_object_id(n) for n in set2_names} == set(objects.YCB_SET2)
    assert objects.ycb_object_id("021_bleach_cleanser") == 1
    assert objects.ycb_object_id("035_power_drill") == 3
    assert objects.ycb_object_id("power_drill") == 3
    assert objects.ycb_object_id("Potted-Meat-Can") == 7
    assert objects.ycb_object_id("MUG") == 4
    assert objects.ycb_object_id(9) == 9
    assert objects.ycb_object_id(np.int64(9)) == 9
    with pytest.raises(ValueError, match="unknown YCB object 'apple'"):
        objects.ycb_object_id("apple")
    with pytest.raises(ValueError, match="outside 0..9"):
        objects.ycb_object_id(10)
    with pytest.raises(ValueError, match="unknown object set"):
        objects.object_set("ycb", "set3")
    with pytest.raises(ValueError, match="unknown dataset"):
        objects.object_set("shapes")
    assert objects.complement_set("set1") == "set2"
    assert objects.complement_set("set2") == "set1"


@pytest.mark.parametrize("bad", [-1, 10, "spoon", "", 2.0, True, None])
def test_bad_object_names_raise(bad):
    with pytest.raises(ValueError):
        objects.ycb_object_id(bad)


def test_pose_id_round_trip_and_formula():
    seen = set()
    for pid in range(objects.NUM_POSES):
        rot, tilt = objects.pose_angles(pid)
        assert pid == objects.YCB_ROTATIONS_DEG.index(rot) * 5 + objects.YCB_TILTS_DEG.index(tilt)
        assert objects.pose_id(rot, tilt) == pid
        assert objects.pose_id(float(rot), float(tilt)) == pid
        seen.add((rot, tilt))
    assert len(seen) == 60
    assert objects.pose_angles(0) == (-150, -30)
    assert objects.pose_angles(27) == (0, 0)
    assert objects.pose_angles(59) == (180, 30)
    assert objects.pose_angles(np.int64(59)) == (180, 30)


def test_pose_id_reads_rotations_modulo_360():
    # -180° is the grid's 180° (rotation index 11); 390° is 30°: the same rotations.
    assert objects.pose_id(-150, -30) == 0
    assert objects.pose_id(-150, 30) == 4
    assert objects.pose_id(0, 0) == 5 * 5 + 2
    assert objects.pose_id(180, 30) == objects.pose_id(-180, 30) == 59
    assert objects.pose_id(390, 15) == objects.pose_id(30, 15)


def test_bad_angles_and_pose_ids_raise():
    with pytest.raises(ValueError, match="rotation 45"):
        objects.pose_id(45, 0)
    with pytest.raises(ValueError, match="tilt 10"):
        objects.pose_id(0, 10)
    for bad in (-1, 60, 1.5, "3", True):
        with pytest.raises(ValueError):
            objects.pose_angles(bad)
    with pytest.raises(ValueError, match="pose id 60"):
        objects.pose_angles(60)
