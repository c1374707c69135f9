"""The findings table: each claim C1–C7 of SPEC §6 tested on our results.

A claim is data: its id, the paper's words, and the comparisons it implies.
A ``Comparison`` names two sides of the results (methods and column filters)
and the columns that pair their cells; each paired cell gives ``A − B`` and
the paired bootstrap CI of its mean decides (SPEC §6): confirmed if the CI
lies above 0, refuted if below, inconclusive otherwise. A side's methods are
averaged per cell (a group, e.g. "every cross-modal method") or expanded
into one comparison per method (``each=True``, e.g. "CM-GEN better than each
other method" = "best"). A claim's verdict combines its comparisons with
``stats.best_verdict``: confirmed only if all are.

Method names: sides use the paper's names ("CM-GEN", "scratch") or result
names ("raw"); ``CROSS_MODAL`` means every cross-modal objective present.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from cmtouch.evaluate.stats import CELL_KEYS, best_verdict, paired_bootstrap, with_run_ids
from cmtouch.files import atomic_write_text
from cmtouch.report.paper_numbers import CROSS_MODAL_PAPER_METHODS, paper_method_name

CROSS_MODAL = "*cross-modal*"
NOT_TESTED = "not tested"
CONTRASTIVE_EXAMPLES = ("TCN", "L3-NET")  # the paper's "e.g." for contrastive methods
LOW_SHOTS = (1, 3, 5)  # "low data regime" (figure captions: CM-GEN leads below 10 shots)
HIGH_SHOTS = (50, 100)  # "with 50 or 100 examples"


@dataclasses.dataclass(frozen=True)
class Side:
    """One side of a comparison.

    Attributes:
      methods: paper or result method names; ``CROSS_MODAL`` = all cross-modal objectives.
      exclude: names removed from ``methods``.
      each: one comparison per method (else the mean over the methods per cell).
      filters: (column, allowed values); "@max" / "@min" = the largest / smallest
        value of that column with results, per paired cell (``match_on``).
    """

    methods: tuple[str, ...]
    exclude: tuple[str, ...] = ()
    each: bool = False
    filters: tuple[tuple[str, tuple], ...] = ()


@dataclasses.dataclass(frozen=True)
class Comparison:
    """"A better than B" over paired cells.

    Attributes:
      label: what is compared, in words.
      experiments: experiments whose results count.
      a: side A.
      b: side B.
      shots: shot counts that count (None: all).
      match_on: columns pairing a cell of A with a cell of B.
    """

    label: str
    experiments: tuple[str, ...]
    a: Side
    b: Side
    shots: tuple[int, ...] | None = None
    match_on: tuple[str, ...] = CELL_KEYS


@dataclasses.dataclass(frozen=True)
class Claim:
    """A claim of the paper and the comparisons that test it."""

    id: str
    where: str
    words: str
    comparisons: tuple[Comparison, ...]


_ALL = ("within", "unseen", "cross", "pose")
_ALL_SSL = Side((CROSS_MODAL,))
_GEN = Side(("CM-GEN",))

CLAIMS: tuple[Claim, ...] = (
    Claim("C1", "Introduction",
          "learned touch features are significantly better than using raw proprioception and touch features, "
          "particularly in few-shot learning scenarios where we obtain a 25% average performance boost",
          (Comparison("cross-modal (mean over objectives) vs raw, all experiments", _ALL, _ALL_SSL, Side(("raw",))),)),
    Claim("C2", "Discussion",
          "touch features learned from scratch achieved lower scores compared to features learned through our "
          "proposed cross-modal self-supervision approach",
          (Comparison("cross-modal (mean over objectives) vs scratch, all experiments", _ALL, _ALL_SSL, Side(("scratch",))),)),
    Claim("C3", "Discussion",
          "For few-shot classification evaluated on single dataset, CM-GEN performed best compared to other "
          "self-supervision methods",
          (Comparison("CM-GEN vs each other cross-modal method, within dataset", ("within",), _GEN,
                      Side((CROSS_MODAL,), exclude=("CM-GEN",), each=True)),)),
    Claim("C4", "Discussion",
          "cross-modal self-supervision achieves considerably better performance than training touch features from "
          "scratch. CM-GEN still achieves slightly better results in the low data regime, while other methods based "
          "on contrastive approaches (e.g. TCN and L3-NET) achieve better results with 50 or 100 examples",
          (Comparison("cross-modal (mean) vs scratch, unseen objects", ("unseen",), _ALL_SSL, Side(("scratch",))),
           Comparison("CM-GEN vs each other cross-modal method, unseen objects, 1-5 shots", ("unseen",), _GEN,
                      Side((CROSS_MODAL,), exclude=("CM-GEN",), each=True), shots=LOW_SHOTS),
           Comparison("TCN, L3-NET vs CM-GEN, unseen objects, 50-100 shots", ("unseen",),
                      Side(CONTRASTIVE_EXAMPLES, each=True), _GEN, shots=HIGH_SHOTS))),
    Claim("C5", "Discussion",
          "CM-GEN overfits to the dataset it is trained on, achieving the worst performance in the identification of "
          "objects that belong to a different dataset",
          (Comparison("each other cross-modal method and scratch vs CM-GEN, cross-dataset", ("cross",),
                      Side((CROSS_MODAL, "scratch"), exclude=("CM-GEN",), each=True), _GEN),)),
    Claim("C6", "Discussion",
          "cross-modal generation performs poorly on this task [...] all other self-supervised methods achieve better "
          "performance compared to learning features from scratch",
          (Comparison("each other cross-modal method vs CM-GEN, pose", ("pose",),
                      Side((CROSS_MODAL,), exclude=("CM-GEN",), each=True), _GEN),
           Comparison("each cross-modal method but CM-GEN vs scratch, pose", ("pose",),
                      Side((CROSS_MODAL,), exclude=("CM-GEN",), each=True), Side(("scratch",))))),
    Claim("C7", "Discussion",
          "props are generally easier to identify compared to YCB objects [...] grows with the number of seen examples "
          "(18.1% props / 27.6% YCB at 1 shot, 88.6% / 61.2% at 100)",
          (Comparison("Props vs YCB, within dataset, per cross-modal method", ("within",),
                      Side((CROSS_MODAL,), filters=(("target", ("props:all",)),)),
                      Side((CROSS_MODAL,), filters=(("target", ("ycb:all",)),)),
                      match_on=("method", "shot", "seed")),
           Comparison("largest vs smallest shot count, every experiment and method", _ALL,
                      Side((CROSS_MODAL, "scratch", "raw"), filters=(("shot", ("@max",)),)),
                      Side((CROSS_MODAL, "scratch", "raw"), filters=(("shot", ("@min",)),)),
                      match_on=("experiment", "source", "target", "object", "method", "seed")))),
)


def _resolve(side: Side, available: Sequence[str]) -> list[str]:
    """Result method names of a side, in the results' order."""
    want: set[str] = set()
    for name in side.methods:
        if name == CROSS_MODAL:
            want |= set(CROSS_MODAL_PAPER_METHODS)
        else:
            want.add(paper_method_name(name) or name)
    drop = {paper_method_name(n) or n for n in side.exclude}
    return [m for m in available if (paper_method_name(m) or m) in want - drop]


