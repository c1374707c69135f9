"""The collection's configuration: what to collect and how (:class:`CollectConfig`).

Where each episode goes and what it is named follow the dataset layout of
:mod:`cmtouch.data.layout` (episode ids, YCB poses, seeds, shard names, the
test split); this module validates a request against it.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Iterable
from typing import Any

from cmtouch.data import objects
from cmtouch.data.layout import LAYOUT_VERSION, MAX_EPISODE_INDEX, index_of
from cmtouch.data.objects import NUM_CLASSES, NUM_POSES

#: Test episodes per class when not given (YCB: one per pose, so the test split covers every pose).
DEFAULT_TEST_PER_CLASS: dict[str, int] = {"props": 20, "ycb": NUM_POSES}
#: Episodes per shard when not given: ~125 MB per shard at 200 steps of 64×64 frames.
DEFAULT_SHARD_SIZE = 50
#: The policy when not given (the exploration study's choice; see policies.py).
FALLBACK_POLICY = "scripted"
EXECUTORS = ("local", "ray")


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
      render_samples: offscreen multisamples of the camera
        (:class:`~cmtouch.sim.env.EnvConfig`); part of the data's identity.
        0 (none): 2.1× faster collection, edge pixels only, features within
        noise of 4× (measured, docs/render_setting.md).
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
    render_samples: int = 0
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
        if index_of(self.dataset, max(self.class_ids), self.count_per_class - 1) >= MAX_EPISODE_INDEX:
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
            "render_samples": self.render_samples,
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


__all__ = [
    "DEFAULT_SHARD_SIZE",
    "DEFAULT_TEST_PER_CLASS",
    "CollectConfig",
    "default_policy",
    "parse_classes",
]
