"""The pretraining runs of one objective: which runs, where each lives, how long, which checkpoints it keeps.

Notebook 02 (papermill runs it once per objective) pretrains the touch encoder
on the training split of every dataset × object set — {props, ycb} × {all,
set1, set2} — the ``all`` runs with every pretraining seed, the set runs with
the first unless ``set_seeds`` says otherwise (:func:`plan_runs`), each in
:func:`run_dir` (the one place that knows the layout; evaluation finds its
checkpoints there). Every run keeps its step-0 checkpoint, the untrained
encoder: the random-encoder baseline of every experiment is the step 0 of the
same source and pretraining seed (:func:`kept_steps`). The ``all`` runs also
keep log-spaced checkpoints (:func:`log_spaced_steps`) for the compute curve.
:func:`pretrain_runs` runs (or resumes) them all with one recipe, in ``workers``
processes of one torch thread each (:func:`train_side_by_side`; on 2 cores two
one-thread processes finish in about half the time, two threads in one
process do not).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from cmtouch.train import PretrainConfig

#: One pretraining run: (dataset, object set, pretraining seed).
Run = tuple[str, str, int]


def run_dir(root: str | Path, objective: str, dataset: str, subset: str, pretrain_seed: int = 0) -> Path:
    """The pretraining directory of (objective, dataset, subset, seed) — the one place that knows the layout.

    Seed 0 is ``<objective>/<dataset>-<subset>``; other pretraining seeds add ``-seed<N>``.
    """
    name = f"{dataset}-{subset}" + (f"-seed{pretrain_seed}" if pretrain_seed else "")
    return Path(root) / objective / name


def log_spaced_steps(total: int, n: int = 5) -> tuple[int, ...]:
    """0 plus ``n - 1`` roughly log-spaced steps ending at ``total`` (e.g. 2000, 5 → 0, 60, 250, 1000, 2000)."""
    if total < 1 or n < 2:
        raise ValueError(f"need total >= 1 and n >= 2, got {total}, {n}")
    inner = np.geomspace(max(1.0, total / 2 ** (2 * (n - 2))), total, n - 1)
    steps = sorted({0, *(int(round(s)) for s in inner), int(total)})
    return tuple(steps)


def plan_runs(datasets: Sequence[str], object_sets: Sequence[str], seeds: Sequence[int],
              set_seeds: Sequence[int] | None = None) -> list[Run]:
    """The runs of one objective, dataset by dataset: ``all`` with every seed, the other sets with ``set_seeds``.

    ``set_seeds`` None: the first of ``seeds`` (one pretraining seed, which
    leaves the unseen experiment's verdicts "insufficient replication").
    """
    sets = list(seeds[:1] if set_seeds is None else set_seeds)
    return [(ds, s, p) for ds in datasets for s in object_sets for p in (seeds if s == "all" else sets)]


def kept_steps(object_set: str, n_steps: int, curve_points: int) -> tuple[int, ...]:
    """The checkpoints a run keeps besides its last: step 0 always; the compute curve's for ``all`` runs."""
    if object_set == "all" and curve_points:
        return tuple(sorted({0, *log_spaced_steps(n_steps, curve_points)}))
    return (0,)


def run_steps(dataset: str, object_set: str, steps: int, dataset_steps: Mapping[str, int] | None = None,
              set_steps: int | None = None) -> int:
    """A run's optimizer steps: ``dataset_steps[dataset]`` (else ``steps``) for ``all``; ``set_steps`` (else that) for a set."""
    all_steps = (dataset_steps or {}).get(dataset, steps)
    return all_steps if object_set == "all" else (set_steps or all_steps)


def pretrain_runs(
    recipe: PretrainConfig,
    root: Path,
    runs: Sequence[Run],
    *,
    dataset_steps: Mapping[str, int] | None = None,
    set_steps: int | None = None,
    curve_points: int = 0,
    synthetic_episodes: int = 0,
    workers: int = 1,
    report: Callable[[str], None] = print,
) -> dict[Run, Path]:
    """Runs (or resumes) every run with one recipe; returns each run's final checkpoint.

    A finished run returns at once; a run directory left by other parameters
    is moved aside to ``<dir>.replaced-N``, not deleted. A dataset's training
    episodes are read once for all its runs, and only when one still trains.
    No run draws its own ``loss.png``: the caller plots every run's ``loss.csv``
    in one figure (notebooks 02 and 07).

    Args:
      recipe: a ``cmtouch.train.PretrainConfig`` with the objective and the
        training recipe (batch, sequence, vision steps, learning rate, device,
        ...); its ``steps`` are the ``all`` runs'. Each run sets its own
        ``out_dir``, ``steps``, ``seed``, ``keep_steps``, ``data_dir`` and ``classes``.
      root: the preset's artifacts: reads ``root/data/<dataset>``, writes
        ``root/pretrain/<objective>/...`` (:func:`run_dir`).
      runs: :func:`plan_runs` output.
      dataset_steps, set_steps: per-dataset steps of the ``all`` runs and the
        steps of the set runs (:func:`run_steps`).
      curve_points: checkpoints the ``all`` runs keep for the compute curve (0: step 0 only, as every run).
      synthetic_episodes: > 0 trains on that many synthetic paired episodes instead (no dataset read).
      workers: > 1 trains the dataset runs in that many processes (:func:`train_side_by_side`),
        the longest first; the checkpoints are the same as one process writes.
      report: called with one line per finished run when ``workers`` > 1.

    Returns:
      Run → the path of its checkpoint at its final step.
    """
    from cmtouch.data import objects
    from cmtouch.train import ExistingRun, pretrain

    checkpoints: dict[Run, Path] = {}
    configs: dict[Run, PretrainConfig] = {}
    for run in runs:
        dataset, object_set, seed = run
        n_steps = run_steps(dataset, object_set, recipe.steps, dataset_steps, set_steps)
        configs[run] = dataclasses.replace(
            recipe, out_dir=str(run_dir(root / "pretrain", recipe.objective, dataset, object_set, seed)),
            steps=n_steps, seed=seed, keep_steps=kept_steps(object_set, n_steps, curve_points), plot_loss=False,
            data_dir=None if synthetic_episodes else str(root / "data" / dataset),
            classes=None if synthetic_episodes else tuple(objects.object_set(dataset, object_set)))
    if workers > 1 and not synthetic_episodes:
        order = sorted(runs, key=lambda r: (-configs[r].steps, r[0] != "props", r))
        paths = train_side_by_side([configs[r] for r in order], workers, report)
        return {run: paths[configs[run].out_dir] for run in runs}
    for run in runs:
        config = configs[run]
        loaded = None  # a dataset run streams its frames from the dataset's frame cache (built once, shared)
        if config.data_dir is None:
            from cmtouch.data.synthetic import synthetic_paired_episodes

            loaded = synthetic_paired_episodes(synthetic_episodes, recipe.seq_len, run[2], image_size=recipe.image_size)
        checkpoints[run] = pretrain(config, loaded, existing=ExistingRun(on_config_change="replace"))
    return checkpoints


def _train_one(config_dict: dict[str, Any]) -> tuple[str, float]:
    """A worker's job: (resume and) finish one run; returns its final checkpoint and the seconds it took."""
    from cmtouch.train import ExistingRun, PretrainConfig, pretrain

    config = PretrainConfig.from_dict(config_dict)
    start = time.perf_counter()
    # Frames from the dataset's frame cache: every process and run shares one decoded copy on disk.
    final = pretrain(config, None, existing=ExistingRun(on_config_change="replace"), progress=False)
    return str(final), time.perf_counter() - start


def train_side_by_side(configs: Sequence[PretrainConfig], workers: int,
                       report: Callable[[str], None] = print) -> dict[str, Path]:
    """Trains (or resumes) each config in one of ``workers`` spawned processes, in the given order.

    Each run is the function of its config alone, so the checkpoints equal
    those of one process (tested). A finished run returns at once; a run
    directory of other parameters is moved aside (``ExistingRun(on_config_change="replace")``).
    Order the configs longest first, grouped by dataset, so that each process
    switches dataset rarely.

    Returns:
      ``out_dir`` → the run's final checkpoint.
    """
    done: dict[str, Path] = {}
    if workers <= 1:
        for config in configs:
            path, seconds = _train_one(config.to_dict())
            done[str(config.out_dir)] = Path(path)
            report(f"{config.out_dir}: {config.steps} steps done ({seconds / 60:.1f} min)")
        return done
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(_train_one, c.to_dict()): c for c in configs}
        for future in as_completed(futures):
            config = futures[future]
            path, seconds = future.result()
            done[str(config.out_dir)] = Path(path)
            report(f"{Path(str(config.out_dir)).name} ({config.objective}): {config.steps} steps done "
                   f"({seconds / 60:.1f} min; {len(done)}/{len(configs)} runs)")
    return done