def _side_cells(df: pd.DataFrame, methods: list[str], side: Side, match_on: Sequence[str]) -> pd.DataFrame:
    d = df[df["method"].isin(methods)]
    keys = list(match_on)
    for col, allowed in side.filters:
        if allowed in (("@max",), ("@min",)):
            if d.empty:
                return d.iloc[:0]
            # Extremes per paired cell, so an experiment capped at fewer shots uses its own largest.
            ext = d.groupby(keys, dropna=False)[col].transform("max" if allowed == ("@max",) else "min")
            d = d[d[col] == ext]
        else:
            d = d[d[col].isin(allowed)]
    g = d.groupby(keys, dropna=False)["accuracy"].agg(["mean", "count"]).reset_index()
    # A group mean is taken only over cells where every method of the group has a result.
    need = 1 if "method" in keys else len(methods)
    return g[g["count"] == need].drop(columns="count")


def evaluate_comparison(
    results: pd.DataFrame,
    comp: Comparison,
    *,
    n_boot: int = 10_000,
    seed: int = 0,
) -> list[dict]:
    """Runs one comparison (expanded per method where ``each``).

    Args:
      results: tidy results.
      comp: the comparison.
      n_boot: bootstrap resamples.
      seed: bootstrap seed.

    Returns:
      One dict per (A, B) pair: label, a, b, n_cells, mean_a, mean_b, diff,
      relative (diff / mean_b), ci_low, ci_high, verdict, note.
    """
    df = with_run_ids(results)
    df = df[df["experiment"].isin(comp.experiments)].dropna(subset=["accuracy"])
    if comp.shots is not None:
        df = df[df["shot"].isin(comp.shots)]
    df = df.copy()
    df["object"] = df["object"].fillna("")
    available = list(dict.fromkeys(df["method"]))
    a_methods, b_methods = _resolve(comp.a, available), _resolve(comp.b, available)
    pairs: list[tuple[list[str], list[str]]] = []
    a_groups = [[m] for m in a_methods] if comp.a.each else [a_methods]
    for ag in a_groups:
        if comp.b.each:
            pairs += [(ag, [m]) for m in b_methods if m not in ag]
        else:
            pairs.append((ag, [m for m in b_methods if m not in ag] if comp.a.each else b_methods))
    out = []
    if not pairs or not a_methods or not b_methods:
        miss = [s for s, ms in (("A", a_methods), ("B", b_methods)) if not ms]
        out.append(dict(label=comp.label, a="+".join(a_methods) or "-", b="+".join(b_methods) or "-", n_cells=0,
                        verdict=NOT_TESTED, note=f"no results for side {' and '.join(miss) or 'pairs'}"))
        return out
    for i, (ag, bg) in enumerate(pairs):
        base = dict(label=comp.label, a="+".join(ag), b="+".join(bg))
        if not ag or not bg:
            out.append(dict(base, n_cells=0, verdict=NOT_TESTED, note="empty side"))
            continue
        ca = _side_cells(df, ag, comp.a, comp.match_on).rename(columns={"mean": "a"})
        cb = _side_cells(df, bg, comp.b, comp.match_on).rename(columns={"mean": "b"})
        keys = list(comp.match_on)
        cells = ca.merge(cb, on=keys, how="inner")
        if cells.empty:
            out.append(dict(base, n_cells=0, verdict=NOT_TESTED, note="no matched cells"))
            continue
        # Runs (pretraining seed × few-shot seed) are the clusters when the cells are keyed by them.
        clusters = cells["seed"].to_numpy() if "seed" in keys else None
        r = paired_bootstrap(cells["a"].to_numpy(), cells["b"].to_numpy(), n_boot=n_boot, seed=seed + i, clusters=clusters)
        mean_b = float(cells["b"].mean())
        out.append(dict(base, n_cells=r.n_cells, mean_a=float(cells["a"].mean()), mean_b=mean_b, diff=r.mean_diff,
                        relative=r.mean_diff / mean_b if mean_b > 0 else np.nan, ci_low=r.ci_low, ci_high=r.ci_high,
                        verdict=r.verdict, note=""))
    return out


