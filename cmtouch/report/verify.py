"""Reproduction you can check: rerun a preset and compare it with the committed record.

``make verify PRESET=smoke`` (or ``python -m cmtouch.report.verify --preset
smoke``) reruns the whole preset into a temporary directory
(:func:`cmtouch.pipeline.run` with its own ``runs/``, ``figures/`` and
``artifacts/``), then compares the rerun's results with the committed
``figures/<preset>/`` and prints, per table, what matched and what did not.
The exit status is 1 on any real mismatch, 0 when everything is within
tolerance. ``--compare-only DIR`` compares an existing rerun without running anything:
``DIR`` holds ``figures/`` and ``artifacts/`` (a kept rerun), or is a
checkout or clone that ran the preset (``figures/<preset>/``,
``artifacts/<preset>/``), or is a figures directory itself.

What is compared, and within what:

* **Contact statistics** (``collect_contact_stats_<dataset>.csv``, one row a
  policy, a single seed): the fractions and rates (``frac_*``, ``rate_*``,
  ``coverage``) within an absolute :data:`CONTACT_ABS_TOL` (0.05),
  ``mean_fingertips`` within :data:`FINGERTIPS_ABS_TOL` (0.25 of 5
  fingertips), ``episodes`` exactly.
* **Informativeness** (the touch-only classifier's accuracy by shots, from
  ``figures/<preset>/collect_informativeness_<dataset>.csv`` or else
  ``<artifacts>/data/<dataset>/informativeness.csv``): per shot, the means
  over seeds within ``max(2·sqrt(se₁² + se₂²), 0.05)``, where ``se`` is the
  standard error over seeds (std/√n) and, with one seed, the binomial
  ``sqrt(p(1 − p)/n_test)``; the split sizes (``n_train``, ``n_test``,
  ``n_classes``) exactly. A reference without one is reported as not
  compared, not as a mismatch.
* **Few-shot accuracies** (every ``tables/*_cells.csv``: mean, std, number
  of seeds and test episodes per cell, in %): ``|Δmean| ≤ max(2·sqrt(se₁² +
  se₂²), floor)`` with ``se² = max(std², g²)/n_seeds``, where ``g =
  100·sqrt(p̃(1 − p̃)/n_test)`` is the spread that the cell's test set alone
  allows a seed (``p̃ = (p·n_test + ½)/(n_test + 1)``; a tiny test set moves in
  steps of one episode, 12.5 points at 8, and two seeds can agree by chance,
  std 0), ``floor`` = :data:`CELL_FLOOR` (5 points; ``--floor``); the same
  number of seeds, and a cell that is empty (not evaluated) in one is empty in
  the other. A table without ``n_test`` (no column, or 0) uses ``se = std/√n``
  (or the other side's ``n_test``).
* **Claim verdicts** (``tables/findings.csv``): equal, claim by claim.

Rows or files present on one side only are mismatches. Example::

    make verify PRESET=smoke
    python -m cmtouch.report.verify --preset smoke --compare-only /tmp/cmtouch-verify-smoke-x1y2
"""

from __future__ import annotations

import argparse
import csv
import math
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "CELL_FLOOR", "CONTACT_ABS_TOL", "FINGERTIPS_ABS_TOL", "INFORMATIVENESS_FLOOR", "Rerun", "TableResult",
    "compare_cells", "compare_contact_stats", "compare_dirs", "compare_findings", "compare_informativeness",
    "format_report", "main",
]

#: Absolute tolerance on the contact statistics' fractions and rates (0–1).
CONTACT_ABS_TOL = 0.05
#: Absolute tolerance on the mean number of fingertips in contact (0–5).
FINGERTIPS_ABS_TOL = 0.25
#: The least tolerance on a few-shot cell, in accuracy points (%).
CELL_FLOOR = 5.0
#: The least tolerance on an informativeness accuracy (0–1).
INFORMATIVENESS_FLOOR = 0.05
#: Mismatches printed per table (the count is always complete).
SHOWN = 25


