"""One few-shot task: its classes, its n-shot subsets and classifier seeds, every method scored on every cell.

A task (:class:`Task`) is a set of pool rows with a label per row; its
classes are the distinct labels of those rows. Methods (a mapping name →
method) are ``FrozenFeatures`` (features aligned with the pool's rows,
classified by the MLP, a linear probe or kNN) or ``TrainedEncoder``
(scratch / fine-tune: the encoder trains with the MLP); a plain
``np.ndarray`` means ``FrozenFeatures(array)``.

Subsets: ``cmtouch.data.splits.nshot_subsets`` per seed — each class's
training episodes are permuted once and the k-shot set is the first k of that
order, so 1-shot ⊂ 3-shot ⊂ … (nested), class-balanced, and drawn only from
rows outside the test mask. Every method sees the same subsets and the same
classifier-init seed for a (seed, shot) cell, so method differences are
paired; neither seed depends on the pretraining seed, so few-shot seed s is
the same draw under every pretraining seed (the two are crossed factors, as
the verdicts assume). A shot count larger than the smallest class's training
pool yields a row with ``accuracy`` NaN and a ``note`` saying why (tables
show the note, statistics skip the row).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, cast

import numpy as np
import pandas as pd
from torch import nn

from cmtouch.data import splits
from cmtouch.data.splits import SHOTS
from cmtouch.evaluate import fewshot
from cmtouch.evaluate.episode_pool import EpisodePool
from cmtouch.evaluate.fewshot import FewShotConfig, FrozenTask, fewshot_encoder, fewshot_frozen, frozen_fit_key
from cmtouch.evaluate.probes import knn, linear_probe
from cmtouch.evaluate.results import RESULT_COLUMNS, CellOutcome
from cmtouch.seeding import derive_seed

Confusions = dict[tuple[str, str, int], np.ndarray]  # (method, object, shot) → counts [c, c], rows true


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


@dataclasses.dataclass(frozen=True)
class Task:
    """One few-shot task: its result columns, the pool rows it covers (train and test) and a label per pool row.

    Attributes:
      experiment: experiment name (a results column).
      source: pretraining set name (a results column).
      target: target set name (a results column).
      labels: ``[N]`` label per pool row (object or pose id).
      rows: pool rows in the task; its classes are the distinct ``labels[rows]``.
      object_name: the pose experiment's object ("" otherwise).
    """

    experiment: str
    source: str
    target: str
    labels: np.ndarray
    rows: np.ndarray
    object_name: str = ""


@dataclasses.dataclass(frozen=True)
class Protocol:
    """The few-shot protocol: shots per class, seeds (a count 0..n-1 or explicit), the recipe, the root seed."""

    shots: Sequence[int] = SHOTS
    seeds: int | Sequence[int] = 3
    config: FewShotConfig = FewShotConfig()
    root_seed: int = 0
    progress: bool = False


@dataclasses.dataclass(frozen=True)
class Sinks:
    """What a task run gives beyond its rows, and what it may reuse.

    Attributes:
      confusions: if given, the confusion matrix of each (method, object, shot)
        summed over seeds is accumulated here.
      episodes: if given, one record per result row is appended: its key
        columns, the pool rows of the test episodes and whether each was
        classified correctly (``results.write_episodes`` stores them beside the
        CSV); an MLP cell's record carries its fit key (``frozen_fit_key``).
      known: fit key → outcome of MLP cells already computed
        (``results.known_cells``); a cell with such a key is taken from there,
        not refitted. Not used when ``confusions`` are asked for (they need predictions).
    """

    confusions: Confusions | None = None
    episodes: list[dict] | None = None
    known: Mapping[str, CellOutcome] | None = None


def split_run_kwargs(kwargs: Mapping[str, Any]) -> tuple[Protocol, Sinks]:
    """``shots``, ``seeds``, ``config``, ``root_seed``, ``progress``, ``confusions``, ``episodes``, ``known``.

    Raises:
      TypeError: another keyword.
    """
    protocol_keys = {f.name for f in dataclasses.fields(Protocol)}
    sink_keys = {f.name for f in dataclasses.fields(Sinks)}
    unknown = sorted(set(kwargs) - protocol_keys - sink_keys)
    if unknown:
        raise TypeError(f"unexpected keyword arguments {unknown}; valid: {sorted(protocol_keys | sink_keys)}")
    return (Protocol(**{k: v for k, v in kwargs.items() if k in protocol_keys}),
            Sinks(**{k: v for k, v in kwargs.items() if k in sink_keys}))


def run_task(task: Task, pool: EpisodePool, methods: Mapping[str, Method], protocol: Protocol = Protocol(),
             sinks: Sinks = Sinks()) -> pd.DataFrame:
    """Every method × shot × seed of one task: tidy results (``RESULT_COLUMNS``).

    The frozen-feature MLP fits of every cell run together
    (``fewshot_frozen_many``: equal to separate fits); probes, kNN and
    encoder fits one by one.

    Raises:
      ValueError: no seed, a shot below 1, no method, or fewer than 2 classes with test episodes.
    """
    from tqdm.auto import tqdm

    rows = _task_rows(pool, task)
    seeds = list(range(protocol.seeds)) if isinstance(protocol.seeds, int) else [int(s) for s in protocol.seeds]
    if not seeds:
        raise ValueError("need at least one seed")
    shots = sorted({int(k) for k in protocol.shots})
    if shots[0] < 1:
        raise ValueError(f"shots must be >= 1, got {shots}")
    ms = {name: _as_method(name, m) for name, m in methods.items()}
    if not ms:
        raise ValueError("no methods to evaluate")
    bar = tqdm(total=len(seeds) * len(shots) * len(ms), desc=f"{task.experiment} {task.target} {task.object_name}".strip(),
               disable=not protocol.progress)
    cells = _cells(task, rows, seeds, shots, protocol.root_seed)
    known = None if sinks.confusions is not None else sinks.known
    records = _score_cells(_Scoring(ms, pool, rows, protocol.config), cells, dataclasses.replace(sinks, known=known), bar)
    bar.close()
    return pd.DataFrame.from_records(records, columns=list(RESULT_COLUMNS))


def _as_method(name: str, method: Method) -> FrozenFeatures | TrainedEncoder:
    if isinstance(method, (FrozenFeatures, TrainedEncoder)):
        return method
    if isinstance(method, np.ndarray):
        return FrozenFeatures(method)
    raise TypeError(f"method {name!r}: expected FrozenFeatures, TrainedEncoder or ndarray, got {type(method).__name__}")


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


def _task_rows(pool: EpisodePool, task: Task) -> _TaskRows:
    """Splits a task's rows into the training pool and the test set.

    A class without held-out episodes cannot be scored: it is left out with a
    warning (``n_classes`` in every result row says how many remain).

    Raises:
      ValueError: non-integral labels, or fewer than 2 classes with test episodes.
    """
    labels = np.asarray(task.labels)
    if labels.dtype.kind == "f":
        # The release stores ids as float32; accept integral floats only.
        if not np.all(labels == np.round(labels)):
            raise ValueError(f"{task.experiment} {task.target}: labels must be integers")
        labels = labels.astype(np.int64)
    rows = np.asarray(task.rows)
    is_test = np.asarray(pool.is_test)
    where = f"{task.experiment} {task.target} {task.object_name}"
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


@dataclasses.dataclass(frozen=True)
class _Cell:
    """One (seed, shot) of a task: its result-row fields, its training rows (None: infeasible) and init seed."""

    row: dict
    train_rows: np.ndarray | None
    init_seed: int
    note: str = ""


def _cells(task: Task, rows: _TaskRows, seeds: Sequence[int], shots: Sequence[int], root_seed: int) -> list[_Cell]:
    """Every (seed, shot) cell of a task, seed-major: its subset (nested over shots) and classifier-init seed."""
    target, object_name, min_count = task.target, task.object_name, rows.min_train_count
    base = dict(experiment=task.experiment, source=task.source, target=target, object=object_name,
                n_classes=rows.classes.size, n_test=rows.test_rows.size, pretrain_seed=0)
    feasible = [k for k in shots if k <= min_count]
    cells: list[_Cell] = []
    for seed in seeds:
        # cmtouch.data.splits draws the nested, class-balanced subsets from the train rows only.
        subsets = (
            splits.nshot_subsets(rows.labels[rows.rows], feasible,
                                 seed=derive_seed(root_seed, "subset", target, object_name, str(seed)),
                                 episode_ids=cast(Sequence[int], rows.rows), pool=cast(Sequence[int], rows.train_pool))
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
    return cells


def training_subsets(task: Task, pool: EpisodePool, seeds: Sequence[int], shots: Sequence[int],
                     root_seed: int) -> dict[tuple[int, int], np.ndarray]:
    """The training rows of each feasible (shot, seed) cell of ``task``: the subsets :func:`run_task` fits on."""
    cells = _cells(task, _task_rows(pool, task), seeds, shots, root_seed)
    return {(int(c.row["shot"]), int(c.row["seed"])): c.train_rows for c in cells if c.train_rows is not None}


@dataclasses.dataclass(frozen=True)
class _Scoring:
    """What every cell of one task is scored with: the methods, the pool, the task's rows, the recipe."""

    methods: Mapping[str, FrozenFeatures | TrainedEncoder]
    pool: EpisodePool
    rows: _TaskRows
    config: FewShotConfig