def findings(
    results: pd.DataFrame,
    claims: Sequence[Claim] = CLAIMS,
    *,
    n_boot: int = 10_000,
    seed: int = 0,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Tests every claim.

    Args:
      results: tidy results.
      claims: the claims (default C1–C7).
      n_boot: bootstrap resamples.
      seed: bootstrap seed (each comparison offsets it, so the output is deterministic).

    Returns:
      (summary, details): one row per claim (id, where, words, verdict,
      n_comparisons, n_confirmed, n_refuted, n_inconclusive, n_not_tested) and
      one row per paired comparison.
    """
    detail_rows, summary_rows = [], []
    for ci, claim in enumerate(claims):
        rows = []
        for j, comp in enumerate(claim.comparisons):
            rows += [dict(claim=claim.id, **r) for r in
                     evaluate_comparison(results, comp, n_boot=n_boot, seed=seed + 1000 * ci + 100 * j)]
        verdicts = [r["verdict"] for r in rows]
        tested = [v for v in verdicts if v != NOT_TESTED]
        verdict = best_verdict(tested) if tested else NOT_TESTED
        note = f"{len(verdicts) - len(tested)} of {len(verdicts)} comparisons not tested" if tested and len(tested) < len(verdicts) else ""
        summary_rows.append(dict(claim=claim.id, where=claim.where, words=claim.words, verdict=verdict,
                                 n_comparisons=len(verdicts), n_confirmed=verdicts.count("confirmed"),
                                 n_refuted=verdicts.count("refuted"), n_inconclusive=verdicts.count("inconclusive"),
                                 n_not_tested=verdicts.count(NOT_TESTED), note=note))
        detail_rows += rows
    cols = ["claim", "label", "a", "b", "n_cells", "mean_a", "mean_b", "diff", "relative", "ci_low", "ci_high", "verdict", "note"]
    details = pd.DataFrame(detail_rows).reindex(columns=cols)
    return pd.DataFrame(summary_rows), details


def _comparison_lines(rows: pd.DataFrame, key: str) -> list[str]:
    """One Markdown table row per paired comparison (A, B, cells, means, A − B [CI], verdict), led by ``key``."""
    lines = []
    for r in rows.itertuples():
        lead = f"| {getattr(r, key)} | {r.label} |" if key == "claim" else f"| {getattr(r, key)} |"
        if r.verdict == NOT_TESTED:
            lines.append(f"{lead} {r.a} | {r.b} | 0 | | | {r.note} | {r.verdict} |")
            continue
        lines.append(f"{lead} {r.a} | {r.b} | {r.n_cells} | {r.mean_a * 100:.1f} | {r.mean_b * 100:.1f} | "
                     f"{r.diff * 100:+.1f} [{r.ci_low * 100:+.1f}, {r.ci_high * 100:+.1f}] | {r.verdict} |")
    return lines


def findings_markdown(summary: pd.DataFrame, details: pd.DataFrame) -> str:
    """Markdown: the claims with verdicts, then every comparison with its CI (accuracy in points)."""
    lines = ["## Findings", "", "| claim | paper's words | verdict | confirmed / refuted / inconclusive / not tested |",
             "|---|---|---|---|"]
    for r in summary.itertuples():
        lines.append(f"| {r.claim} | “{r.words}” ({r.where}) | **{r.verdict}** | "
                     f"{r.n_confirmed} / {r.n_refuted} / {r.n_inconclusive} / {r.n_not_tested} |")
    lines += ["", "| claim | comparison | A | B | cells | A | B | A − B [95% CI] | verdict |", "|---|---|---|---|---|---|---|---|---|"]
    lines += _comparison_lines(details, "claim")
    return "\n".join(lines) + "\n"


def write_findings(results: pd.DataFrame, out_dir: str | os.PathLike[str], *, n_boot: int = 10_000, seed: int = 0) -> dict[str, Path]:
    """Writes ``findings.csv`` (per claim), ``findings_details.csv`` and ``findings.md``.

    Returns:
      kind → path.
    """
    summary, details = findings(results, n_boot=n_boot, seed=seed)
    out = Path(out_dir)
    return {
        "csv": atomic_write_text(out / "findings.csv", summary.to_csv(index=False)),
        "details": atomic_write_text(out / "findings_details.csv", details.to_csv(index=False)),
        "md": atomic_write_text(out / "findings.md", findings_markdown(summary, details)),
    }


# ----------------------------------------------------------------------------- does pretraining learn?

_PROPS = (("target", ("props:all",)),)


def learning_checks(results: pd.DataFrame, best: str | None, *, n_boot: int = 10_000, seed: int = 0) -> pd.DataFrame:
    """The question before the paper's claims: do the frozen pretrained features beat the baselines?

    On props-within (paired cells over runs = pretraining × few-shot seeds, resampled as clusters):
    the best objective (``best``, chosen on the validation carve, never on test) against raw features
    and against the frozen random encoder at 1 and at 5 shots; and each objective against the random
    encoder over all shots ("the mean over shots").

    Returns:
      One row per comparison (the columns of ``findings``' details, plus ``check``).
    """
    rows = []
    if best is not None:
        for k in (1, 5):
            for base in ("raw", "random-frozen"):
                comp = Comparison(f"best objective ({best}) vs {base}, props within, {k} shot", ("within",),
                                  Side((best,), filters=_PROPS), Side((base,), filters=_PROPS), shots=(k,))
                rows += [dict(check=f"best vs {base} @{k}", **r) for r in evaluate_comparison(results, comp, n_boot=n_boot, seed=seed + k)]
    comp = Comparison("each objective vs the frozen random encoder, props within, all shots", ("within",),
                      Side((CROSS_MODAL,), each=True, filters=_PROPS), Side(("random-frozen",), filters=_PROPS))
    rows += [dict(check="objective vs random", **r) for r in evaluate_comparison(results, comp, n_boot=n_boot, seed=seed + 7)]
    return pd.DataFrame(rows)


def learning_checks_markdown(checks: pd.DataFrame, best: str | None) -> str:
    """Markdown of ``learning_checks`` with the two goals' verdicts in words."""
    lines = ["## Does pretraining learn? (props within, frozen features)", ""]
    if checks.empty:
        return "\n".join(lines + ["no within results", ""])
    beats = checks[checks["check"] == "objective vs random"]
    n_conf = int((beats["verdict"] == "confirmed").sum())
    lines.append(f"- objectives above the frozen random encoder (mean over shots, CI above 0): **{n_conf} of {len(beats)}** "
                 f"(goal: at least 4)")
    if best is not None:
        top = checks[checks["check"].str.startswith("best vs")]
        ok = bool(len(top)) and bool((top["verdict"] == "confirmed").all())
        lines.append(f"- the best objective on validation, **{best}**, above raw and the random encoder at 1 and 5 shots: "
                     f"**{'yes' if ok else 'no'}** ({', '.join(f'{r.check}: {r.verdict}' for r in top.itertuples())})")
    lines += ["", "| check | A | B | cells | A % | B % | A − B [95% CI] | verdict |", "|---|---|---|---|---|---|---|---|"]
    lines += _comparison_lines(checks, "check")
    return "\n".join(lines) + "\n"


def write_learning_checks(results: pd.DataFrame, out_dir: str | os.PathLike[str], best: str | None, *,
                          n_boot: int = 10_000, seed: int = 0) -> dict[str, Path]:
    """Writes ``learning_checks.csv`` and ``learning_checks.md``."""
    checks = learning_checks(results, best, n_boot=n_boot, seed=seed)
    out = Path(out_dir)
    return {"csv": atomic_write_text(out / "learning_checks.csv", checks.to_csv(index=False)),
            "md": atomic_write_text(out / "learning_checks.md", learning_checks_markdown(checks, best))}
