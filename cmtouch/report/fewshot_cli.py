"""``cmtouch fewshot``: the few-shot run of :mod:`cmtouch.evaluate.cli`, and with ``--report`` its report.

``--report`` writes the tables, figures and findings of this run under
``--out/report``. The command sits here, above both packages: evaluation
writes results, the report reads them (``cmtouch.evaluate`` never imports
``cmtouch.report``).
"""

from __future__ import annotations

import argparse

from cmtouch.evaluate import cli as fewshot
from cmtouch.evaluate import experiments as ex


def parser() -> argparse.ArgumentParser:
    """The experiment run's parser (:func:`cmtouch.evaluate.cli.parser`) with ``--report``."""
    p = fewshot.parser()
    p.add_argument("--report", action="store_true", help="also write tables, figures and findings to OUT/report")
    return p


def main(argv: list[str]) -> int:
    """Entry point of ``cmtouch fewshot``.

    Args:
      argv: arguments after ``fewshot``.

    Returns:
      0 on success, 2 on a usage error.
    """
    args = parser().parse_args(argv)
    rc, outcome = fewshot.execute(args)
    if rc or not args.report or outcome is None:
        return rc
    from cmtouch.report import claims, radar, tables

    results, confusions = outcome
    rep = args.out / "report"
    tables.write_all(results, rep, shots=args.shots)
    radar.write_all(results, rep, confusions or None)
    claims.write_findings(results, rep, episodes=ex.read_episodes(ex.episodes_path(args.out / f"{args.experiment}.csv")))
    print(f"wrote report to {rep}")
    return 0
