"""The scaling study's YCB arm: identity and pose of every kept checkpoint, and the YCB ceiling diagnostics.

``docs/scaling.md`` ("The YCB arm") states the rule; this module applies it
with the props arm's machinery (``cmtouch.evaluate.scaling``): every kept
checkpoint of the CM-GEN runs on YCB-all and the raw features are scored on
identity (YCB within, 10-way) and on pose (per object, 60-way,
``experiments.run_pose``) by :func:`score_tasks`; :func:`task_cells` averages
pose over the objects so that a (method, shot, seed) cell is one number, as
in identity; :func:`analyse` runs ``scaling.run_table`` / ``slopes`` /
``verdicts`` per task. The ceiling diagnostics (descriptive): raw, the final
checkpoints and scratch at the largest shot count, a vision-only identity
probe on downsampled frames (:func:`frame_features`) and identity split over
pose-matched and cross-pose test episodes (:func:`pose_split`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from cmtouch.evaluate import experiments as ex
from cmtouch.evaluate import scaling
from cmtouch.evaluate import tasks as task_lib
from cmtouch.evaluate.fewshot import FewShotConfig
from cmtouch.evaluate.tasks import FrozenFeatures, Method, Protocol, Sinks, TrainedEncoder
from cmtouch.pretrain_scaling import ScalingRun, plan

IDENTITY, POSE = "identity", "pose"
TASKS: tuple[str, ...] = (IDENTITY, POSE)
#: The evaluate package's experiment behind each task.
EXPERIMENT = {IDENTITY: "within", POSE: "pose"}
#: Frames are block-averaged to this many pixels a side for the vision-only probe.
FRAME_SIDE = 8
VISION = "vision 8x8x3 mean+std"
SCRATCH = "scratch"


def ycb_runs(seeds: Sequence[int], steps: int) -> list[ScalingRun]:
    """The arm's runs: CM-GEN on YCB-all for every seed (``pretrain_scaling.plan`` with no props run)."""
    return plan([], [], 0, ycb_seeds=seeds, ycb_steps=steps)


def final_methods(runs: Sequence[ScalingRun]) -> list[str]:
    """The results' names of each run's last checkpoint."""
    return [scaling.method_name(r, r.steps) for r in runs]


def final_features(pool: ex.EpisodePool, features: Mapping[str, np.ndarray], runs: Sequence[ScalingRun]
                   ) -> dict[str, np.ndarray]:
    """Raw mean+max features and each run's last checkpoint's features (the ceiling diagnostics' methods)."""
    from cmtouch.evaluate.features import raw_features

    assert pool.inputs is not None
    return {scaling.RAW: raw_features(pool.inputs), **{m: features[m] for m in final_methods(runs)}}


def score_tasks(pool: ex.EpisodePool, features: Mapping[str, np.ndarray], protocols: Mapping[str, Protocol],
                workers: int = 2) -> pd.DataFrame:
    """Identity and pose results (``task`` column) of every feature set and raw, ``scaling.score`` per task.

    Args:
      pool: the YCB pool (touch inputs and pose ids).
      features: method name → frozen features aligned with ``pool`` (``scaling.checkpoint_features``).
      protocols: task (``identity``, ``pose``) → its protocol; a task left out is not scored.
      workers: scoring processes.
    """
    frames = [scaling.score(pool, features, protocols[t], workers=workers, experiment=EXPERIMENT[t]).assign(task=t)
              for t in TASKS if t in protocols]
    return pd.concat(frames, ignore_index=True)


def task_cells(results: pd.DataFrame, task: str) -> pd.DataFrame:
    """One row per (method, shot, seed) of ``task``: pose accuracies are averaged over the objects first.

    The rows keep the columns ``scaling.run_table`` and ``scaling.plot_accuracy`` read.
    """
    r = results[(results["task"] == task) & np.isfinite(results["accuracy"])]
    if task != POSE:
        return r.reset_index(drop=True)
    cells = (r.groupby(["method", "shot", "seed"], as_index=False)
             .agg(accuracy=("accuracy", "mean"), n_classes=("n_classes", "max"), n_test=("n_test", "sum"),
                  objects=("object", "nunique")))
    return scaling.annotate(cells).assign(task=task)


