"""Batched frozen-feature few-shot fits against separate fits, in one process (A/B on a busy machine).

Two measurements, both at the small preset's recipe (MLP [256, 256, c], Adam
lr 1e-3, minibatch 64, 300 steps, early stopping every 50 steps, patience 3):

* ``group``: ``M`` fits of one shape (props 5-shot: 48 classes, 240
  episodes, 128 features, no validation) run one by one, then as stacks of
  ``g`` models (``fewshot._fit_group``); ratio = separate seconds / stacked
  seconds per size ``g``. This is what chooses ``FewShotConfig.fit_group``.
* ``task``: a props-within-like task (several feature sets × shots 1, 5, 20 ×
  3 seeds, with the validation carve, early stopping and refit) through
  ``fewshot_frozen_many`` at ``fit_group`` 1 (separate fits) and at the
  chosen sizes; the results are checked equal (predictions, steps).

Variants alternate (A, B, A, B, …) and the best of ``--repeats`` is kept, so
background load hits them alike. Prints a table; ``--csv`` writes it.

Usage:
  python benchmarks/fewshot_batching.py --quick          # < 2 min
  python benchmarks/fewshot_batching.py --sizes 3 9 27 81 --csv out.csv
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cmtouch.evaluate import fewshot as FS  # noqa: E402
from cmtouch.evaluate import fit_loop, stacked  # noqa: E402

RECIPE: dict[str, Any] = dict(steps=300, lr=1e-3, batch_size=64, patience=3, eval_every=50, num_threads=1)


def _features(c: int, dim: int, k: int, n_test: int, seed: int) -> FS.FrozenTask:
    """A ``c``-way task with ``k`` shots: Gaussian classes, overlapping enough that early stopping acts."""
    rng = np.random.default_rng(seed)
    centers = rng.normal(size=(c, dim)) * 0.15
    y, yt = np.repeat(np.arange(c), k), np.repeat(np.arange(c), n_test)
    x = (centers[y] + rng.normal(size=(y.size, dim))).astype(np.float32)
    xt = (centers[yt] + rng.normal(size=(yt.size, dim))).astype(np.float32)
    return FS.FrozenTask(x, y, xt, yt, c, seed)


def _jobs(tasks: list[FS.FrozenTask], config: FS.FewShotConfig, steps: int) -> list[fit_loop.FitJob]:
    dev = torch.device(config.device)
    out = []
    for t in tasks:
        p = FS._prepare(t, config, dev)
        out.append(fit_loop.FitJob(p.fresh(), p.x, p.y, steps, fit_loop.generator(p.seed, dev), None))
    return out


def group_ratios(sizes: list[int], models: int, steps: int, repeats: int) -> list[dict]:
    """Separate vs stacked seconds for ``models`` same-shape fits, per stack size."""
    config = FS.FewShotConfig(**RECIPE)
    tasks = [_features(48, 128, 5, 1, seed) for seed in range(models)]
    recipe = fit_loop.FitRecipe(config.batch_size, config.lr, config.eval_every, config.patience,
                                config.eval_batch_size)
    best: dict[int, float] = {}
    for _ in range(repeats):
        for g in [1, *sizes]:
            jobs = _jobs(tasks, config, steps)
            t0 = time.perf_counter()
            if g == 1:
                for j in jobs:
                    fit_loop.fit(j, recipe)
            else:
                for i in range(0, len(jobs), g):
                    stacked.fit_group(jobs[i:i + g], recipe)
            best[g] = min(best.get(g, float("inf")), time.perf_counter() - t0)
    return [dict(kind="group", size=g, fits=models, steps=steps, seconds=round(best[g], 3),
                 ms_per_fit_step=round(1e3 * best[g] / (models * steps), 4), ratio=round(best[1] / best[g], 3))
            for g in [1, *sizes]]


def task_ratios(sizes: list[int], feature_sets: int, repeats: int, steps: int) -> list[dict]:
    """``fewshot_frozen_many`` on a within-like task at ``fit_group`` 1 and each size; results checked equal."""
    recipe = dict(RECIPE, steps=steps, eval_every=max(1, steps // 6))
    tasks = [_features(48, 128, k, 2, 100 * f + s) for f in range(feature_sets) for k in (1, 5, 20) for s in range(3)]
    best: dict[int, float] = {}
    results: dict[int, list[FS.FewShotResult]] = {}
    for _ in range(repeats):
        for g in [1, *sizes]:
            t0 = time.perf_counter()
            results[g] = FS.fewshot_frozen_many(tasks, config=FS.FewShotConfig(**recipe, fit_group=g))
            best[g] = min(best.get(g, float("inf")), time.perf_counter() - t0)
    for g in sizes:
        same = all(np.array_equal(a.predictions, b.predictions) and a.steps == b.steps
                   for a, b in zip(results[1], results[g]))
        if not same:
            raise AssertionError(f"fit_group {g}: results differ from separate fits")
    used = sorted({r.steps for r in results[1]})
    return [dict(kind="task", size=g, fits=len(tasks), steps=f"{used[0]}-{used[-1]}", seconds=round(best[g], 3),
                 ms_per_fit_step="", ratio=round(best[1] / best[g], 3)) for g in [1, *sizes]]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="fewer steps and repeats (< 2 min on a busy 2-core CPU)")
    p.add_argument("--sizes", type=int, nargs="+", default=[3, 6, 9, 18, 27])
    p.add_argument("--models", type=int, default=54, help="same-shape fits of the group measurement")
    p.add_argument("--feature-sets", type=int, default=2, help="feature sets of the task measurement")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--quick-steps", type=int, default=60, help="steps per fit with --quick")
    p.add_argument("--csv", type=Path)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    steps, repeats = (args.quick_steps, 1) if args.quick else (int(RECIPE["steps"]), args.repeats)
    rows = group_ratios(args.sizes, args.models, steps, repeats)
    print(rows, flush=True)
    rows += task_ratios([s for s in args.sizes if s > 1], args.feature_sets, repeats, steps)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread, load average {load:.2f}")
    cols = list(rows[0])
    print("  ".join(f"{c:>15}" for c in cols))
    for r in rows:
        print("  ".join(f"{r[c]!s:>15}" for c in cols))
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=[*cols, "load"])
            w.writeheader()
            w.writerows(dict(r, load=round(load, 2)) for r in rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