def _frozen_task(s: _Scoring, name: str, method: FrozenFeatures, cell: _Cell) -> FrozenTask:
    """The frozen-feature fit (MLP or probe) of ``method`` on ``cell``'s training rows (scored on the task's test rows)."""
    feats, pool, rows = np.asarray(method.features), s.pool, s.rows
    if feats.shape[0] != len(pool):
        raise ValueError(f"method {name!r}: features have {feats.shape[0]} rows, pool {pool.name!r} has {len(pool)}")
    assert cell.train_rows is not None
    y_train = _dense_labels(rows.classes, rows.labels[cell.train_rows])
    return FrozenTask(feats[cell.train_rows], y_train, feats[rows.test_rows], rows.y_test, int(rows.classes.size),
                      cell.init_seed)


def _run_one(s: _Scoring, name: str, method: FrozenFeatures | TrainedEncoder, cell: _Cell) -> tuple[CellOutcome, np.ndarray]:
    """Trains ``method`` on ``cell``'s training rows and scores it on the task's test rows (one fit alone).

    Returns:
      (its outcome, the predicted dense labels of the test rows).
    """
    rows, pool, config, train_rows, seed = s.rows, s.pool, s.config, cell.train_rows, cell.init_seed
    assert train_rows is not None
    test_rows, y_test, n_classes = rows.test_rows, rows.y_test, rows.classes.size
    if isinstance(method, FrozenFeatures):
        task = _frozen_task(s, name, method, cell)
        if method.classifier == "mlp":
            r = fewshot_frozen(task, config=config)
            return CellOutcome(r.accuracy, r.steps, r.n_train, np.asarray(r.predictions) == y_test), r.predictions
        p = linear_probe(task) if method.classifier == "linear" else knn(task, k=method.knn_k)
        return CellOutcome(p.accuracy, 0, int(train_rows.size), np.asarray(p.predictions) == y_test), p.predictions
    if pool.inputs is None:
        raise ValueError(f"method {name!r} trains an encoder but pool {pool.name!r} has no touch inputs")
    if method.pooling is not None:
        config = dataclasses.replace(config, pooling=method.pooling)
    y_train = _dense_labels(rows.classes, rows.labels[train_rows])
    task = FrozenTask(pool.inputs[train_rows], y_train, pool.inputs[test_rows], y_test, n_classes, seed)
    r = fewshot_encoder(method.make_encoder, task, config=config)
    return CellOutcome(r.accuracy, r.steps, r.n_train, np.asarray(r.predictions) == y_test), r.predictions