@dataclass
class TableResult:
    """The comparison of one table (a file, or a pair of files).

    Attributes:
      name: the file, relative to the figures directory.
      rule: the tolerance applied, in words.
      matched: how many entries (cells, rows × columns, claims) matched.
      mismatches: one line per entry that did not.
      skipped: why the table was not compared (None: it was).
    """

    name: str
    rule: str = ""
    matched: int = 0
    mismatches: list[str] = field(default_factory=list)
    skipped: str | None = None

    @property
    def ok(self) -> bool:
        return not self.mismatches


def _read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _float(value: str | None) -> float | None:
    if value is None or value.strip() == "":
        return None
    x = float(value)
    return None if math.isnan(x) else x


def _fmt(x: float | None) -> str:
    return "empty" if x is None else f"{x:.4g}"


def _missing_or_extra(name: str, ref: Iterable, new: Iterable, what: str, result: TableResult) -> None:
    ref, new = set(ref), set(new)
    for k in sorted(ref - new, key=str):
        result.mismatches.append(f"{what} {k}: in the reference, missing from the rerun")
    for k in sorted(new - ref, key=str):
        result.mismatches.append(f"{what} {k}: in the rerun only")


# -- contact statistics --------------------------------------------------------------


def compare_contact_stats(ref: Path, new: Path, name: str | None = None) -> TableResult:
    """One policy a row: fractions within :data:`CONTACT_ABS_TOL`, fingertips within
    :data:`FINGERTIPS_ABS_TOL`, ``episodes`` exactly."""
    r = TableResult(name or ref.name, f"|Δ| ≤ {CONTACT_ABS_TOL} (fractions, rates, coverage), "
                                      f"≤ {FINGERTIPS_ABS_TOL} (mean_fingertips), episodes equal; one seed")
    a = {row["policy"]: row for row in _read(ref)}
    b = {row["policy"]: row for row in _read(new)}
    _missing_or_extra(r.name, a, b, "policy", r)
    for policy in sorted(set(a) & set(b)):
        for col, x in a[policy].items():
            if col == "policy":
                continue
            if col not in b[policy]:
                r.mismatches.append(f"{policy}.{col}: column missing from the rerun")
                continue
            va, vb = _float(x), _float(b[policy][col])
            if col == "episodes":
                good, tol = va == vb, 0.0
            else:
                tol = FINGERTIPS_ABS_TOL if col == "mean_fingertips" else CONTACT_ABS_TOL
                good = (va is None and vb is None) or (va is not None and vb is not None and abs(va - vb) <= tol + 1e-12)
            if good:
                r.matched += 1
            else:
                delta = "" if va is None or vb is None else f", |Δ| {abs(va - vb):.4g} > {tol:g}"
                r.mismatches.append(f"{policy}.{col}: {_fmt(va)} → {_fmt(vb)}{delta}")
    return r


# -- informativeness -----------------------------------------------------------------


def _by_shots(rows: Sequence[dict[str, str]]) -> dict[int, dict]:
    groups: dict[int, list[dict[str, str]]] = {}
    for row in rows:
        groups.setdefault(int(row["shots"]), []).append(row)
    out = {}
    for shots, g in groups.items():
        acc = [float(row["accuracy"]) for row in g]
        n = len(acc)
        mean = sum(acc) / n
        n_test = int(g[0]["n_test"])
        if n > 1:
            std = math.sqrt(sum((x - mean) ** 2 for x in acc) / (n - 1))
            se = std / math.sqrt(n)
        else:
            se = math.sqrt(max(mean * (1 - mean), 0.0) / max(n_test, 1))
        out[shots] = {"mean": mean, "se": se, "n": n,
                      "sizes": {k: g[0].get(k) for k in ("n_train", "n_test", "n_classes")}}
    return out


