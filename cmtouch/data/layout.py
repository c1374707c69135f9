"""The layout of a collected dataset: episode ids, YCB poses, shard names, the held-out rule.

Pure functions of (dataset, class, k); the collector (:mod:`cmtouch.collect`)
writes by them and every reader (:mod:`cmtouch.data.dataset`, the manifest)
reads by them.

Episode identity. An episode of a class is named by its *sequence index*
``k = 0, 1, 2, …`` within that class; asking for ``N`` episodes of a class
means ``k < N``. Everything about an episode follows from
``(config, class_id, k)``:

- its stable global id ``episode_index = k × n_classes + class_id``, where
  ``n_classes`` is the dataset's full class count (48 props, 10 YCB), not the
  size of ``--classes``: the same episode has the same id, the same seed and
  the same bytes whatever class subset or count was asked for, so Set1/Set2
  are views of one collection and growing a count only *adds* episodes;
- its YCB pose ``(POSE_STRIDE × k) mod 60`` and repetition ``k // 60``: the
  stride (coprime to 60) makes every block of 60 consecutive episodes visit
  each pose once, and spreads a partial block over rotations and tilts
  instead of filling pose ids in order, so ``--per-class N`` gives every
  (object, pose) cell ⌊N/60⌋ or ⌈N/60⌉ episodes and ``--per-pose M`` is
  exactly ``--per-class 60·M``;
- its seeds: ``numpy.random.SeedSequence(seed, spawn_key=(dataset code,
  episode_index, attempt))`` → (environment seed, policy seed); ``attempt``
  is 0 unless the physics diverged (see :mod:`cmtouch.collect.runner`).
  Never time or worker identity.

Shards. Episodes of a class are stored in blocks of ``shard_size``
consecutive ``k``: block ``j`` holds ``k ∈ [j·S, min((j+1)·S, N))`` in ``k``
order, in a file named after exactly that range
(:func:`shard_name`), so a shard's bytes depend on nothing but its name and
the config. A final partial block is superseded by the fuller block when the
count grows.

Test split (SPEC §7). The first ``test_per_class`` episodes of every class
(``k < test_per_class``) are its test set: fixed, independent of the count,
and — for YCB with ``test_per_class`` a multiple of 60 — stratified over
the poses. They get shards of their own, named with a ``test`` token; a
directory without a manifest (the official release, whose held-out files
are ``..._val``) is split by :data:`HELD_OUT_RE`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence

from cmtouch.data.objects import NUM_CLASSES, NUM_POSES

#: Bumped whenever the index/pose/seed/shard layout changes.
LAYOUT_VERSION = "k-major-v1"
#: Stride of the YCB pose sequence (coprime to 60; see the module doc).
POSE_STRIDE = 7
#: Codes mixed into every episode seed so props and YCB streams never collide.
DATASET_CODES: dict[str, int] = {"props": 1, "ycb": 2}
#: Episode ids stay below this: ``episode_index`` is stored as a float32-exact label in the official schema.
MAX_EPISODE_INDEX = 2**24
#: A held-out file of a directory without a manifest (the release's ``_val``, a ``-test`` shard).
#: (``val``/``test`` as a word: ``_val.``, ``-test.``, ``-test (copy).``; not ``latest``)
HELD_OUT_RE = re.compile(r"(?<![A-Za-z0-9])(val|test)(?![A-Za-z0-9])", re.IGNORECASE)


def index_of(dataset: str, class_id: int, k: int) -> int:
    """The stable global id of the ``k``-th episode of a class."""
    return k * NUM_CLASSES[dataset] + class_id


def identity_of(dataset: str, episode_index: int) -> tuple[int, int, int, int]:
    """Inverts :func:`index_of`.

    Args:
      dataset: ``"props"`` or ``"ycb"``.
      episode_index: a global id.

    Returns:
      ``(class_id, pose_id, rep, k)``; props have pose −1 and rep = k.
    """
    k, class_id = divmod(int(episode_index), NUM_CLASSES[dataset])
    pose, rep = pose_of(dataset, k)
    return class_id, pose, rep, k


def pose_of(dataset: str, k: int) -> tuple[int, int]:
    """(pose id, repetition) of the ``k``-th episode of a class (props: (−1, k))."""
    if dataset != "ycb":
        return -1, k
    return (POSE_STRIDE * k) % NUM_POSES, k // NUM_POSES


def cell_counts(dataset: str, count: int) -> dict[int, int]:
    """Episodes per pose among the first ``count`` of a class.

    Args:
      dataset: ``"props"`` or ``"ycb"``.
      count: episodes of the class.

    Returns:
      pose id → count (props: ``{-1: count}``).
    """
    if dataset != "ycb":
        return {-1: count}
    full, rest = divmod(count, NUM_POSES)
    out = {p: full for p in range(NUM_POSES)}
    for k in range(rest):
        out[pose_of(dataset, k)[0]] += 1
    return out


def shard_ranges(count: int, shard_size: int, test_per_class: int = 0) -> list[tuple[int, int]]:
    """The ``[start, end)`` blocks of ``k`` holding ``count`` episodes of a class.

    The test episodes (``k < test_per_class``) get shards of their own, so
    that readers find the held-out set by file name, as in the official
    release (whose held-out files are ``..._val``).
    """
    test = min(test_per_class, count)
    blocks = [(s, min(s + shard_size, test)) for s in range(0, test, shard_size)]
    return blocks + [(s, min(s + shard_size, count)) for s in range(test, count, shard_size)]


def shard_name(dataset: str, class_id: int, start: int, end: int, test: bool = False) -> str:
    """File name of the shard holding ``k ∈ [start, end)`` of a class.

    Test shards carry a ``test`` token (``props-c07-k0000000-0000020-test``),
    the rule every reader uses to keep held-out episodes out of training; as
    a suffix it keeps shards sorted by ``k``.
    """
    return f"{dataset}-c{class_id:02d}-k{start:07d}-{end:07d}{'-test' if test else ''}.tfrecord"


_SHARD_RE = re.compile(r"^(props|ycb)-c(\d{2})-k(\d{7})-(\d{7})(-test)?\.tfrecord$")


def parse_shard_name(name: str) -> tuple[str, int, int, int] | None:
    """(dataset, class id, start, end) of a shard file name; None if not one."""
    m = _SHARD_RE.match(os.path.basename(name))
    if not m:
        return None
    return m.group(1), int(m.group(2)), int(m.group(3)), int(m.group(4))


def held_out_indices(dataset: str, class_ids: Sequence[int], test_per_class: int) -> dict[int, list[int]]:
    """The fixed test split: class id → global ids of its first episodes."""
    return {c: [index_of(dataset, c, k) for k in range(test_per_class)] for c in class_ids}