_CellKey = tuple[int, str]  # (cell index, method name)


def _mlp_outcomes(s: _Scoring, cells: Sequence[_Cell], known: Mapping[str, CellOutcome] | None,
                  ) -> tuple[dict[_CellKey, str], dict[_CellKey, tuple[CellOutcome, np.ndarray | None]]]:
    """Every MLP cell's fit key and outcome (with its predictions where it was fitted here).

    The MLP fits not in ``known`` run through one ``fewshot_frozen_many``.
    """
    mlp_tasks = {(i, name): _frozen_task(s, name, m, c)
                 for i, c in enumerate(cells) if c.train_rows is not None
                 for name, m in s.methods.items() if isinstance(m, FrozenFeatures) and m.classifier == "mlp"}
    keys = {cell: frozen_fit_key(t, s.config) for cell, t in mlp_tasks.items()}
    todo = [cell for cell in mlp_tasks if known is None or keys[cell] not in known]
    y_test = s.rows.y_test
    outcomes: dict[_CellKey, tuple[CellOutcome, np.ndarray | None]] = {
        cell: (CellOutcome(r.accuracy, r.steps, r.n_train, r.predictions == y_test), r.predictions)
        for cell, r in zip(todo, fewshot.fewshot_frozen_many([mlp_tasks[cell] for cell in todo], config=s.config))}
    for cell in mlp_tasks:
        if cell not in outcomes:
            assert known is not None  # an MLP cell is left unfitted only when known holds its key
            outcomes[cell] = (known[keys[cell]], None)
    return keys, outcomes