def compare_informativeness(ref: Path, new: Path, name: str | None = None) -> TableResult:
    """Accuracy by shots: means within ``max(2·sqrt(se₁² + se₂²), INFORMATIVENESS_FLOOR)``."""
    r = TableResult(name or ref.name, f"|Δ mean accuracy| ≤ max(2·sqrt(se₁²+se₂²), {INFORMATIVENESS_FLOOR}); se over "
                                      "seeds, binomial sqrt(p(1−p)/n_test) with one seed; split sizes equal")
    a, b = _by_shots(_read(ref)), _by_shots(_read(new))
    _missing_or_extra(r.name, a, b, "shots", r)
    for shots in sorted(set(a) & set(b)):
        x, y = a[shots], b[shots]
        if x["sizes"] != y["sizes"]:
            r.mismatches.append(f"{shots} shots: split sizes {x['sizes']} → {y['sizes']}")
            continue
        tol = max(2 * math.sqrt(x["se"] ** 2 + y["se"] ** 2), INFORMATIVENESS_FLOOR)
        d = abs(x["mean"] - y["mean"])
        if d <= tol + 1e-12:
            r.matched += 1
        else:
            r.mismatches.append(f"{shots} shots: accuracy {x['mean']:.4g} (n={x['n']}) → {y['mean']:.4g} "
                                f"(n={y['n']}), |Δ| {d:.4g} > {tol:.4g}")
    return r


# -- few-shot cells ------------------------------------------------------------------


def _cell_key(row: dict[str, str]) -> tuple[str, ...]:
    return tuple(row.get(k, "") for k in ("table", "block", "method", "result_method", "column"))


def _test_set_spread(mean_pct: float, n_test: int) -> float:
    """The std (points) a seed's accuracy can have from its test set's size alone: binomial, smoothed.

    ``100·sqrt(p̃(1 − p̃)/n)`` with ``p̃ = (p·n + ½)/(n + 1)``, so that 0 % or 100 % on a small set is
    not taken as certain; 0 when ``n`` is unknown.
    """
    if n_test <= 0:
        return 0.0
    p = (mean_pct / 100 * n_test + 0.5) / (n_test + 1)
    return 100 * math.sqrt(p * (1 - p) / n_test)


def compare_cells(ref: Path, new: Path, floor: float = CELL_FLOOR, name: str | None = None) -> TableResult:
    """A table's cells: ``|Δmean| ≤ max(2·sqrt(std₁²/n₁ + std₂²/n₂), floor)``, equal seed counts,
    empty where the other is empty."""
    r = TableResult(name or ref.name, f"|Δmean| ≤ max(2·sqrt(se₁²+se₂²), {floor:g} points), "
                                      "se² = max(std², test-set spread²)/n_seeds; n_seeds equal; empty cells stay empty")
    a = {_cell_key(row): row for row in _read(ref)}
    b = {_cell_key(row): row for row in _read(new)}
    label = lambda k: " / ".join(p for p in (k[1], k[2], f"column {k[4]}") if p)
    ra, rb = {label(k): k for k in a}, {label(k): k for k in b}
    _missing_or_extra(r.name, ra, rb, "cell", r)
    for lab in sorted(set(ra) & set(rb)):
        x, y = a[ra[lab]], b[rb[lab]]
        ma, mb = _float(x.get("mean")), _float(y.get("mean"))
        na, nb = int(_float(x.get("n_seeds")) or 0), int(_float(y.get("n_seeds")) or 0)
        if ma is None or mb is None:
            if ma is None and mb is None:
                r.matched += 1
            else:
                r.mismatches.append(f"{lab}: {_fmt(ma)} → {_fmt(mb)}")
            continue
        if na != nb:
            r.mismatches.append(f"{lab}: {na} seeds → {nb} seeds ({ma:.4g} → {mb:.4g})")
            continue
        sa, sb = _float(x.get("std")) or 0.0, _float(y.get("std")) or 0.0
        n_test = int(_float(x.get("n_test")) or _float(y.get("n_test")) or 0)
        g2 = _test_set_spread(ma, n_test) ** 2, _test_set_spread(mb, n_test) ** 2
        se2 = max(sa ** 2, g2[0]) / max(na, 1) + max(sb ** 2, g2[1]) / max(nb, 1)
        tol = max(2 * math.sqrt(se2), floor)
        d = abs(ma - mb)
        if d <= tol + 1e-9:
            r.matched += 1
        else:
            r.mismatches.append(f"{lab}: {ma:.4g} ± {sa:.3g} → {mb:.4g} ± {sb:.3g} (n={na}), |Δ| {d:.4g} > {tol:.4g}")
    return r


