"""The objects of the two datasets: class counts, object sets, YCB names and the YCB pose grid.

A leaf (no cmtouch imports), so every layer — the simulator included — reads
these facts from here.

- Props: 48 classes (ids 0…47); Set1 and Set2 are the supplement's two
  halves of 24.
- YCB: 10 objects, ids 0…9 in the supplement's alphabetical order, so Set1
  is ids 0–4 and Set2 ids 5–9.
- YCB poses (SPEC §7): 12 rotations about the vertical (−150…180° in steps
  of 30°) × 5 tilts (−30…30° in steps of 15°); pose id = rotation index × 5
  + tilt index, 0…59.
"""

from __future__ import annotations

import re

import numpy as np

# --------------------------------------------------------------------------
# Classes and object sets.

NUM_PROPS_CLASSES = 48
PROPS_SET1: tuple[int, ...] = (
    29, 4, 26, 30, 32, 37, 34, 40, 7, 10, 11, 31, 33, 27, 47, 2, 46, 18, 15, 28, 22, 16, 41, 20,
)  # fmt: skip
PROPS_SET2: tuple[int, ...] = (
    42, 8, 13, 25, 5, 17, 35, 14, 38, 1, 12, 43, 24, 6, 23, 36, 21, 19, 9, 39, 45, 3, 0, 44,
)  # fmt: skip

YCB_NAMES: tuple[str, ...] = (
    "banana",
    "bleach",
    "cracker_box",
    "driller",
    "mug",
    "mustard_bottle",
    "pitcher",
    "potted_meat",
    "scissors",
    "sugar_box",
)
NUM_YCB_CLASSES = len(YCB_NAMES)
YCB_SET1: tuple[int, ...] = (0, 1, 2, 3, 4)
YCB_SET2: tuple[int, ...] = (5, 6, 7, 8, 9)

#: Each dataset's full class count.
NUM_CLASSES: dict[str, int] = {"props": NUM_PROPS_CLASSES, "ycb": NUM_YCB_CLASSES}

OBJECT_SETS: dict[str, dict[str, tuple[int, ...]]] = {
    "props": {"all": tuple(range(NUM_PROPS_CLASSES)), "set1": PROPS_SET1, "set2": PROPS_SET2},
    "ycb": {"all": tuple(range(NUM_YCB_CLASSES)), "set1": YCB_SET1, "set2": YCB_SET2},
}

# Other spellings (the YCB catalogue's names, the SPEC's words) → our names.
_YCB_ALIASES: dict[str, str] = {
    "bleach_cleanser": "bleach",
    "power_drill": "driller",
    "drill": "driller",
    "pitcher_base": "pitcher",
    "potted_meat_can": "potted_meat",
}


def ycb_object_id(name: str | int) -> int:
    """Maps a YCB object name (or id) to our id 0…9.

    Accepts our names (``"banana"``), YCB catalogue names with or without the
    number prefix (``"021_bleach_cleanser"``, ``"power_drill"``), spaces or
    hyphens for underscores, any case, and ints.

    Args:
      name: the name or id.

    Returns:
      The id.

    Raises:
      ValueError: unknown name, id out of range, or neither a name nor an int.
    """
    if isinstance(name, (bool, np.bool_)):
        raise ValueError(f"YCB object id must be an int or a name, got {name!r}")
    if isinstance(name, (int, np.integer)):
        if not 0 <= int(name) < NUM_YCB_CLASSES:
            raise ValueError(f"YCB object id {name} outside 0..{NUM_YCB_CLASSES - 1}")
        return int(name)
    if not isinstance(name, str):
        raise ValueError(f"YCB object must be an int id or a name, got {type(name).__name__}")
    key = re.sub(r"[\s\-]+", "_", name.strip().lower())
    key = re.sub(r"^\d+_", "", key)
    key = _YCB_ALIASES.get(key, key)
    if key not in YCB_NAMES:
        raise ValueError(f"unknown YCB object {name!r}; known: {list(YCB_NAMES)}")
    return YCB_NAMES.index(key)


def object_set(dataset: str, name: str = "all") -> tuple[int, ...]:
    """Class ids of an object set.

    Args:
      dataset: "props" or "ycb".
      name: "all", "set1" or "set2".

    Returns:
      The class ids, in the SPEC's order.

    Raises:
      ValueError: unknown dataset or set.
    """
    if dataset not in OBJECT_SETS:
        raise ValueError(f"unknown dataset {dataset!r}; valid: {list(OBJECT_SETS)}")
    if name not in OBJECT_SETS[dataset]:
        raise ValueError(f"unknown object set {name!r}; valid: {list(OBJECT_SETS[dataset])}")
    return OBJECT_SETS[dataset][name]


def complement_set(name: str) -> str:
    """The other half of the unseen-object split ("set1" ↔ "set2")."""
    pairs = {"set1": "set2", "set2": "set1"}
    if name not in pairs:
        raise ValueError(f"{name!r} has no complement; valid: {list(pairs)}")
    return pairs[name]


# --------------------------------------------------------------------------
# YCB poses.

YCB_ROTATIONS_DEG: tuple[int, ...] = (-150, -120, -90, -60, -30, 0, 30, 60, 90, 120, 150, 180)
YCB_TILTS_DEG: tuple[int, ...] = (-30, -15, 0, 15, 30)
NUM_POSES = len(YCB_ROTATIONS_DEG) * len(YCB_TILTS_DEG)  # 60


def pose_id(rotation_deg: float, tilt_deg: float) -> int:
    """Pose id of a (rotation about the vertical, tilt) pair.

    Args:
      rotation_deg: one of :data:`YCB_ROTATIONS_DEG`, modulo 360 (−180 is
        180, 390 is 30: the same rotation).
      tilt_deg: one of :data:`YCB_TILTS_DEG`.

    Returns:
      rotation index × 5 + tilt index, in 0…59.

    Raises:
      ValueError: not one of the grid's angles.
    """
    # Wrap the difference to [-180, 180) so that -180 matches 180 and 390 matches 30.
    rot = [i for i, r in enumerate(YCB_ROTATIONS_DEG) if np.isclose((rotation_deg - r + 180) % 360 - 180, 0)]
    if not rot:
        raise ValueError(f"rotation {rotation_deg}° not in {list(YCB_ROTATIONS_DEG)}")
    tilt = [i for i, t in enumerate(YCB_TILTS_DEG) if np.isclose(tilt_deg, t)]
    if not tilt:
        raise ValueError(f"tilt {tilt_deg}° not in {list(YCB_TILTS_DEG)}")
    return rot[0] * len(YCB_TILTS_DEG) + tilt[0]


def pose_angles(pid: int) -> tuple[int, int]:
    """(rotation, tilt) in degrees of a pose id (the inverse of :func:`pose_id`).

    Args:
      pid: pose id 0…59 (an int; bools are refused).

    Returns:
      (rotation_deg, tilt_deg), rotation in −150…180.

    Raises:
      ValueError: not an int, or out of range.
    """
    if isinstance(pid, (bool, np.bool_)) or not isinstance(pid, (int, np.integer)):
        raise ValueError(f"YCB pose id must be an int, got {pid!r}")
    if not 0 <= int(pid) < NUM_POSES:
        raise ValueError(f"YCB pose id {pid} outside 0..{NUM_POSES - 1}")
    r, t = divmod(int(pid), len(YCB_TILTS_DEG))
    return YCB_ROTATIONS_DEG[r], YCB_TILTS_DEG[t]