def _score_cells(s: _Scoring, cells: Sequence[_Cell], sinks: Sinks, bar: Any) -> list[dict]:
    """Every method on every cell: one result record each, in (cell, method) order.

    The MLP fits come from ``_mlp_outcomes``; the rest run one by one.
    Outcomes and confusions are accumulated in that order.
    """
    keys, mlp = _mlp_outcomes(s, cells, sinks.known)
    out: list[dict] = []
    for i, c in enumerate(cells):
        for name, method in s.methods.items():
            if c.train_rows is None:
                out.append(dict(c.row, method=name, accuracy=np.nan, n_train=0, steps=0, note=c.note,
                                pretrain_touch_steps=method.pretrain_touch_steps))
                continue
            outcome, preds = mlp[(i, name)] if (i, name) in mlp else _run_one(s, name, method, c)
            out.append(dict(c.row, method=name, accuracy=outcome.accuracy, n_train=outcome.n_train, steps=outcome.steps,
                            note="", pretrain_touch_steps=method.pretrain_touch_steps))
            if sinks.episodes is not None:
                sinks.episodes.append(_episode_record(c, name, outcome, s.rows.test_rows, keys.get((i, name))))
            if sinks.confusions is not None:
                assert preds is not None  # known outcomes are not used when confusions are asked for
                _add_confusion(sinks.confusions, (name, c.row["object"], c.row["shot"]), s.rows.y_test, preds,
                               s.rows.classes.size)
        bar.update(len(s.methods))
    return out


def _episode_record(cell: _Cell, name: str, outcome: CellOutcome, test_rows: np.ndarray, key: str | None) -> dict:
    """The per-episode record of one result row (``results.write_episodes``)."""
    record = dict({k: cell.row[k] for k in ("experiment", "source", "target", "object", "shot", "seed")},
                  method=name, rows=test_rows, correct=outcome.correct, steps=outcome.steps, n_train=outcome.n_train)
    if key is not None:
        record["cell"] = key
    return record


def _add_confusion(confusions: Confusions, key: tuple[str, str, int], y_true: np.ndarray, y_pred: np.ndarray,
                   n_classes: int) -> None:
    """Adds the confusion matrix of one (method, object, shot) cell (rows true, columns predicted)."""
    cm = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(cm, (y_true, y_pred), 1)
    confusions[key] = confusions.get(key, 0) + cm