# -- claims --------------------------------------------------------------------------


def compare_findings(ref: Path, new: Path, name: str | None = None) -> TableResult:
    """Claim verdicts equal, claim by claim."""
    r = TableResult(name or ref.name, "each claim's verdict equal")
    a = {row["claim"]: row for row in _read(ref)}
    b = {row["claim"]: row for row in _read(new)}
    _missing_or_extra(r.name, a, b, "claim", r)
    for claim in sorted(set(a) & set(b)):
        va, vb = a[claim]["verdict"], b[claim]["verdict"]
        if va == vb:
            r.matched += 1
        else:
            r.mismatches.append(f"{claim}: {va} → {vb}")
    return r


# -- directories ---------------------------------------------------------------------


def _informativeness_file(figures: Path, artifacts: Path | None, dataset: str) -> Path | None:
    for p in (figures / f"collect_informativeness_{dataset}.csv",
              *((artifacts / "data" / dataset / "informativeness.csv",) if artifacts is not None else ())):
        if p.is_file():
            return p
    return None


def compare_dirs(reference: Path, rerun: Path, reference_artifacts: Path | None = None,
                 rerun_artifacts: Path | None = None, floor: float = CELL_FLOOR) -> list[TableResult]:
    """Compares a rerun's figures directory with the reference's (see the module docstring).

    Args:
      reference: the committed figures directory (``figures/<preset>``).
      rerun: the rerun's figures directory.
      reference_artifacts, rerun_artifacts: where to find the informativeness
        CSVs when the figures directories have none (``<artifacts>/data/<dataset>/``).
      floor: the least tolerance on a few-shot cell, in points.

    Returns:
      One :class:`TableResult` per table, in a fixed order.
    """
    reference, rerun = Path(reference), Path(rerun)
    results: list[TableResult] = []

    def pair(name: str, ref: Path | None, new: Path | None, fn) -> None:
        if ref is None or not ref.is_file():
            return
        if new is None or not new.is_file():
            results.append(TableResult(name, mismatches=["in the reference, missing from the rerun"]))
            return
        try:
            results.append(fn(ref, new, name=name))
        except (KeyError, ValueError) as e:
            results.append(TableResult(name, mismatches=[f"unreadable: {type(e).__name__}: {e}"]))

    for ref in sorted(reference.glob("collect_contact_stats_*.csv")):
        pair(ref.name, ref, rerun / ref.name, compare_contact_stats)
    datasets = sorted({p.stem.removeprefix("collect_contact_stats_") for p in reference.glob("collect_contact_stats_*.csv")}
                      | {p.stem.removeprefix("collect_informativeness_") for p in reference.glob("collect_informativeness_*.csv")}
                      | ({p.parent.name for p in reference_artifacts.glob("data/*/informativeness.csv")}
                         if reference_artifacts is not None else set()))
    for ds in datasets:
        name = f"informativeness ({ds})"
        ref_inf = _informativeness_file(reference, reference_artifacts, ds)
        if ref_inf is None:
            results.append(TableResult(name, skipped=f"the reference has no collect_informativeness_{ds}.csv "
                                                     f"(nor {ds}/informativeness.csv in its artifacts)"))
            continue
        new = _informativeness_file(rerun, rerun_artifacts, ds)
        if new is None and rerun_artifacts is None:
            results.append(TableResult(name, skipped=f"the rerun has no collect_informativeness_{ds}.csv and no "
                                                     "artifacts directory was given for it"))
            continue
        pair(name, ref_inf, new, compare_informativeness)
    for ref in sorted((reference / "tables").glob("*_cells.csv")):
        name = f"tables/{ref.name}"
        pair(name, ref, rerun / "tables" / ref.name, lambda a, b, name: compare_cells(a, b, floor, name))
    pair("tables/findings.csv", reference / "tables" / "findings.csv", rerun / "tables" / "findings.csv",
         compare_findings)
    if not results:
        results.append(TableResult(str(reference), mismatches=["the reference holds none of the compared tables"]))
    return results


