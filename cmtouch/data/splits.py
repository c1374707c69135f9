"""Train/test splits, nested N-shot subsets, and the release's file names.

Decisions (SPEC §7):

- Splits are per class: a fixed number of test episodes per class, drawn
  from the class's episodes (sorted by episode id) by a seed. No
  pretraining and no few-shot training ever sees them.
- N-shot subsets are drawn from the train split only, per class and per
  seed, and are nested (the 1-shot set ⊂ the 3-shot set ⊂ …): each class's
  train episodes are permuted once per seed and a k-shot set takes the first
  k of every class. Class-balanced by construction.
- A "class" is whatever label array is passed: object ids for object
  classification, pose ids of one object for pose estimation (shots per
  pose), or :func:`pose_cell_labels` for (object, pose) cells.
- Randomness comes from ``cmtouch.seeding.derive_rng(seed, purpose, class)``
  (``SeedSequence(seed, spawn_key=(purpose, class))``): a class's draw does
  not depend on which other classes exist, and splits and subsets use
  independent streams.

Object sets, class counts and the YCB pose grid are in
:mod:`cmtouch.data.objects`.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Iterable, Sequence

import numpy as np

from cmtouch.data.objects import NUM_POSES, NUM_PROPS_CLASSES, NUM_YCB_CLASSES
from cmtouch.seeding import derive_rng

# --------------------------------------------------------------------------
# (object, pose) cells.


def pose_cell_labels(object_ids: Sequence[int], orientation_ids: Sequence[int]) -> np.ndarray:
    """One label per (object, pose) cell: object id × 60 + pose id.

    Args:
      object_ids: per-episode object ids.
      orientation_ids: per-episode pose ids (0…59).

    Returns:
      int64 labels, for splits/subsets stratified by cell.
    """
    o = np.asarray(object_ids, np.int64)
    p = np.asarray(orientation_ids, np.int64)
    if o.shape != p.shape:
        raise ValueError(f"object_ids {o.shape} and orientation_ids {p.shape} differ in shape")
    if p.size and (p.min() < 0 or p.max() >= NUM_POSES):
        raise ValueError(f"orientation ids must be in 0..{NUM_POSES - 1}")
    return o * NUM_POSES + p


# --------------------------------------------------------------------------
# Splits and N-shot subsets.

_PURPOSE_TEST = 1
_PURPOSE_SHOTS = 2
#: The paper's N-shot grid: training episodes per class, the columns of its tables.
SHOTS: tuple[int, ...] = (1, 3, 5, 10, 25, 50, 100)


def _class_rng(seed: int, purpose: int, label: int) -> np.random.Generator:
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    u = int(label) % (1 << 64)  # a label (even a negative one) enters as two 32-bit words.
    return derive_rng(int(seed), purpose, u & 0xFFFFFFFF, u >> 32)


def _by_class(labels: Sequence[int], episode_ids: Sequence[int] | None) -> dict[int, np.ndarray]:
    labels = np.asarray(labels)
    if labels.ndim != 1 or (labels.size and labels.dtype.kind not in "iu"):
        raise ValueError(f"labels must be a 1-D integer array, got {labels.dtype} {labels.shape}")
    ids = np.arange(labels.size) if episode_ids is None else np.asarray(episode_ids)
    if ids.shape != labels.shape or (ids.size and ids.dtype.kind not in "iu"):
        raise ValueError(f"episode_ids must be integers shaped like labels {labels.shape}, got {ids.shape}")
    if np.unique(ids).size != ids.size:
        raise ValueError("episode_ids contain duplicates")
    return {int(c): np.sort(ids[labels == c]) for c in np.unique(labels)}


@dataclasses.dataclass(frozen=True)
class Split:
    """A train/test split of episode ids (both sorted).

    Attributes:
      train: episode ids for pretraining and few-shot training.
      test: held-out episode ids (a fixed number per class).
    """

    train: np.ndarray
    test: np.ndarray


def train_test_split(
    labels: Sequence[int],
    n_test_per_class: int,
    seed: int,
    episode_ids: Sequence[int] | None = None,
) -> Split:
    """Holds out a fixed number of episodes per class.

    Args:
      labels: class label per episode.
      n_test_per_class: test episodes per class.
      seed: split seed (a class's draw depends only on the seed, the class
        and that class's episode ids, not on input order).
      episode_ids: id per episode (default: position 0…n−1).

    Returns:
      The split.

    Raises:
      ValueError: a class has no more episodes than ``n_test_per_class``
        (it would have no training episode).
    """
    if n_test_per_class < 0:
        raise ValueError(f"n_test_per_class must be >= 0, got {n_test_per_class}")
    train, test = [], []
    for c, ids in _by_class(labels, episode_ids).items():
        if ids.size <= n_test_per_class:
            raise ValueError(
                f"class {c} has {ids.size} episodes; need more than n_test_per_class={n_test_per_class}"
            )
        pick = _class_rng(seed, _PURPOSE_TEST, c).choice(ids.size, n_test_per_class, replace=False)
        mask = np.zeros(ids.size, bool)
        mask[pick] = True
        test.append(ids[mask])
        train.append(ids[~mask])
    cat = lambda parts: np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)  # noqa: E731
    return Split(train=cat(train), test=cat(test))


def nshot_subsets(
    labels: Sequence[int],
    shots: Iterable[int] = SHOTS,
    seed: int = 0,
    episode_ids: Sequence[int] | None = None,
    pool: Sequence[int] | None = None,
) -> dict[int, np.ndarray]:
    """Nested, class-balanced N-shot subsets drawn per seed.

    Args:
      labels: class label per episode.
      shots: shot counts (any order; each must be >= 1).
      seed: subset seed.
      episode_ids: id per episode (default: position 0…n−1).
      pool: the ids subsets may draw from — pass ``split.train`` so no test
        episode is ever used (default: all episodes).

    Returns:
      shots → sorted episode ids with exactly ``shots`` per class; for
      k < k', subsets[k] ⊂ subsets[k'], and subsets[k] does not depend on
      which other shot counts were asked for.

    Raises:
      ValueError: a class has fewer pool episodes than the largest shot count.
    """
    shots = sorted({int(k) for k in shots})
    if not shots or shots[0] < 1:
        raise ValueError(f"shots must be >= 1, got {shots}")
    groups = _by_class(labels, episode_ids)
    if pool is not None:
        allowed = np.asarray(pool)
        groups = {c: ids[np.isin(ids, allowed)] for c, ids in groups.items()}
    orders = {}
    for c, ids in groups.items():
        if ids.size < shots[-1]:
            raise ValueError(f"class {c} has {ids.size} episodes available; {shots[-1]} shots requested")
        orders[c] = ids[_class_rng(seed, _PURPOSE_SHOTS, c).permutation(ids.size)]
    return {
        k: np.sort(np.concatenate([o[:k] for o in orders.values()])) if orders else np.zeros(0, np.int64)
        for k in shots
    }


# --------------------------------------------------------------------------
# The release's file names.


@dataclasses.dataclass(frozen=True)
class ReleaseFile:
    """What an official release file name says.

    Attributes:
      dataset: "props" or "ycb".
      task: "object" (classify objects) or "pose" (one YCB object's 60 poses).
      object_index: the YCB object of a pose file (``obj{i}``), else None.
      split: "train" or "val".
      image_size: the frame size (64 for ``im64``).
      num_classes: 48 (props), 10 (ycb all) or 60 (poses).
      num_episodes: the file's episode count (``train48`` → 48), None for
        the full train set and for val.
      shots: episodes per class (num_episodes / num_classes), None likewise.
    """

    dataset: str
    task: str
    object_index: int | None
    split: str
    image_size: int
    num_classes: int
    num_episodes: int | None
    shots: int | None


_RELEASE_RE = re.compile(
    r"^(?:cmtouch_touch_)?(?P<ds>props|objects_ycb)_(?P<scope>all|obj(?P<obj>\d+))"
    r"_im(?P<im>\d+)_(?P<split>train|val)(?P<n>\d+)?(?:\.tfrecords?)?$"
)


def parse_release_name(name: str | os.PathLike[str]) -> ReleaseFile:
    """Parses an official release file name (prefix and suffix optional).

    ``cmtouch_touch_props_all_im64_train48.tfrecords`` → props, train, 48
    classes × 1 shot; ``objects_ycb_obj3_im64_train600`` → YCB object 3, pose
    task, 60 poses × 10 shots.

    Args:
      name: a file name or path.

    Returns:
      The parsed fields.

    Raises:
      ValueError: not a release name, or an episode count that is not a
        multiple of the class count.
    """
    base = os.path.basename(os.fspath(name))
    m = _RELEASE_RE.match(base)
    if m is None:
        raise ValueError(
            f"{base!r} is not a release file name "
            "(cmtouch_touch_{props_all|objects_ycb_all|objects_ycb_obj<i>}_im<N>_{train[<n>]|val}.tfrecords)"
        )
    dataset = "props" if m["ds"] == "props" else "ycb"
    obj = None if m["obj"] is None else int(m["obj"])
    if obj is not None and (dataset != "ycb" or obj >= NUM_YCB_CLASSES):
        raise ValueError(f"{base!r}: per-object files exist for YCB objects 0..{NUM_YCB_CLASSES - 1} only")
    task = "pose" if obj is not None else "object"
    classes = NUM_POSES if task == "pose" else (NUM_PROPS_CLASSES if dataset == "props" else NUM_YCB_CLASSES)
    n = None if m["n"] is None else int(m["n"])
    if n is not None and (m["split"] != "train" or n == 0 or n % classes):
        raise ValueError(f"{base!r}: {n} episodes is not a positive multiple of {classes} classes")
    return ReleaseFile(
        dataset=dataset,
        task=task,
        object_index=obj,
        split=m["split"],
        image_size=int(m["im"]),
        num_classes=classes,
        num_episodes=n,
        shots=None if n is None else n // classes,
    )