def analyse(results: pd.DataFrame, min_step: int = scaling.SLOPE_MIN_STEP
            ) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Per task: the run table (Δ₀, Δraw), the slopes (over all shots, and per shot as description), the verdicts.

    Returns:
      ``(table, slopes, verdicts)``, each with a ``task`` column first; ``slopes`` has a ``shots`` column
      (``all``: the rule's slope; a shot count: the description beside it).
    """
    tables, per_runs, verdicts = [], [], []
    for task in [t for t in TASKS if t in set(results["task"])]:
        cells = task_cells(results, task)
        table = scaling.run_table(cells)
        per_run = scaling.slopes(table, min_step)
        verdicts.append(scaling.verdicts(per_run, pooled_arms=()).assign(task=task))
        per_runs.append(per_run.assign(task=task, shots="all"))
        for shot in sorted(int(k) for k in cells["shot"].unique()):
            per_runs.append(scaling.slopes(scaling.run_table(cells, [shot]), min_step).assign(task=task, shots=str(shot)))
        tables.append(table.assign(task=task))
    table, per_run, verdict = (_task_first(pd.concat(f, ignore_index=True)) for f in (tables, per_runs, verdicts))
    return table, per_run, verdict


def _task_first(frame: pd.DataFrame) -> pd.DataFrame:
    return frame[["task", *[c for c in frame.columns if c != "task"]]]


def write(out_dir: str | os.PathLike[str], results: pd.DataFrame, table: pd.DataFrame, per_run: pd.DataFrame,
          verdict_table: pd.DataFrame, min_step: int = scaling.SLOPE_MIN_STEP) -> dict[str, Path]:
    """Writes the arm's tables under ``out_dir/tables/``: results, runs and slopes (CSV) and the verdicts (Markdown)."""
    from cmtouch.files import atomic_write_text

    tables = Path(out_dir) / "tables"
    tables.mkdir(parents=True, exist_ok=True)
    paths = {k: tables / f"ycb_scaling_{k}.{'md' if k == 'verdicts' else 'csv'}"
             for k in ("results", "runs", "slopes", "verdicts")}
    atomic_write_text(paths["results"], results.to_csv(index=False, float_format="%.6g"))
    atomic_write_text(paths["runs"], table.to_csv(index=False, float_format="%.4f"))
    atomic_write_text(paths["slopes"], per_run.to_csv(index=False, float_format="%.4f"))
    shown = verdict_table.drop(columns=["slope_mean", "slope_low", "slope_high"]).fillna("")
    header = ("# Scaling, the YCB arm: verdicts (docs/scaling.md, \"The YCB arm\")\n\nPer task (identity: 10-way; "
              "pose: 60-way per object, the mean over objects), slopes in points of accuracy per doubling of "
              f"pretraining (steps {min_step}–{int(table['pretrain_step'].max())}); levels at the last step; "
              "mean [95 % t interval over the seeds] (n = seeds).\n\n")
    atomic_write_text(paths["verdicts"], header + scaling.markdown_table(shown) + "\n")
    return paths


# --------------------------------------------------------------------------
# The ceiling diagnostics (descriptive).


def largest_shot(pool: ex.EpisodePool, task: str) -> int:
    """The largest shot count the data allows: training episodes of the smallest object (identity) or pose (pose)."""
    train = ~np.asarray(pool.is_test)
    obj = np.asarray(pool.object_id)[train]
    if task == POSE:
        assert pool.orientation_id is not None
        _, counts = np.unique(np.stack([obj, np.asarray(pool.orientation_id)[train]]), axis=1, return_counts=True)
        return int(counts.min())
    return int(np.unique(obj, return_counts=True)[1].min())


def identity(pool: ex.EpisodePool, methods: Mapping[str, Method], protocol: Protocol) -> pd.DataFrame:
    """YCB identity (within) results of ``methods`` under ``protocol``, in this process."""
    return ex.run_within(pool, methods, shots=protocol.shots, seeds=protocol.seeds, config=protocol.config,
                         root_seed=protocol.root_seed, progress=protocol.progress)


def scratch_method(pool: ex.EpisodePool, pooling: str = "mean") -> TrainedEncoder:
    """The evaluate package's scratch baseline on ``pool``: a random-init encoder behind the training split's statistics."""
    from cmtouch.evaluate.encoders import scratch_factory
    from cmtouch.evaluate.methods import target_statistics
    from cmtouch.evaluate.pools import train_inputs

    return TrainedEncoder(scratch_factory(target_statistics(train_inputs(pool))), pooling=pooling)


def frame_features(data_dir: str | os.PathLike[str], pool: ex.EpisodePool, side: int = FRAME_SIDE) -> np.ndarray:
    """Per episode of ``pool``: its frames block-averaged to ``side`` × ``side`` × 3, their mean and std over time.

    Read in the pool's order (``load_pool`` reads the same files in the same order; checked on the labels).

    Returns:
      float32 ``[N, 2 · side² · 3]`` in [0, 1] units.
    """
    from cmtouch.data.dataset import resolve_dataset
    from cmtouch.data.schema import CAMERA, OBJECT_ID

    out, obj, held = [], [], []
    for ep, is_test in resolve_dataset(Path(data_dir) / pool.name).iter_labelled("all", keys=(CAMERA,)):
        frames = np.asarray(ep[CAMERA], dtype=np.float32) / 255.0
        t, h, w, c = frames.shape
        small = frames.reshape(t, side, h // side, side, w // side, c).mean(axis=(2, 4)).reshape(t, -1)
        out.append(np.concatenate([small.mean(axis=0), small.std(axis=0)]))
        obj.append(int(np.asarray(ep[OBJECT_ID]).ravel()[0]))
        held.append(bool(is_test))
    if not (np.array_equal(obj, pool.object_id) and np.array_equal(held, pool.is_test)):
        raise ValueError(f"frame_features: the frames of {data_dir}/{pool.name} do not line up with the pool's episodes")
    return np.stack(out).astype(np.float32)


def standardise(features: np.ndarray, is_test: np.ndarray) -> np.ndarray:
    """``features`` standardised per column with the training episodes' mean and std (never a test episode)."""
    train = np.asarray(features)[~np.asarray(is_test)]
    return ((features - train.mean(axis=0)) / np.maximum(train.std(axis=0), 1e-6)).astype(np.float32)


def pose_matched(test_rows: np.ndarray, correct: np.ndarray, train_rows: np.ndarray, object_id: np.ndarray,
                 orientation_id: np.ndarray) -> dict[str, float]:
    """Accuracy over the test episodes whose (object, pose) is among the training rows' and over the rest.

    Returns:
      ``matched`` and ``cross`` accuracies (NaN where no episode falls in the group) and their episode counts.
    """
    seen = set(zip(np.asarray(object_id)[train_rows].tolist(), np.asarray(orientation_id)[train_rows].tolist()))
    pairs = zip(np.asarray(object_id)[test_rows].tolist(), np.asarray(orientation_id)[test_rows].tolist())
    matched = np.array([p in seen for p in pairs], dtype=bool)
    ok = np.asarray(correct, dtype=bool)
    mean = lambda m: float(ok[m].mean()) if m.any() else float("nan")  # noqa: E731
    return dict(matched=mean(matched), cross=mean(~matched), n_matched=float(matched.sum()),
                n_cross=float((~matched).sum()))


def pose_split(pool: ex.EpisodePool, methods: Mapping[str, Method], protocol: Protocol) -> pd.DataFrame:
    """Identity of ``methods`` per (method, shot, seed), split over pose-matched and cross-pose test episodes.

    The cells are the identity task's own (``tasks.run_task`` with an episode sink); their training rows
    are the subsets those cells drew (``tasks.training_subsets``), not re-derived.
    """
    assert pool.orientation_id is not None
    (task,) = ex.EXPERIMENT_SPECS["within"].tasks(pool.name, "all", pool)
    records: list[dict] = []
    task_lib.run_task(task, pool, methods, protocol, Sinks(episodes=records))
    seeds = list(range(protocol.seeds)) if isinstance(protocol.seeds, int) else list(protocol.seeds)
    train = task_lib.training_subsets(task, pool, seeds, sorted(protocol.shots), protocol.root_seed)
    rows = []
    for r in records:
        split = pose_matched(r["rows"], r["correct"], train[(r["shot"], r["seed"])], pool.object_id,
                             pool.orientation_id)
        rows.append(dict(method=r["method"], shot=int(r["shot"]), seed=int(r["seed"]),
                         accuracy=float(np.mean(r["correct"])), **split))
    return pd.DataFrame(rows)


@dataclasses.dataclass(frozen=True)
class CeilingParts:
    """The ceiling diagnostics' results, each tidy (``method``, ``shot``, ``seed``, ``accuracy``).

    Attributes:
      top: identity of raw and the final checkpoints at the largest shot count.
      scratch: identity of scratch at the largest shot count.
      vision: the vision-only identity probe.
      pose_cells: pose of raw and the final checkpoints at the largest shot a pose (``task_cells``).
      split: ``pose_split`` of raw and the final checkpoints.
    """

    top: pd.DataFrame
    scratch: pd.DataFrame
    vision: pd.DataFrame
    pose_cells: pd.DataFrame
    split: pd.DataFrame


def _summary(frame: pd.DataFrame, diagnostic: str, task: str, value: str = "accuracy",
             count: str | None = None) -> list[dict]:
    """One row per (method, shot): the mean of ``value`` over seeds (points) with its t interval."""
    rows = []
    for (method, shot), g in frame.groupby(["method", "shot"], sort=True):
        vals = 100 * g[value].dropna().to_numpy(dtype=float)
        if vals.size == 0:
            continue
        ci = scaling.t_interval(vals)
        rows.append(dict(diagnostic=diagnostic, task=task, method=method, shot=int(shot), seeds=int(vals.size),
                         accuracy=ci.mean, low=ci.low, high=ci.high,
                         episodes=float(g[count].mean()) if count else float(g["n_test"].mean())))
    return rows


def ceiling_table(parts: CeilingParts) -> pd.DataFrame:
    """The one table of the ceiling diagnostics: accuracy (points, mean over seeds, 95 % t interval) per row.

    ``episodes`` is the number of test episodes a cell's accuracy is over (mean over cells).
    """
    rows = (_summary(parts.top, "largest shot count", IDENTITY) + _summary(parts.scratch, "scratch, largest shot count", IDENTITY)
            + _summary(parts.pose_cells, "largest shot count (a pose; mean over objects)", POSE)
            + _summary(parts.vision, "vision-only probe (frames 8x8x3, mean+std)", IDENTITY)
            + _summary(parts.split, "pose-matched test episodes", IDENTITY, "matched", "n_matched")
            + _summary(parts.split, "cross-pose test episodes", IDENTITY, "cross", "n_cross"))
    return pd.DataFrame(rows)


def write_ceiling(out_dir: str | os.PathLike[str], table: pd.DataFrame) -> dict[str, Path]:
    """Writes ``tables/ycb_ceiling.csv`` and ``tables/ycb_ceiling.md`` under ``out_dir``."""
    from cmtouch.files import atomic_write_text

    tables = Path(out_dir) / "tables"
    tables.mkdir(parents=True, exist_ok=True)
    paths = {"csv": tables / "ycb_ceiling.csv", "md": tables / "ycb_ceiling.md"}
    atomic_write_text(paths["csv"], table.to_csv(index=False, float_format="%.4f"))
    shown = table.assign(accuracy=[scaling.Interval(a, lo, hi, n).level() for a, lo, hi, n in
                                   zip(table["accuracy"], table["low"], table["high"], table["seeds"])],
                         episodes=table["episodes"].round(1)).drop(columns=["low", "high"])
    header = ("# Scaling, the YCB arm: ceiling diagnostics (descriptive; docs/scaling.md)\n\n"
              "Accuracy in %: mean over few-shot seeds [95 % t interval over them]; shots an object (identity) "
              "or a pose (pose); episodes: test episodes a cell's accuracy is over.\n\n")
    atomic_write_text(paths["md"], header + scaling.markdown_table(shown) + "\n")
    return paths


def fewshot_protocol(config: FewShotConfig, shots: Sequence[int], seeds: int | Sequence[int]) -> Protocol:
    """A protocol of the arm's recipe at ``shots`` and ``seeds`` (root seed 0, as every task's)."""
    return Protocol(shots=list(shots), seeds=seeds, config=config)


def vision_method(data_dir: str | os.PathLike[str], pool: ex.EpisodePool) -> FrozenFeatures:
    """The vision-only probe's features: ``frame_features`` standardised with the training episodes' statistics."""
    return FrozenFeatures(standardise(frame_features(data_dir, pool), pool.is_test))
