"""The paper's four few-shot experiments (SPEC §5, decisions of SPEC §7).

1. ``run_within``: pretrain on a whole dataset, few-shot on all its classes
   (Props 48-way, YCB 10-way).
2. ``run_unseen``: pretrain on Set1 → few-shot on Set2's classes only, and
   Set2 → Set1 (Props 24-way, YCB 5-way).
3. ``run_cross``: pretrain on all of one dataset → few-shot on all classes of
   the other (Props → YCB, YCB → Props).
4. ``run_pose``: per YCB object, 60-way pose classification with the YCB-all
   checkpoint; shots are per pose.

Each experiment takes an ``EpisodePool`` (labels, a fixed test mask, and the
touch inputs when an encoder must train) and a mapping method name → method:
``FrozenFeatures`` (features aligned with the pool's rows, classified by the
MLP, a linear probe or kNN) or ``TrainedEncoder`` (scratch / fine-tune: the
encoder trains with the MLP). A plain ``np.ndarray`` means
``FrozenFeatures(array)``.

Subsets: ``cmtouch.data.splits.nshot_subsets`` per seed — each class's
training episodes are permuted once and the k-shot set is the first k of that
order, so 1-shot ⊂ 3-shot ⊂ … (nested), class-balanced, and drawn only from
rows outside the test mask. Every method
sees the same subsets and the same classifier-init seed for a (seed, shot)
cell, so method differences are paired; neither seed depends on the
pretraining seed, so few-shot seed s is the same draw under every
pretraining seed (the two are crossed factors, as the verdicts assume). A shot count larger than the
smallest class's training pool yields a row with ``accuracy`` NaN and a
``note`` saying why (tables show the note, statistics skip the row).

Results are a tidy ``pandas.DataFrame`` with columns ``RESULT_COLUMNS``; each
row's test outcomes (which episode was classified correctly) can be collected
(``run_task(episodes=...)``) and stored beside the CSV (``write_episodes``).
"""

from __future__ import annotations

import dataclasses
import io
import os
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from torch import nn

from cmtouch.data import splits
from cmtouch.data.objects import OBJECT_SETS, YCB_NAMES
from cmtouch.data.splits import SHOTS
from cmtouch.evaluate.fewshot import (
    FewShotConfig,
    FrozenTask,
    fewshot_encoder,
    fewshot_frozen,
    fewshot_frozen_many,
    frozen_fit_key,
)
from cmtouch.evaluate.probes import knn, linear_probe
from cmtouch.files import atomic_write_bytes
from cmtouch.seeding import derive_seed

EXPERIMENTS: tuple[str, ...] = ("within", "unseen", "cross", "pose")
DATASETS: tuple[str, ...] = ("props", "ycb")

RESULT_COLUMNS: tuple[str, ...] = (
    "experiment", "source", "target", "object", "method", "shot", "seed",
    "accuracy", "n_classes", "n_train", "n_test", "steps", "note", "pretrain_seed", "pretrain_touch_steps",
)
#: Columns a results file written before they existed may lack (read as empty).
LATER_COLUMNS: tuple[str, ...] = ("pretrain_touch_steps",)


def set_name(dataset: str, subset: str) -> str:
    """The name of a pretraining / target set, e.g. ``"props:set1"``, ``"ycb:all"``."""
    if dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}; valid: {', '.join(DATASETS)}")
    if subset not in ("all", "set1", "set2", "pose"):
        raise ValueError(f"unknown subset {subset!r}; valid: all, set1, set2, pose")
    return f"{dataset}:{subset}"