def format_report(results: Sequence[TableResult], shown: int = SHOWN) -> str:
    """Per table: MATCH / MISMATCH / NOT COMPARED, the rule, and each mismatch (the first ``shown``)."""
    lines = []
    for r in results:
        if r.skipped:
            lines.append(f"NOT COMPARED  {r.name}: {r.skipped}")
            continue
        n = r.matched + len(r.mismatches)
        status = "MATCH    " if r.ok else "MISMATCH "
        if not r.rule:  # A file missing or unreadable: nothing was compared inside it.
            lines.append(f"{status}     {r.name}: {'; '.join(r.mismatches)}")
            continue
        lines.append(f"{status}     {r.name}: {r.matched}/{n} within tolerance  [{r.rule}]")
        for m in r.mismatches[:shown]:
            lines.append(f"      ✗ {m}")
        if len(r.mismatches) > shown:
            lines.append(f"      … and {len(r.mismatches) - shown} more")
    bad = [r.name for r in results if not r.ok]
    compared = [r for r in results if not r.skipped]
    lines.append("")
    lines.append(f"{len(compared) - len(bad)} of {len(compared)} tables match"
                 + (f"; mismatched: {', '.join(bad)}" if bad else ""))
    return "\n".join(lines)


def _layout(d: Path, preset: str) -> tuple[Path, Path | None]:
    """(figures, artifacts) of a rerun directory (``figures/``, ``artifacts/``), of a checkout or
    clone that ran the preset (``figures/<preset>/``, ``artifacts/<preset>/``), or of a figures
    directory given directly."""
    def is_figures(p: Path) -> bool:
        return (p / "tables").is_dir() or any(p.glob("collect_contact_stats_*.csv"))

    if is_figures(d):
        return d, None
    for figures, artifacts in ((d / "figures", d / "artifacts"), (d / "figures" / preset, d / "artifacts" / preset)):
        if is_figures(figures):
            return figures, artifacts if artifacts.is_dir() else None
    return d, None


#: Runs a preset into a work directory (``work/runs``, ``work/figures``, ``work/artifacts``) and returns
#: None when it finished, else why it ended early, in one line (a bad preset, a failing stage, another
#: run holding the directory); a failed write raises ``OSError``, a signal ``KeyboardInterrupt``. The
#: pipeline gives it (:func:`cmtouch.pipeline.rerun_into`), so the comparison does not depend on the pipeline.
Rerun = Callable[[str, Path], str | None]


