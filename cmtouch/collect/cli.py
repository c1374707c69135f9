"""``cmtouch collect``: collect episodes into official-schema TFRecord shards.

Usage::

    cmtouch collect --dataset {props,ycb} --per-class N --out DIR
        [--per-pose M] [--classes 0,5,7 | set1 | mug,banana] [--seed S]
        [--workers K] [--policy NAME] [--executor local|ray]
        [--episode-steps T] [--no-render] [--shard-size S]
        [--test-per-class N] [--max-attempts A] [--quiet]

Rerunning the same command resumes an interrupted collection; a larger
``--per-class`` adds the missing episodes; ``--classes`` subsets are views
of one collection (same ids, same bytes). See :mod:`cmtouch.collect.runner`.
"""

from __future__ import annotations

import argparse
import sys

from cmtouch.collect import config as cfg
from cmtouch.collect.config import CollectConfig
from cmtouch.data.objects import NUM_CLASSES

__all__ = ["build_parser", "config_from_args", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``cmtouch collect``."""
    p = argparse.ArgumentParser(prog="cmtouch collect", description=__doc__.split("\n")[0])
    p.add_argument("--dataset", required=True, choices=sorted(NUM_CLASSES), help="props (48) or ycb (10 × 60 poses)")
    p.add_argument("--per-class", type=int, help="episodes per class (YCB: spread evenly over the 60 poses)")
    p.add_argument("--per-pose", type=int, help="YCB: episodes per (object, pose) cell (= --per-class 60·M)")
    p.add_argument("--out", required=True, help="dataset directory (created; rerun into it to resume or grow)")
    p.add_argument("--classes", help="comma-separated class ids, YCB names, or all/set1/set2 (default: all)")
    p.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    p.add_argument("--workers", type=int, help="parallel workers (default: all cores; 1 = in this process)")
    p.add_argument("--policy", help="exploration policy (default: the best measured; see policies.py)")
    p.add_argument("--executor", choices=cfg.EXECUTORS, default="local",
                   help="local processes, or Ray (cluster at RAY_ADDRESS, else a local instance)")
    p.add_argument("--episode-steps", type=int, default=200, help="steps per episode (default 200)")
    p.add_argument("--no-render", action="store_true",
                   help="no camera frames (a 1×1 placeholder camera is stored; touch-only data)")
    p.add_argument("--render-samples", type=int, default=CollectConfig.render_samples,
                   help=f"offscreen multisamples of the camera (default {CollectConfig.render_samples}; "
                        "docs/render_setting.md)")
    p.add_argument("--shard-size", type=int, default=cfg.DEFAULT_SHARD_SIZE,
                   help=f"episodes per shard (default {cfg.DEFAULT_SHARD_SIZE})")
    p.add_argument("--test-per-class", type=int,
                   help="fixed test episodes per class (default: " +
                   ", ".join(f"{k} {v}" for k, v in cfg.DEFAULT_TEST_PER_CLASS.items()) + ")")
    p.add_argument("--max-attempts", type=int, default=4,
                   help="tries per episode when the physics diverges (default 4)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def config_from_args(args: argparse.Namespace) -> CollectConfig:
    """Builds the :class:`CollectConfig` of parsed arguments.

    Raises:
      ValueError: invalid values (the message names the option).
    """
    return CollectConfig(
        dataset=args.dataset,
        per_class=args.per_class,
        per_pose=args.per_pose,
        classes=cfg.parse_classes(args.dataset, args.classes),
        seed=args.seed,
        policy=args.policy,
        episode_steps=args.episode_steps,
        render=not args.no_render,
        render_samples=args.render_samples,
        workers=args.workers,
        executor=args.executor,
        shard_size=args.shard_size,
        test_per_class=args.test_per_class,
        max_attempts=args.max_attempts,
    )


def main(argv: list[str]) -> int:
    """Runs ``cmtouch collect``.

    Args:
      argv: arguments after ``collect``.

    Returns:
      0 on success, 1 when the collection failed or was refused (the message
      says why; nothing already collected is lost), 2 on a usage error.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits 2 on usage errors, 0 on --help.
        return int(e.code or 0)
    try:
        config = config_from_args(args)
    except ValueError as e:
        print(f"cmtouch collect: error: {e}", file=sys.stderr)
        return 2
    from cmtouch.collect.runner import CollectError, collect
    from cmtouch.data.manifest import ManifestError

    try:
        manifest = collect(config, args.out, progress=not args.quiet)
    except (CollectError, ManifestError, ValueError) as e:  # ConfigMismatchError is a ValueError.
        print(f"cmtouch collect: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # a read-only --out, a full disk: the shards already committed stay listed and intact
        from cmtouch.files import os_error_line

        print(f"cmtouch collect: error: {os_error_line(e, 'rerun the same command to resume')}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("cmtouch collect: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    counts = manifest.counts_per_class()
    inst = manifest.instability()
    print(
        f"{args.out}: {manifest.num_episodes()} episodes of {len(counts)} classes in {len(manifest.shards)} shards"
        f" ({'complete' if manifest.complete else 'incomplete'}); policy {manifest.identity['policy']};"
        f" {inst['unstable_attempts']} unstable attempts, {inst['episodes_retried']} episodes retried"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
