"""The paper's four few-shot experiments (SPEC §5, decisions of SPEC §7), as data.

1. ``within``: pretrain on a whole dataset, few-shot on all its classes
   (Props 48-way, YCB 10-way).
2. ``unseen``: pretrain on Set1 → few-shot on Set2's classes only, and
   Set2 → Set1 (Props 24-way, YCB 5-way).
3. ``cross``: pretrain on all of one dataset → few-shot on all classes of
   the other (Props → YCB, YCB → Props).
4. ``pose``: per YCB object, 60-way pose classification with the YCB-all
   checkpoint; shots are per pose.

Each is one row of :data:`EXPERIMENT_SPECS` (an :class:`ExperimentSpec`: the
pretraining sets of a source dataset, which set of which dataset is the
target, the task rows and their labels). :func:`ExperimentSpec.tasks` turns a
row into the few-shot tasks of one (source dataset, pretraining set) on a
target ``EpisodePool``; ``run_within`` … ``run_pose`` run those tasks with a
mapping method name → method (``cmtouch.evaluate.tasks``: subsets, seeds,
scoring), and ``cmtouch.evaluate.run`` reads the same table to find each
task's checkpoints and input statistics. Results and per-episode outcomes on
disk: ``cmtouch.evaluate.results``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from cmtouch.data.objects import OBJECT_SETS, YCB_NAMES, complement_set
from cmtouch.evaluate.episode_pool import DATASETS, EpisodePool, set_name
from cmtouch.evaluate.results import (
    EPISODE_KEYS,
    LATER_COLUMNS,
    NO_PRETRAIN,
    RESULT_COLUMNS,
    CellOutcome,
    EpisodeKey,
    EpisodeOutcomes,
    episodes_path,
    known_cells,
    load_confusions,
    read_episodes,
    read_results,
    save_confusions,
    write_episodes,
    write_results,
)
from cmtouch.evaluate.tasks import Confusions, FrozenFeatures, Method, Task, TrainedEncoder, run_task, split_run_kwargs

__all__ = [
    "DATASETS", "EPISODE_KEYS", "EXPERIMENTS", "EXPERIMENT_SPECS", "LATER_COLUMNS", "NO_PRETRAIN", "RESULT_COLUMNS",
    "CellOutcome", "EpisodeKey", "EpisodeOutcomes", "EpisodePool", "ExperimentSpec", "FrozenFeatures", "Method",
    "TrainedEncoder", "episodes_path", "experiment_spec", "known_cells", "load_confusions", "read_episodes",
    "read_results", "run_cross", "run_pose", "run_unseen", "run_within", "save_confusions", "set_name",
    "write_episodes", "write_results",
]

#: ``ExperimentSpec.target`` values: which set the few-shot classes come from, given the pretraining set.
SAME, COMPLEMENT, OTHER_DATASET, POSE = "same", "complement", "other-dataset", "pose"


@dataclasses.dataclass(frozen=True)
class ExperimentSpec:
    """One experiment: which pretraining sets feed which target pool, its task rows and labels.

    Attributes:
      name: the experiment (a results column).
      subsets: the pretraining sets of a source dataset, in result order ("all", or the two object sets).
      target: where the few-shot classes come from, given the pretraining set: ``SAME`` (that
        set), ``COMPLEMENT`` (the dataset's other object set), ``OTHER_DATASET`` (all of the
        other dataset) or ``POSE`` (the dataset's poses, one task per object).
      labels: the pool field that labels the task rows ("object_id" or "orientation_id").
      source_datasets: the datasets it pretrains on whatever is asked (None: those asked for).
      confusions: keep the confusion matrices (of the first pretraining seed).
    """

    name: str
    subsets: tuple[str, ...]
    target: str
    labels: str = "object_id"
    source_datasets: tuple[str, ...] | None = None
    confusions: bool = False

    def blocks(self, datasets: Sequence[str]) -> list[str]:
        """The source datasets it runs on, in order (within / unseen per dataset, cross per source, pose once)."""
        return list(self.source_datasets if self.source_datasets is not None else datasets)

    def target_dataset(self, source_dataset: str) -> str:
        """The dataset of the target pool."""
        if self.target != OTHER_DATASET:
            return source_dataset
        return next(d for d in DATASETS if d != source_dataset)

    def target_subset(self, subset: str) -> str:
        """The target set's name within its dataset (``set_name``)."""
        if self.target == COMPLEMENT:
            return complement_set(subset)  # the one Set1 ↔ Set2 mapping (cmtouch.data.objects)
        return {SAME: subset, OTHER_DATASET: "all", POSE: "pose"}[self.target]

    @property
    def transfers(self) -> bool:
        """Whether the target set differs from the pretraining set (unseen, cross): its statistics differ too."""
        return self.target in (COMPLEMENT, OTHER_DATASET)

    def tasks(self, source_dataset: str, subset: str, pool: EpisodePool, objects: Sequence[int] | None = None) -> list[Task]:
        """The few-shot tasks of pretraining set (``source_dataset``, ``subset``) on the target ``pool``.

        Args:
          objects: pose only: the YCB object ids (default: every id present).
        """
        source = set_name(source_dataset, subset)
        target = set_name(pool.name, self.target_subset(subset))
        if self.target == POSE:
            return _pose_tasks(self.name, source, target, pool, objects)
        classes = subset_classes(pool.name, self.target_subset(subset))
        rows = np.arange(len(pool)) if classes is None else _class_rows(pool, classes)
        return [Task(self.name, source, target, np.asarray(getattr(pool, self.labels)), rows)]


EXPERIMENT_SPECS: dict[str, ExperimentSpec] = {s.name: s for s in (
    ExperimentSpec("within", ("all",), SAME),
    ExperimentSpec("unseen", ("set1", "set2"), COMPLEMENT),
    ExperimentSpec("cross", ("all",), OTHER_DATASET),
    ExperimentSpec("pose", ("all",), POSE, labels="orientation_id", source_datasets=("ycb",), confusions=True),
)}
EXPERIMENTS: tuple[str, ...] = tuple(EXPERIMENT_SPECS)


def experiment_spec(experiment: str) -> ExperimentSpec:
    """The row of ``experiment``.

    Raises:
      ValueError: an unknown experiment (lists the valid ones).
    """
    if experiment not in EXPERIMENT_SPECS:
        raise ValueError(f"unknown experiment {experiment!r}; valid: {', '.join(EXPERIMENTS)}")
    return EXPERIMENT_SPECS[experiment]


def subset_classes(dataset: str, subset: str) -> tuple[int, ...] | None:
    """The object classes of an object set ("set1", "set2"); None for all of the dataset (or its poses)."""
    return OBJECT_SETS[dataset][subset] if subset in ("set1", "set2") else None


#: The class-subset notes already printed in this process (one line per pool and missing set, not per task).
_NOTED: set[tuple[str, tuple[int, ...]]] = set()


def _class_rows(pool: EpisodePool, classes: Iterable[int]) -> np.ndarray:
    classes = list(classes)
    rows = np.flatnonzero(np.isin(np.asarray(pool.object_id), classes))
    absent = sorted(set(classes) - set(np.unique(np.asarray(pool.object_id)[rows]).tolist()))
    if len(absent) == len(set(classes)):
        raise ValueError(f"pool {pool.name!r} has no episodes of any of the classes {sorted(set(classes))}")
    if absent and (pool.name, tuple(absent)) not in _NOTED:
        # A collection of a class subset (smoke preset, --classes): evaluate the
        # classes present; every result row records n_classes, so it shows.
        # Expected for a subset collection: a note, not a warning (n_classes in every row says it too).
        _NOTED.add((pool.name, tuple(absent)))
        print(f"note: pool {pool.name!r} lacks classes {absent}: evaluating the "
              f"{len(set(classes)) - len(absent)} present")
    return rows


def _pose_tasks(experiment: str, source: str, target: str, pool: EpisodePool,
                objects: Sequence[int] | None) -> list[Task]:
    """One pose task per YCB object: its episodes, labelled by pose."""
    if pool.name != "ycb":
        raise ValueError(f"pose estimation is defined on YCB, got pool {pool.name!r}")
    if pool.orientation_id is None:
        raise ValueError("pose estimation needs orientation_id in the pool")
    obj = np.asarray(pool.object_id)
    ids = sorted(np.unique(obj).tolist()) if objects is None else list(objects)
    tasks = []
    for i in ids:
        if not 0 <= i < len(YCB_NAMES):
            raise ValueError(f"YCB object id {i} outside 0..{len(YCB_NAMES) - 1}")
        rows = np.flatnonzero(obj == i)
        if rows.size == 0:
            raise ValueError(f"pool has no episodes of YCB object {i} ({YCB_NAMES[i]})")
        tasks.append(Task(experiment, source, target, np.asarray(pool.orientation_id), rows, YCB_NAMES[i]))
    return tasks


def run_tasks(tasks: Sequence[Task], pool: EpisodePool, methods: Mapping[str, Method], **kwargs: Any) -> pd.DataFrame:
    """``run_task`` of each task with the same methods, concatenated (``kwargs`` as ``run_within``'s)."""
    protocol, sinks = split_run_kwargs(kwargs)
    return pd.concat([run_task(t, pool, methods, protocol, sinks) for t in tasks], ignore_index=True)


def run_within(pool: EpisodePool, methods: Mapping[str, Method], **kwargs: Any) -> pd.DataFrame:
    """Experiment 1: pretrained on all of ``pool.name``, few-shot on all its classes.

    Args:
      pool: the dataset's episodes.
      methods: method name → features / encoder of the ``<dataset>:all`` checkpoint.
      **kwargs: ``shots``, ``seeds``, ``config``, ``root_seed``, ``progress`` (``tasks.Protocol``) and
        ``confusions``, ``episodes``, ``known`` (``tasks.Sinks``).

    Returns:
      Tidy results with experiment "within".
    """
    return run_tasks(EXPERIMENT_SPECS["within"].tasks(pool.name, "all", pool), pool, methods, **kwargs)


def run_unseen(pool: EpisodePool, methods_by_source: Mapping[str, Mapping[str, Method]], **kwargs: Any) -> pd.DataFrame:
    """Experiment 2: pretrained on Set1 → few-shot on Set2's classes only, and Set2 → Set1.

    Args:
      pool: the dataset's episodes (all classes; rows are filtered here).
      methods_by_source: "set1" / "set2" → methods whose checkpoint was
        pretrained on that set; features aligned with ``pool``'s rows.
      **kwargs: as ``run_within``.

    Returns:
      Tidy results with experiment "unseen" (24-way Props, 5-way YCB).
    """
    spec = EXPERIMENT_SPECS["unseen"]
    bad = sorted(set(methods_by_source) - set(spec.subsets))
    if bad or not methods_by_source:
        raise ValueError(f"methods_by_source keys must be 'set1'/'set2', got {sorted(methods_by_source)}")
    return pd.concat([run_tasks(spec.tasks(pool.name, src, pool), pool, methods_by_source[src], **kwargs)
                      for src in spec.subsets if src in methods_by_source], ignore_index=True)


def run_cross(source_dataset: str, pool: EpisodePool, methods: Mapping[str, Method], **kwargs: Any) -> pd.DataFrame:
    """Experiment 3: pretrained on all of ``source_dataset`` → few-shot on all classes of ``pool``.

    Args:
      source_dataset: "props" or "ycb" (the pretraining dataset).
      pool: the *other* dataset's episodes.
      methods: features of ``pool`` under the ``<source_dataset>:all`` checkpoints.
      **kwargs: as ``run_within``.

    Returns:
      Tidy results with experiment "cross".
    """
    if source_dataset == pool.name:
        raise ValueError(f"cross-dataset needs two datasets, got {source_dataset!r} → {pool.name!r}")
    return run_tasks(EXPERIMENT_SPECS["cross"].tasks(source_dataset, "all", pool), pool, methods, **kwargs)


def run_pose(pool: EpisodePool, methods: Mapping[str, Method], *, objects: Sequence[int] | None = None,
             confusions: Confusions | None = None, **kwargs: Any) -> pd.DataFrame:
    """Experiment 4: per YCB object, 60-way pose classification; shots per pose.

    Args:
      pool: YCB episodes with ``orientation_id``.
      methods: features of ``pool`` under the YCB-all checkpoints.
      objects: object ids to evaluate (default: every id present).
      confusions: (method, object, shot) → confusion matrix [c, c] (rows true,
        columns predicted) summed over seeds is accumulated here.
      **kwargs: as ``run_within``.

    Returns:
      Tidy results with experiment "pose", one ``object`` name per task.
    """
    tasks = EXPERIMENT_SPECS["pose"].tasks("ycb", "all", pool, objects)
    return run_tasks(tasks, pool, methods, confusions=confusions, **kwargs)