@dataclasses.dataclass(frozen=True)
class EpisodePool:
    """Labelled episodes of one dataset with a fixed test mask.

    Attributes:
      name: "props" or "ycb".
      object_id: ``[N]`` class ids.
      is_test: ``[N]`` bool; True rows are the held-out test episodes, never
        used for few-shot training.
      orientation_id: ``[N]`` YCB pose ids (0..59), or None.
      inputs: ``[N, T, 63]`` touch inputs; needed only by ``TrainedEncoder``.
    """

    name: str
    object_id: np.ndarray
    is_test: np.ndarray
    orientation_id: np.ndarray | None = None
    inputs: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.name not in DATASETS:
            raise ValueError(f"EpisodePool: unknown dataset {self.name!r}; valid: {', '.join(DATASETS)}")
        n = np.asarray(self.object_id).shape[0]
        if np.asarray(self.object_id).ndim != 1:
            raise ValueError("EpisodePool.object_id must be 1-d")
        for field in ("is_test", "orientation_id", "inputs"):
            value = getattr(self, field)
            if value is not None and np.asarray(value).shape[0] != n:
                raise ValueError(f"EpisodePool.{field} has {np.asarray(value).shape[0]} rows, object_id has {n}")
        if np.asarray(self.is_test).dtype != bool:
            raise ValueError("EpisodePool.is_test must be a bool array")

    def __len__(self) -> int:
        return int(np.asarray(self.object_id).shape[0])


@dataclasses.dataclass(frozen=True)
class FrozenFeatures:
    """Frozen episode features aligned with an ``EpisodePool``'s rows.

    Attributes:
      features: ``[N, F]``.
      classifier: "mlp" (the main tables), "linear" (logistic-regression probe) or "knn".
      knn_k: neighbours for "knn".
      pretrain_touch_steps: touch steps the encoder was pretrained on
        (steps × batch × sequence length; 0 for raw features and step 0).
    """

    features: np.ndarray
    classifier: str = "mlp"
    knn_k: int = 5
    pretrain_touch_steps: int = 0

    def __post_init__(self) -> None:
        if self.classifier not in ("mlp", "linear", "knn"):
            raise ValueError(f"unknown classifier {self.classifier!r}; valid: mlp, linear, knn")
        if np.asarray(self.features).ndim != 2:
            raise ValueError(f"features must be [N, F], got shape {np.asarray(self.features).shape}")


@dataclasses.dataclass(frozen=True)
class TrainedEncoder:
    """An encoder trained with the MLP on the few-shot labels.

    Attributes:
      make_encoder: returns a new module each call: a random init (scratch)
        or a copy of a pretrained encoder (fine-tune).
      pooling: the episode feature it trains with (None: the config's).
      pretrain_touch_steps: as ``FrozenFeatures`` (0 for scratch).
    """

    make_encoder: Callable[[], nn.Module]
    pooling: str | None = None
    pretrain_touch_steps: int = 0


Method = FrozenFeatures | TrainedEncoder | np.ndarray


def _as_method(name: str, method: Method) -> FrozenFeatures | TrainedEncoder:
    if isinstance(method, (FrozenFeatures, TrainedEncoder)):
        return method
    if isinstance(method, np.ndarray):
        return FrozenFeatures(method)
    raise TypeError(f"method {name!r}: expected FrozenFeatures, TrainedEncoder or ndarray, got {type(method).__name__}")


def _run_one(
    name: str,
    method: FrozenFeatures | TrainedEncoder,
    pool: EpisodePool,
    task: _TaskRows,
    train_rows: np.ndarray,
    config: FewShotConfig,
    seed: int,
) -> tuple[float, np.ndarray, int, int]:
    """Trains ``method`` on ``train_rows`` of ``task`` and scores it on the task's test rows (one fit alone).

    Returns:
      (accuracy, predicted dense labels of the test rows, training steps, training episodes).
    """
    test_rows, y_test, n_classes = task.test_rows, task.y_test, task.classes.size
    y_train = _dense_labels(task.classes, task.labels[train_rows])
    if isinstance(method, FrozenFeatures):
        feats = np.asarray(method.features)
        if feats.shape[0] != len(pool):
            raise ValueError(f"method {name!r}: features have {feats.shape[0]} rows, pool {pool.name!r} has {len(pool)}")
        xtr, xte = feats[train_rows], feats[test_rows]
        if method.classifier == "mlp":
            r = fewshot_frozen(xtr, y_train, xte, y_test, n_classes, config=config, seed=seed)
            return r.accuracy, r.predictions, r.steps, r.n_train
        if method.classifier == "linear":
            p = linear_probe(xtr, y_train, xte, y_test, n_classes)
        else:
            p = knn(xtr, y_train, xte, y_test, n_classes, k=method.knn_k)
        return p.accuracy, p.predictions, 0, int(train_rows.size)
    if pool.inputs is None:
        raise ValueError(f"method {name!r} trains an encoder but pool {pool.name!r} has no touch inputs")
    if method.pooling is not None:
        config = dataclasses.replace(config, pooling=method.pooling)
    r = fewshot_encoder(method.make_encoder, pool.inputs[train_rows], y_train, pool.inputs[test_rows], y_test,
                        n_classes, config=config, seed=seed)
    return r.accuracy, r.predictions, r.steps, r.n_train


