"""``cmtouch fewshot``: run one few-shot experiment and write its results.

    cmtouch fewshot --experiment within --objective all --data DATA --checkpoints CKPTS --out OUT
    cmtouch fewshot --experiment pose --objective gen --objective raw --shots 1 10 --seeds 3 ...

Methods (``--objective``, repeatable, or ``all``): the seven objectives
(``l3 cmdc tcn cmc cpc cpc_h gen``, paper spellings accepted) on frozen
features of their pretrained checkpoints, and the baselines ``raw`` (mean and
max over time of the inputs), ``scratch`` (encoder + MLP from random init on
the few-shot labels) and ``random`` (frozen randomly initialised encoder).
``--finetune`` adds ``<objective>+finetune`` (encoder and MLP trained together
from the pretrained init); ``--probes`` adds ``<objective>+linear`` and
``<objective>+knn`` on the same frozen features.

``--data`` and ``--checkpoints`` are laid out as :mod:`cmtouch.evaluate.run` describes, which also
states the input rule (the target task's training statistics for every encoder) and the random encoder
(the paired step 0).

Outputs in ``--out``: ``<experiment>.csv`` (tidy results), ``<experiment>_episodes.npz`` (every test
episode's outcome, which the verdicts resample), for pose also
``pose_confusion.npz``. ``cmtouch fewshot`` is this command with ``--report``
(the tables, figures and findings of this run under ``--out/report``), which
``cmtouch.report.fewshot_cli`` adds above it: evaluation writes results, the
report reads them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from cmtouch.evaluate import experiments as ex
from cmtouch.evaluate.features import POOLINGS
from cmtouch.evaluate.fewshot import FewShotConfig
from cmtouch.evaluate.run import BASELINES, RunOptions, canonical_method, run_experiment
from cmtouch.train.arguments import Flag, add_config_arguments, config_values

if TYPE_CHECKING:
    import pandas as pd

    from cmtouch.evaluate.tasks import Confusions


def _objectives() -> tuple[str, ...]:
    from cmtouch.objectives.registry import OBJECTIVES

    return OBJECTIVES


def parser() -> argparse.ArgumentParser:
    """The parser of ``cmtouch fewshot``: the experiment, its methods and inputs, and every
    :class:`FewShotConfig` field as a flag generated from the field (type, default, docstring help)."""
    p = argparse.ArgumentParser(prog="cmtouch fewshot", description=__doc__.split("\n\n")[0])
    p.add_argument("--experiment", required=True, help=f"one of: {', '.join(ex.EXPERIMENTS)}")
    p.add_argument("--objective", action="append", required=True,
                   help="objective or baseline (raw, scratch, random); repeatable; 'all' = every one")
    p.add_argument("--dataset", choices=ex.DATASETS, action="append",
                   help="within/unseen: evaluated dataset; cross: pretraining dataset (default: both)")
    # The run's defaults are RunOptions': the command line repeats none of them.
    p.add_argument("--shots", type=int, nargs="+", default=list(RunOptions.shots))
    p.add_argument("--seeds", type=int, default=RunOptions.seeds, help="few-shot seeds (subset draw + classifier init)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--data", type=Path, help="dataset root (see module doc)")
    p.add_argument("--checkpoints", type=Path, help="pretraining checkpoint root (see module doc)")
    p.add_argument("--cache", type=Path, help="feature cache dir (default: OUT/features)")
    p.add_argument("--feature-variants", action="store_true", help="also report the other episode features (<method>@<pooling>)")
    p.add_argument("--no-source-variants", dest="source_variants", action="store_false",
                   help="unseen / cross: do not also report the frozen encoders under the source set's input statistics "
                        "(<method>~src)")
    p.add_argument("--pretrain-steps", type=int, default=RunOptions.pretrain_steps,
                   help="checkpoint step (default: each run's configured final step)")
    p.add_argument("--pretrain-seeds", type=int, nargs="+", default=list(RunOptions.pretrain_seeds),
                   help="pretraining seeds to evaluate")
    p.add_argument("--root-seed", type=int, default=RunOptions.root_seed)
    p.add_argument("--finetune", action="store_true", help="add <objective>+finetune")
    p.add_argument("--probes", action="store_true", help="add <objective>+linear and <objective>+knn")
    p.add_argument("--progress", action="store_true")
    add_config_arguments(p, FewShotConfig, {
        "pooling": Flag(choices=("auto", *POOLINGS),
                        help="headline episode feature; auto = chosen on validation episodes by the within experiment"),
    })
    return p


def main(argv: list[str]) -> int:
    """Entry point of the experiment run (``cmtouch fewshot`` without ``--report``).

    Args:
      argv: arguments after ``fewshot``.

    Returns:
      0 on success, 2 on a usage error.
    """
    return execute(parser().parse_args(argv))[0]


def execute(args: argparse.Namespace) -> tuple[int, tuple[pd.DataFrame, Confusions] | None]:
    """Runs the experiment ``args`` describe: (exit status, its results and confusions; None on an error)."""
    try:
        names, config = _methods_and_config(args)
    except ValueError as e:
        print(f"cmtouch fewshot: {e}", file=sys.stderr)
        return 2, None
    try:
        outcome = run_experiment(args.experiment, names, RunOptions(
            data=args.data, checkpoints=args.checkpoints, out=args.out, datasets=args.dataset, shots=args.shots,
            seeds=args.seeds, config=config, cache=args.cache, root_seed=args.root_seed, finetune=args.finetune,
            probes=args.probes, progress=args.progress, pretrain_steps=args.pretrain_steps,
            pretrain_seeds=args.pretrain_seeds, feature_variants=args.feature_variants,
            source_variants=args.source_variants))
    except FileNotFoundError as e:  # a missing dataset or checkpoint: its own message names it
        print(f"cmtouch fewshot: error: {e}", file=sys.stderr)
        return 2, None
    except OSError as e:  # a full disk or an unwritable output: the path, the cause and what to do
        from cmtouch.files import os_error_line

        print(f"cmtouch fewshot: error: {os_error_line(e, 'rerun the same command (cached features are kept)')}",
              file=sys.stderr)
        return 2, None
    except ValueError as e:  # bad data or checkpoint: one line, named
        print(f"cmtouch fewshot: error: {e}", file=sys.stderr)
        return 2, None
    print(f"wrote {args.out / f'{args.experiment}.csv'} ({len(outcome[0])} rows)")
    return 0, outcome


def _methods_and_config(args: argparse.Namespace) -> tuple[list[str], FewShotConfig]:
    """The canonical method names and the recipe of ``args``.

    Raises:
      ValueError: an unknown experiment, method or recipe value, or a missing ``--data`` / ``--checkpoints``.
    """
    if args.experiment not in ex.EXPERIMENTS:
        raise ValueError(f"unknown experiment {args.experiment!r}; valid: {', '.join(ex.EXPERIMENTS)}")
    names: list[str] = []
    for o in args.objective:
        names += list(_objectives()) + list(BASELINES) if o == "all" else [canonical_method(o)]
    names = list(dict.fromkeys(names))
    config = FewShotConfig(**config_values(FewShotConfig, args))
    if args.data is None:
        raise ValueError("--data is required")
    needs_ckpt = [n for n in names if n not in BASELINES]
    if needs_ckpt and args.checkpoints is None:
        raise ValueError(f"--checkpoints is required for {', '.join(needs_ckpt)}")
    return names, config