def main(argv: list[str] | None = None, rerun: Rerun | None = None) -> int:
    """``python -m cmtouch.report.verify``: rerun a preset (or take a rerun) and compare it with the record.

    Args:
      argv: the command line (default ``sys.argv[1:]``).
      rerun: what reruns the preset; without one only ``--compare-only`` works.

    Returns:
      0 when every compared table matches, 1 on a mismatch or a failed rerun, 2 on a usage error.
    """
    from cmtouch.paths import artifacts_dir, figures_dir

    args = _parser().parse_args(argv)
    reference = args.reference or figures_dir(args.preset)
    if not reference.is_dir():
        print(f"verify: no reference directory {reference}", file=sys.stderr)
        return 2
    ref_artifacts = args.reference_artifacts or artifacts_dir(args.preset)
    if not ref_artifacts.is_dir():
        ref_artifacts = None

    cleanup: Path | None = None
    if args.compare_only is not None:
        if not args.compare_only.is_dir():
            print(f"verify: no directory {args.compare_only}", file=sys.stderr)
            return 2
        rerun_figures, rerun_artifacts = _layout(args.compare_only, args.preset)
    else:
        if rerun is None:
            print("verify: nothing reruns the preset here; run python -m cmtouch.report.verify, "
                  "or give --compare-only DIR", file=sys.stderr)
            return 2
        done = _rerun(args, rerun)
        if isinstance(done, int):
            return done
        work, cleanup = done
        rerun_figures, rerun_artifacts = work / "figures", work / "artifacts"
    return _compare(args, reference, ref_artifacts, rerun_figures, rerun_artifacts, cleanup)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cmtouch.report.verify", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="smoke", help="the preset to rerun and compare (default smoke)")
    p.add_argument("--reference", type=Path, help="the committed figures (default figures/<preset>)")
    p.add_argument("--reference-artifacts", type=Path,
                   help="where the reference's informativeness CSVs are when its figures have none "
                        "(default artifacts/<preset>, if present)")
    p.add_argument("--compare-only", type=Path, metavar="DIR",
                   help="compare an existing rerun (DIR/figures + DIR/artifacts, or a figures directory); run nothing")
    p.add_argument("--work", type=Path, metavar="DIR",
                   help="rerun into DIR (kept); default a fresh temporary directory, removed afterwards unless --keep")
    p.add_argument("--keep", action="store_true", help="keep the temporary rerun (its path is printed)")
    p.add_argument("--floor", type=float, default=CELL_FLOOR, help=f"least tolerance on a few-shot cell, points (default {CELL_FLOOR:g})")
    return p


def _rerun(args: argparse.Namespace, rerun: Rerun) -> tuple[Path, Path | None] | int:
    """Reruns the preset into ``--work`` or a fresh temporary directory.

    Returns:
      The work directory and the directory to remove once everything matches (None: keep it), or the
      exit status when the rerun ended early.
    """
    from cmtouch.files import os_error_line

    work = args.work
    cleanup = None
    try:
        if work is None:
            work = Path(tempfile.mkdtemp(prefix=f"cmtouch-verify-{args.preset}-"))
            cleanup = None if args.keep else work
        work.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        err.filename = err.filename or str(work or tempfile.gettempdir())
        print(f"verify: {os_error_line(err, 'rerun (TMPDIR sets where the rerun goes)')}", file=sys.stderr)
        return 1
    print(f"verify: rerunning preset {args.preset!r} into {work}", flush=True)
    # One line for every way the rerun can end early; its directory is kept, to look into or resume
    # (python -m cmtouch.report.verify --work DIR reruns into it, resuming).
    resume = f"rerun with --work {work} to resume"
    try:
        failed = rerun(args.preset, work)
    except OSError as err:
        print(f"verify: the rerun failed: {os_error_line(err, resume)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"verify: interrupted; {resume}", file=sys.stderr)
        return 130
    if failed is not None:
        print(f"verify: the rerun failed: {failed}; its notebooks are in {work / 'runs'}; {resume}", file=sys.stderr)
        return 1
    return work, cleanup


def _compare(args: argparse.Namespace, reference: Path, ref_artifacts: Path | None, rerun_figures: Path,
             rerun_artifacts: Path | None, cleanup: Path | None) -> int:
    """Compares the rerun with the reference, prints the report; removes ``cleanup`` when everything matches."""
    print(f"verify: reference {reference}" + (f" (+ {ref_artifacts})" if ref_artifacts else "")
          + f"\n        rerun     {rerun_figures}" + (f" (+ {rerun_artifacts})" if rerun_artifacts else "") + "\n")
    results = compare_dirs(reference, rerun_figures, ref_artifacts, rerun_artifacts, floor=args.floor)
    print(format_report(results))
    ok = all(r.ok for r in results)
    if cleanup is not None:
        if ok:
            shutil.rmtree(cleanup, ignore_errors=True)
        else:
            print(f"\nverify: the rerun is kept for inspection: {cleanup} "
                  f"(python -m cmtouch.report.verify --preset {args.preset} --compare-only {cleanup})")
    return 0 if ok else 1


if __name__ == "__main__":
    # The command line reruns through the pipeline, which sits above the report (it imports it).
    from cmtouch.pipeline import rerun_into

    raise SystemExit(main(rerun=rerun_into))