@dataclasses.dataclass(frozen=True)
class _TaskRows:
    """The pool rows of one few-shot task that can be scored (see ``_task_rows``).

    Attributes:
      labels: ``[N]`` integer label per pool row.
      rows: the task's rows, without classes that have no test episode.
      classes: their distinct labels, sorted; class ``classes[i]`` is dense label i.
      train_pool: ``rows`` outside the test mask (where the n-shot subsets come from).
      test_rows: ``rows`` inside the test mask, sorted.
      y_test: dense labels of ``test_rows``.
      min_train_count: training episodes of the smallest class (the largest feasible shot).
    """

    labels: np.ndarray
    rows: np.ndarray
    classes: np.ndarray
    train_pool: np.ndarray
    test_rows: np.ndarray
    y_test: np.ndarray
    min_train_count: int


def _dense_labels(classes: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``labels`` as dense class indices: the position of each in the sorted ``classes``."""
    dense = {int(c): i for i, c in enumerate(classes)}
    return np.array([dense[int(c)] for c in labels], dtype=np.int64)


def _task_rows(pool: EpisodePool, labels: np.ndarray, rows: np.ndarray, experiment: str, target: str,
               object_name: str) -> _TaskRows:
    """Splits a task's ``rows`` into the training pool and the test set (see ``run_task``).

    A class without held-out episodes cannot be scored: it is left out with a
    warning (``n_classes`` in every result row says how many remain).

    Raises:
      ValueError: non-integral labels, or fewer than 2 classes with test episodes.
    """
    labels = np.asarray(labels)
    if labels.dtype.kind == "f":
        # The release stores ids as float32; accept integral floats only.
        if not np.all(labels == np.round(labels)):
            raise ValueError(f"{experiment} {target}: labels must be integers")
        labels = labels.astype(np.int64)
    rows = np.asarray(rows)
    is_test = np.asarray(pool.is_test)
    where = f"{experiment} {target} {object_name}"
    missing_test = sorted(set(np.unique(labels[rows]).tolist()) - set(np.unique(labels[rows[is_test[rows]]]).tolist()))
    if missing_test:
        warnings.warn(f"{where}: classes {missing_test} have no test episodes; evaluating without them", stacklevel=3)
        rows = rows[~np.isin(labels[rows], missing_test)]
    classes = np.unique(labels[rows])
    if classes.size < 2:
        raise ValueError(f"{where}: need >= 2 classes with test episodes, got {classes.size}"
                         + (f"; classes {missing_test} have no test episodes" if missing_test else ""))
    train_pool = rows[~is_test[rows]]
    test_rows = np.sort(rows[is_test[rows]])
    return _TaskRows(labels, rows, classes, train_pool, test_rows, _dense_labels(classes, labels[test_rows]),
                     min(int(np.sum(labels[train_pool] == c)) for c in classes))


def run_task(
    *,
    experiment: str,
    source: str,
    target: str,
    pool: EpisodePool,
    labels: np.ndarray,
    rows: np.ndarray,
    methods: Mapping[str, Method],
    shots: Sequence[int] = SHOTS,
    seeds: int | Sequence[int] = 3,
    config: FewShotConfig = FewShotConfig(),
    root_seed: int = 0,
    object_name: str = "",
    confusions: dict[tuple[str, str, int], np.ndarray] | None = None,
    episodes: list[dict] | None = None,
    known: Mapping[str, CellOutcome] | None = None,
    progress: bool = False,
) -> pd.DataFrame:
    """One few-shot task: classes = distinct ``labels[rows]``; every method × shot × seed.

    The frozen-feature MLP fits of every cell run together
    (``fewshot_frozen_many``: equal to separate fits); probes, kNN and
    encoder fits one by one.

    Args:
      experiment: experiment name (a results column).
      source: pretraining set name (a results column).
      target: target set name (a results column).
      pool: the episodes.
      labels: ``[N]`` label per pool row (object or pose id).
      rows: pool rows in the task (train and test).
      methods: method name → method.
      shots: shots per class.
      seeds: number of seeds (0..n-1) or explicit seeds.
      config: few-shot recipe.
      root_seed: root of every derived seed.
      object_name: the pose experiment's object ("" otherwise).
      confusions: if given, (method, object, shot) → confusion matrix [c, c]
        (rows true, columns predicted) summed over seeds is accumulated here.
      episodes: if given, one record per result row is appended: its key
        columns, the pool rows of the test episodes and whether each was
        classified correctly (``write_episodes`` stores them beside the CSV);
        an MLP cell's record carries its fit key (``frozen_fit_key``).
      known: fit key → outcome of MLP cells already computed (``known_cells``
        of earlier results); a cell with such a key is taken from there, not
        refitted. Not used when ``confusions`` are asked for (they need predictions).
      progress: show a tqdm bar.

    Returns:
      Tidy results (``RESULT_COLUMNS``).

    Raises:
      ValueError: a class has no test episodes, or fewer than 2 classes.
    """
    from tqdm.auto import tqdm

    task = _task_rows(pool, labels, rows, experiment, target, object_name)
    labels, rows, train_pool, min_count = task.labels, task.rows, task.train_pool, task.min_train_count
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seed_list:
        raise ValueError("need at least one seed")
    shots = sorted({int(k) for k in shots})
    if shots[0] < 1:
        raise ValueError(f"shots must be >= 1, got {shots}")
    ms = {name: _as_method(name, m) for name, m in methods.items()}
    if not ms:
        raise ValueError("no methods to evaluate")
    base = dict(experiment=experiment, source=source, target=target, object=object_name, n_classes=task.classes.size,
                n_test=task.test_rows.size, pretrain_seed=0)
    bar = tqdm(total=len(seed_list) * len(shots) * len(ms), desc=f"{experiment} {target} {object_name}".strip(),
               disable=not progress)
    feasible = [k for k in shots if k <= min_count]
    cells: list[_Cell] = []
    for seed in seed_list:
        # cmtouch.data.splits draws the nested, class-balanced subsets from the train rows only.
        subsets = (
            splits.nshot_subsets(labels[rows], feasible, seed=derive_seed(root_seed, "subset", target, object_name, str(seed)),
                                 episode_ids=rows, pool=train_pool)
            if feasible else {}
        )
        for k in shots:
            if k > min_count:
                note = f"n/a: fewer than {k} train episodes per class (min {min_count})"
                cells.append(_Cell(dict(base, shot=k, seed=seed), None, 0, note))
                continue
            # The seed and shot count enter as names (hashed text), as they always have.
            init_seed = derive_seed(root_seed, "init", target, object_name, str(seed), str(k))
            cells.append(_Cell(dict(base, shot=k, seed=seed), subsets[k], init_seed))
    records = _score_cells(ms, pool, task, cells, config, confusions, episodes, None if confusions is not None else known,
                           bar)
    bar.close()
    return pd.DataFrame.from_records(records, columns=list(RESULT_COLUMNS))


@dataclasses.dataclass(frozen=True)
class _Cell:
    """One (seed, shot) of a task: its result-row fields, its training rows (None: infeasible) and init seed."""

    row: dict
    train_rows: np.ndarray | None
    init_seed: int
    note: str = ""


@dataclasses.dataclass(frozen=True)
class CellOutcome:
    """What a result row keeps of one fit: accuracy, steps, training episodes, and each test episode's correctness."""

    accuracy: float
    steps: int
    n_train: int
    correct: np.ndarray


def _mlp_task(method: FrozenFeatures, pool: EpisodePool, task: _TaskRows, train_rows: np.ndarray,
              seed: int, name: str) -> FrozenTask:
    """The frozen-feature MLP fit of ``method`` on ``train_rows`` (scored on the task's test rows)."""
    feats = np.asarray(method.features)
    if feats.shape[0] != len(pool):
        raise ValueError(f"method {name!r}: features have {feats.shape[0]} rows, pool {pool.name!r} has {len(pool)}")
    y_train = _dense_labels(task.classes, task.labels[train_rows])
    return FrozenTask(feats[train_rows], y_train, feats[task.test_rows], task.y_test, int(task.classes.size), seed)


def _score_cells(methods: Mapping[str, FrozenFeatures | TrainedEncoder], pool: EpisodePool, task: _TaskRows,
                 cells: Sequence[_Cell], config: FewShotConfig, confusions: dict | None, episodes: list[dict] | None,
                 known: Mapping[str, CellOutcome] | None, bar) -> list[dict]:
    """Every method on every cell: one result record each, in (cell, method) order.

    The MLP fits not in ``known`` run through one ``fewshot_frozen_many``;
    the rest one by one. Outcomes and confusions are accumulated in that order.
    """
    is_mlp = {name: isinstance(m, FrozenFeatures) and m.classifier == "mlp" for name, m in methods.items()}
    mlp_tasks = {(i, name): _mlp_task(m, pool, task, c.train_rows, c.init_seed, name)
                 for i, c in enumerate(cells) if c.train_rows is not None
                 for name, m in methods.items() if is_mlp[name]}
    keys = {cell: frozen_fit_key(t, config) for cell, t in mlp_tasks.items()}
    todo = [cell for cell in mlp_tasks if known is None or keys[cell] not in known]
    fitted = dict(zip(todo, fewshot_frozen_many([mlp_tasks[cell] for cell in todo], config=config)))
    out: list[dict] = []
    for i, c in enumerate(cells):
        for name, method in methods.items():
            if c.train_rows is None:
                out.append(dict(c.row, method=name, accuracy=np.nan, n_train=0, steps=0, note=c.note,
                                pretrain_touch_steps=method.pretrain_touch_steps))
                continue
            preds = None
            if (i, name) in fitted:
                r = fitted[(i, name)]
                preds, outcome = r.predictions, CellOutcome(r.accuracy, r.steps, r.n_train, r.predictions == task.y_test)
            elif (i, name) in mlp_tasks:
                assert known is not None  # an MLP cell is left unfitted only when known holds its key
                outcome = known[keys[(i, name)]]
            else:
                acc, preds, steps, n_train = _run_one(name, method, pool, task, c.train_rows, config, c.init_seed)
                outcome = CellOutcome(acc, steps, n_train, np.asarray(preds) == task.y_test)
            out.append(dict(c.row, method=name, accuracy=outcome.accuracy, n_train=outcome.n_train, steps=outcome.steps,
                            note="", pretrain_touch_steps=method.pretrain_touch_steps))
            if episodes is not None:
                record = dict({k: c.row[k] for k in ("experiment", "source", "target", "object", "shot", "seed")},
                              method=name, rows=task.test_rows, correct=outcome.correct, steps=outcome.steps,
                              n_train=outcome.n_train)
                if (i, name) in keys:
                    record["cell"] = keys[(i, name)]
                episodes.append(record)
            if confusions is not None:
                assert preds is not None  # known outcomes are not used when confusions are asked for
                _add_confusion(confusions, (name, c.row["object"], c.row["shot"]), task.y_test, preds, task.classes.size)
        bar.update(len(methods))
    return out


def _add_confusion(confusions: dict[tuple[str, str, int], np.ndarray], key: tuple[str, str, int],
                   y_true: np.ndarray, y_pred: np.ndarray, n_classes: int) -> None:
    """Adds the confusion matrix of one (method, object, shot) cell (rows true, columns predicted)."""
    cm = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(cm, (y_true, y_pred), 1)
    confusions[key] = confusions.get(key, 0) + cm


def _class_rows(pool: EpisodePool, classes: Iterable[int]) -> np.ndarray:
    classes = list(classes)
    rows = np.flatnonzero(np.isin(np.asarray(pool.object_id), classes))
    absent = sorted(set(classes) - set(np.unique(np.asarray(pool.object_id)[rows]).tolist()))
    if len(absent) == len(set(classes)):
        raise ValueError(f"pool {pool.name!r} has no episodes of any of the classes {sorted(set(classes))}")
    if absent:
        # A collection of a class subset (smoke preset, --classes): evaluate the
        # classes present; every result row records n_classes, so it shows.
        # Expected for a subset collection: a note, not a warning (n_classes in every row says it too).
        print(f"note: pool {pool.name!r} lacks classes {absent}: evaluating the "
              f"{len(set(classes)) - len(absent)} present")
    return rows


def run_within(pool: EpisodePool, methods: Mapping[str, Method], **kwargs) -> pd.DataFrame:
    """Experiment 1: pretrained on all of ``pool.name``, few-shot on all its classes.

    Args:
      pool: the dataset's episodes.
      methods: method name → features / encoder of the ``<dataset>:all`` checkpoint.
      **kwargs: ``shots``, ``seeds``, ``config``, ``root_seed``, ``progress`` of ``run_task``.

    Returns:
      Tidy results with experiment "within".
    """
    name = set_name(pool.name, "all")
    rows = np.arange(len(pool))
    return run_task(experiment="within", source=name, target=name, pool=pool, labels=np.asarray(pool.object_id),
                    rows=rows, methods=methods, **kwargs)


def run_unseen(pool: EpisodePool, methods_by_source: Mapping[str, Mapping[str, Method]], **kwargs) -> pd.DataFrame:
    """Experiment 2: pretrained on Set1 → few-shot on Set2's classes only, and Set2 → Set1.

    Args:
      pool: the dataset's episodes (all classes; rows are filtered here).
      methods_by_source: "set1" / "set2" → methods whose checkpoint was
        pretrained on that set; features aligned with ``pool``'s rows.
      **kwargs: as ``run_within``.

    Returns:
      Tidy results with experiment "unseen" (24-way Props, 5-way YCB).
    """
    bad = sorted(set(methods_by_source) - {"set1", "set2"})
    if bad or not methods_by_source:
        raise ValueError(f"methods_by_source keys must be 'set1'/'set2', got {sorted(methods_by_source)}")
    frames = []
    for src in ("set1", "set2"):
        if src not in methods_by_source:
            continue
        tgt = "set2" if src == "set1" else "set1"
        rows = _class_rows(pool, OBJECT_SETS[pool.name][tgt])
        frames.append(run_task(experiment="unseen", source=set_name(pool.name, src), target=set_name(pool.name, tgt),
                               pool=pool, labels=np.asarray(pool.object_id), rows=rows,
                               methods=methods_by_source[src], **kwargs))
    return pd.concat(frames, ignore_index=True)


def run_cross(source_dataset: str, pool: EpisodePool, methods: Mapping[str, Method], **kwargs) -> pd.DataFrame:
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
    return run_task(experiment="cross", source=set_name(source_dataset, "all"), target=set_name(pool.name, "all"),
                    pool=pool, labels=np.asarray(pool.object_id), rows=np.arange(len(pool)), methods=methods, **kwargs)


def run_pose(
    pool: EpisodePool,
    methods: Mapping[str, Method],
    *,
    objects: Sequence[int] | None = None,
    confusions: dict[tuple[str, str, int], np.ndarray] | None = None,
    **kwargs,
) -> pd.DataFrame:
    """Experiment 4: per YCB object, 60-way pose classification; shots per pose.

    Args:
      pool: YCB episodes with ``orientation_id``.
      methods: features of ``pool`` under the YCB-all checkpoints.
      objects: object ids to evaluate (default: every id present).
      confusions: see ``run_task``.
      **kwargs: as ``run_within``.

    Returns:
      Tidy results with experiment "pose", one ``object`` name per task.
    """
    if pool.name != "ycb":
        raise ValueError(f"pose estimation is defined on YCB, got pool {pool.name!r}")
    if pool.orientation_id is None:
        raise ValueError("pose estimation needs orientation_id in the pool")
    obj = np.asarray(pool.object_id)
    ids = sorted(np.unique(obj).tolist()) if objects is None else list(objects)
    frames = []
    for i in ids:
        if not 0 <= i < len(YCB_NAMES):
            raise ValueError(f"YCB object id {i} outside 0..{len(YCB_NAMES) - 1}")
        rows = np.flatnonzero(obj == i)
        if rows.size == 0:
            raise ValueError(f"pool has no episodes of YCB object {i} ({YCB_NAMES[i]})")
        frames.append(run_task(experiment="pose", source=set_name("ycb", "all"), target=set_name("ycb", "pose"),
                               pool=pool, labels=np.asarray(pool.orientation_id), rows=rows, methods=methods,
                               object_name=YCB_NAMES[i], confusions=confusions, **kwargs))
    return pd.concat(frames, ignore_index=True)


def write_results(results: pd.DataFrame, path: str | os.PathLike[str]) -> Path:
    """Writes tidy results as CSV, atomically.

    Raises:
      ValueError: columns differ from ``RESULT_COLUMNS``.
    """
    missing = [c for c in RESULT_COLUMNS if c not in results.columns]
    if missing:
        raise ValueError(f"results lack columns {missing}")
    path = Path(path)
    out = results.copy()
    for c in ("pretrain_seed", "pretrain_touch_steps"):  # integers, empty where a method has none
        out[c] = pd.to_numeric(out[c]).round().astype("Int64")
    atomic_write_bytes(path, out.to_csv(index=False).encode())
    return path


def read_results(*paths: str | os.PathLike[str]) -> pd.DataFrame:
    """Reads and concatenates results CSVs (``object``/``note`` as strings).

    Raises:
      ValueError: a file lacks a results column.
    """
    frames = []
    for p in paths:
        df = pd.read_csv(p, dtype={"object": str, "note": str}, keep_default_na=False,
                         na_values={"accuracy": [""], "pretrain_seed": [""], "pretrain_touch_steps": [""]})
        for c in LATER_COLUMNS:
            if c not in df.columns:
                df[c] = np.nan
        missing = [c for c in RESULT_COLUMNS if c not in df.columns]
        if missing:
            raise ValueError(f"{p}: not a results file, lacks columns {missing}")
        for c in ("accuracy", "pretrain_seed", "pretrain_touch_steps"):
            df[c] = pd.to_numeric(df[c], errors="raise")
        frames.append(df)
    if not frames:
        raise ValueError("no results files given")
    return pd.concat(frames, ignore_index=True)


def save_confusions(confusions: Mapping[tuple[str, str, int], np.ndarray], path: str | os.PathLike[str]) -> Path:
    """Writes confusion matrices to ``.npz`` (keys ``method|object|shot``), atomically."""
    arrays = {}
    for (method, obj, shot), cm in confusions.items():
        if "|" in method or "|" in obj:
            raise ValueError(f"'|' not allowed in method/object names: {method!r}, {obj!r}")
        arrays[f"{method}|{obj}|{shot}"] = np.asarray(cm, dtype=np.int64)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_confusions(path: str | os.PathLike[str]) -> dict[tuple[str, str, int], np.ndarray]:
    """Reads ``save_confusions`` output back."""
    out = {}
    with np.load(path, allow_pickle=False) as z:
        for key in z.files:
            method, obj, shot = key.split("|")
            out[(method, obj, int(shot))] = np.asarray(z[key])
    return out


# ----------------------------------------------------------------------------- per-episode outcomes

#: ``pretrain_seed`` of a method that never sees a pretrained encoder (raw, scratch) in episode keys.
NO_PRETRAIN = -1
EPISODE_KEYS: tuple[str, ...] = ("experiment", "source", "target", "object", "method", "shot", "seed", "pretrain_seed")
EpisodeKey = tuple[str, str, str, str, str, int, int, int]


def episodes_path(results_csv: str | os.PathLike[str]) -> Path:
    """The per-episode sidecar of a results CSV: ``<experiment>.csv`` → ``<experiment>_episodes.npz``."""
    p = Path(results_csv)
    return p.with_name(f"{p.stem}_episodes.npz")


def write_episodes(records: Sequence[Mapping], path: str | os.PathLike[str]) -> Path:
    """Writes per-episode outcomes (``run_task(episodes=...)`` records with ``pretrain_seed``) as ``.npz``, atomically.

    Layout: one entry per result row (the ``EPISODE_KEYS`` columns; ``pretrain_seed``
    ``NO_PRETRAIN`` where the method has none; its ``steps``, ``n_train`` and,
    for an MLP fit, its fit key ``cell``, "" otherwise) and, flattened with
    ``offsets``, the pool rows of its test episodes and whether each was
    classified correctly.
    """
    arrays: dict[str, np.ndarray] = {}
    for k in ("experiment", "source", "target", "object", "method"):
        arrays[k] = np.array([str(r[k]) for r in records], dtype=str)
    for k in ("shot", "seed"):
        arrays[k] = np.array([int(r[k]) for r in records], dtype=np.int64)
    for k in ("steps", "n_train"):
        arrays[k] = np.array([int(r.get(k, -1)) for r in records], dtype=np.int64)
    arrays["cell"] = np.array([str(r.get("cell", "")) for r in records], dtype=str)
    ps = [r.get("pretrain_seed") for r in records]
    arrays["pretrain_seed"] = np.array([NO_PRETRAIN if v is None or pd.isna(v) else int(v) for v in ps], dtype=np.int64)
    sizes = [len(r["rows"]) for r in records]
    arrays["offsets"] = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    arrays["rows"] = np.concatenate([np.asarray(r["rows"], np.int64) for r in records] or [np.zeros(0, np.int64)])
    arrays["correct"] = np.concatenate([np.asarray(r["correct"], bool) for r in records] or [np.zeros(0, bool)])
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


@dataclasses.dataclass(frozen=True)
class EpisodeOutcomes:
    """Per-episode test outcomes of result rows: key (``EPISODE_KEYS``) → (pool rows, correct)."""

    outcomes: Mapping[EpisodeKey, tuple[np.ndarray, np.ndarray]]

    def __len__(self) -> int:
        return len(self.outcomes)

    def get(self, key: EpisodeKey) -> tuple[np.ndarray, np.ndarray] | None:
        """(rows, correct) of one result row, or None."""
        return self.outcomes.get(key)


def read_episodes(*paths: str | os.PathLike[str]) -> EpisodeOutcomes:
    """Reads ``write_episodes`` files (missing paths are skipped: results written before the sidecar existed).

    Raises:
      ValueError: a file that is not a per-episode sidecar (naming it).
    """
    out: dict[EpisodeKey, tuple[np.ndarray, np.ndarray]] = {}
    for p in paths:
        if not Path(p).is_file():
            continue
        try:
            with np.load(p, allow_pickle=False) as z:
                cols = {k: np.asarray(z[k]) for k in (*EPISODE_KEYS, "offsets", "rows", "correct")}
        except (KeyError, ValueError, OSError, EOFError) as e:
            raise ValueError(f"{p}: not a per-episode outcomes file ({type(e).__name__}: {e})") from None
        off = cols["offsets"]
        for i in range(off.size - 1):
            key = tuple(str(cols[k][i]) for k in EPISODE_KEYS[:5]) + tuple(int(cols[k][i]) for k in EPISODE_KEYS[5:])
            out[key] = (cols["rows"][off[i]:off[i + 1]], cols["correct"][off[i]:off[i + 1]])  # type: ignore[index]
    return EpisodeOutcomes(out)


def known_cells(*paths: str | os.PathLike[str]) -> dict[str, CellOutcome]:
    """MLP fit key → outcome, from ``write_episodes`` files (``run_task(known=...)`` reuses them).

    Missing paths and files written before they carried fit keys give nothing.

    Raises:
      ValueError: a file that is not a per-episode sidecar (naming it).
    """
    out: dict[str, CellOutcome] = {}
    for p in paths:
        if not Path(p).is_file():
            continue
        try:
            with np.load(p, allow_pickle=False) as z:
                if "cell" not in z.files:
                    continue
                cols = {k: np.asarray(z[k]) for k in ("cell", "steps", "n_train", "offsets", "correct")}
        except (KeyError, ValueError, OSError, EOFError) as e:
            raise ValueError(f"{p}: not a per-episode outcomes file ({type(e).__name__}: {e})") from None
        off = cols["offsets"]
        for i, key in enumerate(cols["cell"].tolist()):
            if key:
                correct = cols["correct"][off[i]:off[i + 1]]
                out[key] = CellOutcome(float(np.mean(correct)), int(cols["steps"][i]), int(cols["n_train"][i]), correct)
    return out
