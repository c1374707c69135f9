"""``cmtouch pretrain`` (also ``python -m cmtouch.train``, the form torchrun starts).

Every field of :class:`~cmtouch.train.config.PretrainConfig` is a flag, generated from the field (its
type, default and help: :mod:`cmtouch.train.arguments`); the few spelled otherwise keep their short
names (``--out``, ``--data``, ``--batch``, ``--threads``) beside the generated ones.
"""

from __future__ import annotations

import argparse
import sys

from cmtouch.train.arguments import Flag, add_config_arguments, config_values
from cmtouch.train.config import PretrainConfig
from cmtouch.train.distributed import die_with_launcher
from cmtouch.train.loop import DivergedError, ExistingRun, pretrain

# A run named on the command line says what it trains, for how long and where: no default for these.
REQUIRED = ("objective", "steps", "out_dir")


def parser() -> argparse.ArgumentParser:
    """The parser of ``cmtouch pretrain``: the config's fields, the data source and how to run."""
    p = argparse.ArgumentParser(prog="cmtouch pretrain", description="Cross-modal pretraining of a touch encoder.")
    src = p.add_mutually_exclusive_group(required=True)
    flags = {
        **{name: Flag(required=True) for name in REQUIRED},
        "out_dir": Flag(names=("--out", "--out-dir"), required=True),
        "data_dir": Flag(names=("--data", "--data-dir"), group=src,
                         help="dataset directory of TFRecord shards (its train split is used)"),
        "batch_size": Flag(names=("--batch", "--batch-size")),
        "num_threads": Flag(names=("--threads", "--num-threads")),
    }
    add_config_arguments(p, PretrainConfig, flags)
    src.add_argument("--synthetic", type=int, metavar="N", help="use N synthetic paired episodes (development)")
    p.add_argument("--no-resume", action="store_true", help="start over (the old checkpoints are moved aside, not deleted)")
    p.add_argument("--no-verify", action="store_true", help="trust the shards' manifest sha256s without re-hashing them (huge data)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """``cmtouch pretrain``: pretrain a touch encoder.

    Args:
      argv: command-line arguments (without the subcommand).

    Returns:
      Exit status (0 on success).
    """
    args = parser().parse_args(argv)
    from cmtouch.locks import LockedError

    if not die_with_launcher():  # a torchrun rank whose launcher is already gone
        return 1
    try:
        config = PretrainConfig(**config_values(PretrainConfig, args))
        episodes = None
        if args.synthetic is not None:
            from cmtouch.data.synthetic import synthetic_paired_episodes

            episodes = synthetic_paired_episodes(args.synthetic, config.seq_len, config.seed)
        path = pretrain(config, episodes, existing=ExistingRun(resume=not args.no_resume),
                        progress=not args.no_progress, verify=not args.no_verify)
    except (ValueError, FileNotFoundError, argparse.ArgumentTypeError, LockedError) as e:
        print(f"cmtouch pretrain: error: {e}", file=sys.stderr, flush=True)
        return 2
    except DivergedError as e:
        print(f"cmtouch pretrain: error: {str(e).removeprefix('pretrain: ')}", file=sys.stderr, flush=True)
        return 1
    except OSError as e:  # a full disk: checkpoints are written atomically, the last complete one is intact
        from cmtouch.files import os_error_line

        print(f"cmtouch pretrain: error: {os_error_line(e, 'rerun the same command to resume')}", file=sys.stderr,
              flush=True)
        return 1
    print(path)
    return 0
