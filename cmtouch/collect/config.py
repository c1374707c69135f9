"""Collection configuration and the dataset's episode layout.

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
the poses.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Iterable, Sequence
from typing import Any

from cmtouch.data import objects
from cmtouch.data.objects import NUM_CLASSES, NUM_POSES

#: Stride of the YCB pose sequence (coprime to 60; see the module doc).
POSE_STRIDE = 7
#: Codes mixed into every episode seed so props and YCB streams never collide.
DATASET_CODES: dict[str, int] = {"props": 1, "ycb": 2}
#: Test episodes per class when not given.
DEFAULT_TEST_PER_CLASS: dict[str, int] = {"props": 20, "ycb": 60}
#: Episodes per shard when not given: ~125 MB per shard at 200 steps of 64×64 frames.
DEFAULT_SHARD_SIZE = 50
#: The policy when not given (the exploration study's choice; see policies.py).
FALLBACK_POLICY = "scripted"
EXECUTORS = ("local", "ray")
# episode_index is stored as a float32-exact label in the official schema.
_MAX_INDEX = 2**24


def default_policy() -> str:
    """The collector's default policy name.

    ``cmtouch.collect.policies.DEFAULT_POLICY`` when that module defines it
    (the policy study sets it to the best measured policy), else
    :data:`FALLBACK_POLICY`. Imported lazily: it pulls in MuJoCo.

    Returns:
      The policy name.
    """
    try:
        from cmtouch.collect import policies
    except ImportError:  # pragma: no cover - MuJoCo missing
        return FALLBACK_POLICY
    return str(getattr(policies, "DEFAULT_POLICY", FALLBACK_POLICY))


def parse_classes(dataset: str, spec: str | Iterable[int | str] | None) -> tuple[int, ...] | None:
    """Resolves a class selection to sorted, unique class ids.

    Args:
      dataset: ``"props"`` or ``"ycb"``.
      spec: None (all classes); a comma-separated string or an iterable of
        ids, YCB names (``"mug"``, ``"021_bleach_cleanser"``) or set names
        (``"all"``, ``"set1"``, ``"set2"``).

    Returns:
      The ids, or None for all classes.

    Raises:
      ValueError: unknown dataset, name, or an id out of range.
    """
    if dataset not in NUM_CLASSES:
        raise ValueError(f"unknown dataset {dataset!r}; valid: {', '.join(NUM_CLASSES)}")
    if spec is None:
        return None
    items: list[int | str] = (
        [s for s in re.split(r"\s*,\s*", spec.strip()) if s] if isinstance(spec, str) else list(spec)
    )
    if not items:
        raise ValueError("--classes is empty")
    out: set[int] = set()
    n = NUM_CLASSES[dataset]
    for item in items:
        text = str(item).strip().lower()
        if text in objects.OBJECT_SETS[dataset]:
            out.update(objects.object_set(dataset, text))
        elif re.fullmatch(r"-?\d+", text):
            value = int(text)
            if not 0 <= value < n:
                raise ValueError(f"{dataset} class id {value} outside 0..{n - 1}")
            out.add(value)
        elif dataset == "ycb":
            out.add(objects.ycb_object_id(str(item)))
        else:
            raise ValueError(f"unknown props class {item!r}: give ids 0..{n - 1} or all/set1/set2")
    return tuple(sorted(out))


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """What to collect and how. Frozen; validated on construction.

    Attributes:
      dataset: ``"props"`` (48 classes) or ``"ycb"`` (10 objects × 60 poses).
      per_class: episodes per class (YCB: spread evenly over the 60 poses).
      per_pose: YCB only: episodes per (object, pose) cell, i.e.
        ``per_class = 60 × per_pose``. Give ``per_class`` or ``per_pose``;
        both only if they agree.
      classes: class ids to collect (None: all). Names are resolved by
        :func:`parse_classes` before they get here.
      seed: root seed of the collection (every episode seed derives from it).
      policy: exploration policy name (:func:`default_policy` when None).
      episode_steps: T, the steps per episode (paper: 200).
      render: record camera frames. Without, each episode stores a 1×1
        black placeholder camera (the schema requires the key; touch-only
        readers skip it, full-frame readers reject it loudly).
      workers: parallel episode workers (None: ``os.cpu_count()``); 1 runs
        in this process.
      executor: ``"local"`` (processes on this machine) or ``"ray"`` (a Ray
        cluster at ``RAY_ADDRESS``, else a local Ray instance).
      shard_size: episodes per shard file (consecutive ``k`` of one class).
      test_per_class: the fixed test split size per class (SPEC §7): the
        first ``test_per_class`` episodes of every class. Must be smaller
        than the per-class count. None: :data:`DEFAULT_TEST_PER_CLASS`.
      max_attempts: tries per episode when the physics diverges (attempt
        ``a`` uses the derived seed of attempt ``a``); all failing is an
        error, never a silent drop.
    """

    dataset: str = "props"
    per_class: int | None = None
    per_pose: int | None = None
    classes: tuple[int, ...] | None = None
    seed: int = 0
    policy: str | None = None
    episode_steps: int = 200
    render: bool = True
    workers: int | None = None
    executor: str = "local"
    shard_size: int = DEFAULT_SHARD_SIZE
    test_per_class: int | None = None
    max_attempts: int = 4

    def __post_init__(self) -> None:
        if self.dataset not in NUM_CLASSES:
            raise ValueError(f"unknown dataset {self.dataset!r}; valid: {', '.join(NUM_CLASSES)}")
        set_ = lambda k, v: object.__setattr__(self, k, v)
        if self.per_pose is not None:
            if self.dataset != "ycb":
                raise ValueError("per_pose (--per-pose) applies to the ycb dataset only")
            _check_int("per_pose", self.per_pose, 1)
            if self.per_class is not None and self.per_class != NUM_POSES * self.per_pose:
                raise ValueError(
                    f"per_class={self.per_class} and per_pose={self.per_pose} disagree "
                    f"(per_pose M means per_class {NUM_POSES}·M); give one of them"
                )
        elif self.per_class is None:
            raise ValueError("give per_class (--per-class)" + (" or per_pose (--per-pose)" if self.dataset == "ycb" else ""))
        else:
            _check_int("per_class", self.per_class, 1)
        set_("classes", parse_classes(self.dataset, self.classes))
        _check_int("seed", self.seed, 0)
        if self.seed >= 2**63:
            raise ValueError(f"seed must be < 2**63, got {self.seed}")
        _check_int("episode_steps", self.episode_steps, 1)
        if self.workers is not None:
            _check_int("workers", self.workers, 1)
        if self.executor not in EXECUTORS:
            raise ValueError(f"unknown executor {self.executor!r}; valid: {', '.join(EXECUTORS)}")
        _check_int("shard_size", self.shard_size, 1)
        _check_int("max_attempts", self.max_attempts, 1)
        if self.test_per_class is None:
            set_("test_per_class", DEFAULT_TEST_PER_CLASS[self.dataset])
        _check_int("test_per_class", self.test_per_class, 0)
        if self.test_per_class >= self.count_per_class:
            raise ValueError(
                f"{self.count_per_class} episodes per class leave none for training with "
                f"test_per_class={self.test_per_class} (--test-per-class); collect more or hold out fewer"
            )
        if index_of(self.dataset, max(self.class_ids), self.count_per_class - 1) >= _MAX_INDEX:
            raise ValueError(f"{self.count_per_class} episodes per class exceed the episode-id range (2**24 ids)")
        if self.policy is not None and not isinstance(self.policy, str):
            raise ValueError(f"policy must be a name, got {self.policy!r}")

    # -- derived -------------------------------------------------------------
    @property
    def count_per_class(self) -> int:
        """Episodes requested per class (``per_class``, or 60 × ``per_pose``)."""
        return self.per_class if self.per_pose is None else NUM_POSES * self.per_pose

    @property
    def class_ids(self) -> tuple[int, ...]:
        """The selected class ids (all of the dataset's when ``classes`` is None)."""
        return self.classes if self.classes is not None else tuple(range(NUM_CLASSES[self.dataset]))

    @property
    def num_workers(self) -> int:
        """``workers``, or the machine's core count."""
        return self.workers or os.cpu_count() or 1

    def identity(self, policy: str, policy_fingerprint: str | None = None) -> dict[str, Any]:
        """The fields that decide an episode's bytes and the file layout.

        Two runs into one directory must agree on these (counts, classes,
        workers and executor may differ).

        Args:
          policy: the resolved policy name.
          policy_fingerprint: what identifies the policy's parameters (e.g.
            a hash of trained weights), when the policy exposes one.

        Returns:
          A JSON-able dict.
        """
        return {
            "dataset": self.dataset,
            "seed": self.seed,
            "policy": policy,
            "policy_fingerprint": policy_fingerprint,
            "episode_steps": self.episode_steps,
            "render": self.render,
            "shard_size": self.shard_size,
            "test_per_class": self.test_per_class,
            "max_attempts": self.max_attempts,
            "layout": LAYOUT_VERSION,
        }

    def to_json(self) -> dict[str, Any]:
        """All fields as a JSON-able dict."""
        out = dataclasses.asdict(self)
        out["classes"] = None if self.classes is None else list(self.classes)
        return out


def _check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer ≥ {minimum}, got {value!r}")


# --------------------------------------------------------------------------
# Layout (pure functions; see the module doc).

#: Bumped whenever the index/pose/seed/shard layout changes.
LAYOUT_VERSION = "k-major-v1"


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


__all__ = [
    "DATASET_CODES",
    "DEFAULT_SHARD_SIZE",
    "DEFAULT_TEST_PER_CLASS",
    "LAYOUT_VERSION",
    "POSE_STRIDE",
    "CollectConfig",
    "cell_counts",
    "default_policy",
    "held_out_indices",
    "identity_of",
    "index_of",
    "parse_classes",
    "parse_shard_name",
    "pose_of",
    "shard_name",
    "shard_ranges",
]
