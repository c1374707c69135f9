"""The findings table: each claim C1–C7 of SPEC §6 tested on our results.

A claim is data: its id, the paper's words, and the comparisons it implies.
A ``Comparison`` names two sides of the results (methods and column filters)
and the columns that pair their cells. For every paired cell the difference
A − B is taken per test episode, pretraining seed and few-shot seed (from the
per-episode sidecar, ``experiments.read_episodes``; without it, per run
accuracy), the cells are stacked into one balanced array over the crossed
factors — pretraining seed × few-shot seed × test episode, an episode shared
by several cells (shots of one target) being one unit — and the verdict is
``stats.crossed_interval``'s: confirmed if its t interval lies above 0,
refuted if below, "insufficient replication" if it spans 0 and the level that
dominates its width has fewer than 3 units, or a level the comparison depends
on has one (one pretraining seed), inconclusive otherwise. Raw features and
scratch never see a pretraining seed: they enter once, the same for every seed.

The random-encoder control: a comparison with ``control`` (every claim about
learned features: C1, C2, C4, C6) is also run with the frozen random encoder
(``random-frozen``, the paired step 0 of the same source and pretraining seed)
as B; a gain over the named baseline that does not also beat the random
encoder is "explained by the architecture" (``stats.controlled_verdict``).

Input rules: the headline claims use the fair rule (every encoder's inputs
standardised with the target task's label-free training statistics); claim
``C1-src`` repeats C1 under the source set's statistics (``<method>~src``
rows) so the Props → YCB effect of the rule shows. Breakdown comparisons
(``counts=False``) show a pooled comparison per experiment block without
entering the claim's verdict. Every row carries the pretraining budget it
was tested at, as a share of the paper's.

A side's methods are averaged per cell (a group, e.g. "every cross-modal
method") or expanded into one comparison per method (``each=True``, e.g.
"CM-GEN better than each other method" = "best"). A claim's verdict combines
its counted comparisons with ``stats.best_verdict``.

Method names: sides use the paper's names ("CM-GEN", "scratch") or result
names ("raw"); ``CROSS_MODAL`` means every cross-modal objective present.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from cmtouch.evaluate.results import EpisodeOutcomes
from cmtouch.evaluate.scaling import PAPER_TOUCH_STEPS
from cmtouch.evaluate.stats import (
    CELL_KEYS,
    FACTOR_NAMES,
    VERDICTS,
    CrossedEstimate,
    best_verdict,
    combine_strata,
    controlled_verdict,
    crossed_interval,
)
from cmtouch.files import atomic_write_text
from cmtouch.report.claim_cells import Cell, align, paired_cells, stacked
from cmtouch.report.paper_numbers import CROSS_MODAL_PAPER_METHODS, paper_method_name

CROSS_MODAL = "*cross-modal*"
NOT_TESTED = "not tested"
RANDOM = "random-frozen"
SOURCE_STATS = "~src"  # = cmtouch.evaluate.run.SOURCE_STATS (not imported: that module pulls in torch)
CONTRASTIVE_EXAMPLES = ("TCN", "L3-NET")  # the paper's "e.g." for contrastive methods
LOW_SHOTS = (1, 3, 5)  # "low data regime" (figure captions: CM-GEN leads below 10 shots)
HIGH_SHOTS = (50, 100)  # "with 50 or 100 examples"
BLOCK = ("experiment", "source", "target")  # a breakdown row per experiment block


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
      match_on: columns pairing a cell of A with a cell of B (``seed`` and
        ``pretrain_seed`` are the crossed factors inside a cell, never cell keys).
      control: also compare A with the frozen random encoder (module doc).
      by: one row per value of these columns (a breakdown), else one pooled row.
      counts: whether its rows enter the claim's verdict (breakdowns do not).
    """

    label: str
    experiments: tuple[str, ...]
    a: Side
    b: Side
    shots: tuple[int, ...] | None = None
    match_on: tuple[str, ...] = CELL_KEYS
    control: bool = False
    by: tuple[str, ...] = ()
    counts: bool = True


@dataclasses.dataclass(frozen=True)
class Claim:
    """A claim of the paper and the comparisons that test it (``inputs``: the input rule, "target" or "source")."""

    id: str
    where: str
    words: str
    comparisons: tuple[Comparison, ...]
    inputs: str = "target"


_ALL = ("within", "unseen", "cross", "pose")
_ALL_SSL = Side((CROSS_MODAL,))
_GEN = Side(("CM-GEN",))
_RAW = Side(("raw",))
_SCRATCH = Side(("scratch",))
_C1_WORDS = ("learned touch features are significantly better than using raw proprioception and touch features, "
             "particularly in few-shot learning scenarios where we obtain a 25% average performance boost")


def _with_breakdown(label: str, experiments: tuple[str, ...], a: Side, b: Side) -> tuple[Comparison, ...]:
    """A pooled comparison with the random-encoder control, and its breakdown per experiment block."""
    return (Comparison(label, experiments, a, b, control=True),
            Comparison(label + ", per block", experiments, a, b, control=True, by=BLOCK, counts=False))


CLAIMS: tuple[Claim, ...] = (
    Claim("C1", "Introduction", _C1_WORDS,
          _with_breakdown("cross-modal (mean over objectives) vs raw, all experiments", _ALL, _ALL_SSL, _RAW)),
    Claim("C1-src", "Introduction (inputs under the source set's statistics)", _C1_WORDS,
          (Comparison("cross-modal (mean) vs raw, all experiments, source statistics", _ALL, _ALL_SSL, _RAW, control=True),
           Comparison("cross-modal (mean) vs raw, source statistics, per block", ("unseen", "cross"), _ALL_SSL, _RAW,
                      control=True, by=BLOCK, counts=False)),
          inputs="source"),
    Claim("C2", "Discussion",
          "touch features learned from scratch achieved lower scores compared to features learned through our "
          "proposed cross-modal self-supervision approach",
          _with_breakdown("cross-modal (mean over objectives) vs scratch, all experiments", _ALL, _ALL_SSL, _SCRATCH)),
    Claim("C3", "Discussion",
          "For few-shot classification evaluated on single dataset, CM-GEN performed best compared to other "
          "self-supervision methods",
          (Comparison("CM-GEN vs each other cross-modal method, within dataset", ("within",), _GEN,
                      Side((CROSS_MODAL,), exclude=("CM-GEN",), each=True)),)),
    Claim("C4", "Discussion",
          "cross-modal self-supervision achieves considerably better performance than training touch features from "
          "scratch. CM-GEN still achieves slightly better results in the low data regime, while other methods based "
          "on contrastive approaches (e.g. TCN and L3-NET) achieve better results with 50 or 100 examples",
          (Comparison("cross-modal (mean) vs scratch, unseen objects", ("unseen",), _ALL_SSL, _SCRATCH, control=True),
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
                      Side((CROSS_MODAL,), exclude=("CM-GEN",), each=True), _SCRATCH, control=True))),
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


# ----------------------------------------------------------------------------- the input rules

def under_source_statistics(results: pd.DataFrame, episodes: EpisodeOutcomes | None
                            ) -> tuple[pd.DataFrame, EpisodeOutcomes | None]:
    """The results as the source-statistics rule sees them: each ``<m>~src`` row renamed ``<m>``, replacing ``<m>``.

    Only blocks (experiment, source, target) that have the ``~src`` twin change
    (unseen, cross); within and pose, where the two rules coincide, stay.
    """
    twin = results["method"].str.endswith(SOURCE_STATS)
    base = results["method"].str.slice(stop=-len(SOURCE_STATS)).where(twin)
    replaced = set(zip(*(results.loc[twin, c] for c in BLOCK), base[twin]))
    block_method = list(zip(*(results[c] for c in BLOCK), results["method"]))
    drop = np.array([k in replaced for k in block_method]) & ~twin.to_numpy()
    out = results[~drop].assign(method=np.where(twin[~drop], base[~drop], results.loc[~drop, "method"]))
    if episodes is None:
        return out, None
    kept = {k: v for k, v in episodes.outcomes.items() if (*k[:3], k[4]) not in replaced}
    for k, v in episodes.outcomes.items():
        if k[4].endswith(SOURCE_STATS):
            kept[(*k[:4], k[4][: -len(SOURCE_STATS)], *k[5:])] = v
    return out, EpisodeOutcomes(kept)


# ----------------------------------------------------------------------------- cells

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


def _estimate(cells: list[Cell]) -> tuple[CrossedEstimate, float, float, str] | None:
    """The crossed interval of A − B over the cells: one per stratum (same grid), combined (``combine_strata``)."""
    strata: dict[tuple, list[Cell]] = {}
    for cell in cells:
        aligned = align(cell[1], cell[2])
        if aligned is not None:
            strata.setdefault((aligned[2], aligned[3], cell[1].units is None), []).append(cell)
    if not strata:
        return None
    estimates, weights, means = [], [], []
    for group in strata.values():
        stack = stacked(group)
        if stack is None:
            return None
        d, factors, mean_a, mean_b = stack
        estimates.append(crossed_interval(d, factors))
        weights.append(len(group))
        means.append((mean_a, mean_b))
    w = np.asarray(weights, float) / sum(weights)
    est = estimates[0] if len(estimates) == 1 else combine_strata(estimates, weights)
    note = "" if all(c[1].units is not None for c in cells) else "no per-episode outcomes: test episodes not resampled"
    return est, float(np.dot(w, [m[0] for m in means])), float(np.dot(w, [m[1] for m in means])), note


# ----------------------------------------------------------------------------- comparisons

def _pairs(comp: Comparison, a_methods: list[str], b_methods: list[str]) -> list[tuple[list[str], list[str]]]:
    """The (A methods, B methods) of each row of a comparison (``each`` expands a side)."""
    pairs: list[tuple[list[str], list[str]]] = []
    for ag in ([[m] for m in a_methods] if comp.a.each else [a_methods]):
        if comp.b.each:
            pairs += [(ag, [m]) for m in b_methods if m not in ag]
        else:
            pairs.append((ag, [m for m in b_methods if m not in ag] if comp.a.each else b_methods))
    return pairs


def _budget(df: pd.DataFrame, methods: Sequence[str]) -> tuple[float, float]:
    """The smallest and largest pretraining compute (touch steps) behind the learned methods' rows (nan: unknown)."""
    steps = pd.to_numeric(df.loc[df["method"].isin(methods), "pretrain_touch_steps"], errors="coerce").dropna()
    steps = steps[steps > 0]
    return (float(steps.min()), float(steps.max())) if not steps.empty else (math.nan, math.nan)


def _one(df: pd.DataFrame, comp: Comparison, ag: list[str], bg: list[str], side_b: Side,
         episodes: EpisodeOutcomes | None) -> dict:
    """One (A, B) row: means, the crossed interval and its verdict (``verdict`` NOT_TESTED when nothing pairs)."""
    cells = paired_cells(df, comp, ag, bg, comp.a, side_b, episodes) if ag and bg else []
    got = _estimate(cells) if cells else None
    if got is None:
        return dict(n_cells=0, verdict=NOT_TESTED, note="no matched cells" if ag and bg else "empty side")
    est, mean_a, mean_b, note = got
    return dict(n_cells=len(cells), design=est.design, df=est.df, dominant=FACTOR_NAMES.get(est.dominant, est.dominant),
                mean_a=mean_a, mean_b=mean_b, diff=est.mean, se=est.se, ci_low=est.ci_low, ci_high=est.ci_high,
                verdict=est.verdict, note=note)


def evaluate_comparison(results: pd.DataFrame, comp: Comparison, *, episodes: EpisodeOutcomes | None = None) -> list[dict]:
    """Runs one comparison (expanded per method where ``each``, per block where ``by``).

    Args:
      results: tidy results.
      comp: the comparison.
      episodes: per-episode outcomes (``experiments.read_episodes``); None: run accuracies only.

    Returns:
      One dict per row: label, block, a, b, n_cells, design, df, dominant, mean_a,
      mean_b, diff, se, ci_low, ci_high, vs_baseline; with ``control`` also
      random, diff_random, ci_low_random, ci_high_random, vs_random; verdict
      (with the control: ``stats.controlled_verdict``), budget_low, budget_high
      (touch steps), counts, note.
    """
    df = results[results["experiment"].isin(comp.experiments)].dropna(subset=["accuracy"])
    if comp.shots is not None:
        df = df[df["shot"].isin(comp.shots)]
    df = df.assign(object=df["object"].fillna(""))
    blocks = [((), df)] if not comp.by else [(k if isinstance(k, tuple) else (k,), g)
                                            for k, g in df.groupby(list(comp.by), sort=False)]
    out = []
    for block, part in blocks:
        available = list(dict.fromkeys(part["method"]))
        a_methods, b_methods = _resolve(comp.a, available), _resolve(comp.b, available)
        base = dict(label=comp.label, block=" ".join(str(v) for v in block) if block else "all", counts=comp.counts)
        if not a_methods or not b_methods:
            miss = [s for s, ms in (("A", a_methods), ("B", b_methods)) if not ms]
            out.append(dict(base, a="+".join(a_methods) or "-", b="+".join(b_methods) or "-", n_cells=0,
                            verdict=NOT_TESTED, note=f"no results for side {' and '.join(miss)}"))
            continue
        for ag, bg in _pairs(comp, a_methods, b_methods):
            row = dict(base, a="+".join(ag), b="+".join(bg), **_one(part, comp, ag, bg, comp.b, episodes))
            row["vs_baseline"] = row["verdict"]
            if comp.control:
                row.update(_control(part, comp, ag, episodes, row["verdict"]))
            lo, hi = _budget(part, ag + bg)
            out.append(dict(row, budget_low=lo, budget_high=hi))
    return out


def _control(df: pd.DataFrame, comp: Comparison, ag: list[str], episodes: EpisodeOutcomes | None, baseline: str) -> dict:
    """A against the frozen random encoder on the same cells, and the verdict that combines both."""
    side = Side((RANDOM,), filters=comp.b.filters)
    ctrl = _one(df, comp, ag, _resolve(side, list(dict.fromkeys(df["method"]))), side, episodes)
    out = dict(random=ctrl.get("mean_b", math.nan), diff_random=ctrl.get("diff", math.nan),
               ci_low_random=ctrl.get("ci_low", math.nan), ci_high_random=ctrl.get("ci_high", math.nan),
               vs_random=ctrl["verdict"])
    if baseline == NOT_TESTED:
        return out
    if ctrl["verdict"] == NOT_TESTED:
        return dict(out, verdict=NOT_TESTED, note="no random-encoder results: the control is not tested")
    return dict(out, verdict=controlled_verdict(baseline, ctrl["verdict"]))


DETAIL_COLUMNS = ["claim", "label", "block", "counts", "a", "b", "n_cells", "design", "df", "dominant", "mean_a", "mean_b",
                  "diff", "se", "ci_low", "ci_high", "vs_baseline", "random", "diff_random", "ci_low_random",
                  "ci_high_random", "vs_random", "verdict", "budget_low", "budget_high", "note"]


def findings(results: pd.DataFrame, claims: Sequence[Claim] = CLAIMS, *,
             episodes: EpisodeOutcomes | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Tests every claim.

    Args:
      results: tidy results.
      claims: the claims (default C1–C7 and C1-src).
      episodes: per-episode outcomes (None: run accuracies, test episodes fixed).

    Returns:
      (summary, details): one row per claim (id, where, words, verdict, budget,
      n_comparisons and the count of each verdict among its counted rows) and
      one row per comparison row (``DETAIL_COLUMNS``).
    """
    views = {"target": (results, episodes), "source": under_source_statistics(results, episodes)}
    detail_rows, summary_rows = [], []
    for claim in claims:
        res, eps = views[claim.inputs]
        rows = [dict(claim=claim.id, **r) for comp in claim.comparisons for r in evaluate_comparison(res, comp, episodes=eps)]
        counted = [r for r in rows if r["counts"]]
        verdicts = [r["verdict"] for r in counted]
        tested = [v for v in verdicts if v != NOT_TESTED]
        lo = min((r["budget_low"] for r in counted if np.isfinite(r.get("budget_low", math.nan))), default=math.nan)
        hi = max((r["budget_high"] for r in counted if np.isfinite(r.get("budget_high", math.nan))), default=math.nan)
        note = f"{len(verdicts) - len(tested)} of {len(verdicts)} comparisons not tested" if tested and len(tested) < len(verdicts) else ""
        summary_rows.append(dict(claim=claim.id, where=claim.where, words=claim.words,
                                 verdict=best_verdict(tested) if tested else NOT_TESTED, budget=budget_text(lo, hi),
                                 n_comparisons=len(verdicts), n_not_tested=verdicts.count(NOT_TESTED), note=note,
                                 **{f"n_{v.replace(' ', '_')}": verdicts.count(v) for v in VERDICTS}))
        detail_rows += rows
    return pd.DataFrame(summary_rows), pd.DataFrame(detail_rows).reindex(columns=DETAIL_COLUMNS)


def budget_text(low: float, high: float) -> str:
    """A budget as its share of the paper's pretraining compute, e.g. ``"1/4000"`` or ``"1/24000–1/4000"``."""
    if not (np.isfinite(low) and np.isfinite(high)):
        return "no pretraining"

    def share(steps: float) -> str:
        ratio = PAPER_TOUCH_STEPS / steps
        return f"1/{ratio:,.0f}" if ratio >= 1 else f"{1 / ratio:.2g}×"

    return share(low) if low == high else f"{share(low)}–{share(high)}"


# ----------------------------------------------------------------------------- Markdown

FINDINGS_NOTES = (
    "How to read it. **Inputs**: every encoder (objectives, the random encoder, scratch) sees touch inputs "
    "standardised with the statistics of the target task's label-free training episodes (no labels, no test "
    "episode); raw mean + max features need none. `C1-src` repeats C1 with the frozen encoders under the source "
    "(pretraining) set's statistics, the rule used before issue 18 (it differs in unseen and cross only). "
    "**Intervals**: A − B per test episode, pretraining seed and few-shot seed, pretraining seeds (P), few-shot seeds "
    "(S) and test episodes (E) as crossed random factors (few-shot seed s draws the same subsets under every "
    "pretraining seed; raw and scratch enter once); a 95 % t interval with Satterthwaite df from the mean squares "
    "(`cmtouch.evaluate.stats`). *design* gives the level counts (an episode shared by several shots is one unit), "
    "*dominant* the level with the largest variance share. **Verdicts**: confirmed / refuted = the interval above / "
    "below 0; *insufficient replication* = a level the comparison depends on has one unit (one pretraining seed), or "
    "the interval spans 0 while its dominant level has fewer than 3 units; *explained by the architecture* = A beats "
    "its named baseline but not the frozen random encoder (the paired step 0 of the same source and pretraining "
    "seed). Breakdown rows (↳) show each experiment block and do not enter the claim's verdict. **Budget**: the "
    "pretraining compute behind the learned features (steps × batch × sequence length) as a share of the paper's "
    "(300 000 × 16 × 200 touch steps). **Caveats**: the headline episode feature and the best objective are chosen "
    "on validation carves of the training split with pretraining seed 0's checkpoints, whose test scores then enter "
    "the verdicts (a mild winner's curse for seed 0); raw features have one fixed form (mean + max over time; the "
    "raw last step is in the feature-variants table) while the encoders' headline pooling was chosen among three."
)


def _ci(diff: float, lo: float, hi: float) -> str:
    if not np.isfinite(diff):
        return ""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return f"{diff * 100:+.1f} [not estimable]"
    return f"{diff * 100:+.1f} [{lo * 100:+.1f}, {hi * 100:+.1f}]"


def _pct(v: float) -> str:
    return f"{v * 100:.1f}" if isinstance(v, (int, float)) and np.isfinite(v) else ""


def _comparison_lines(rows: pd.DataFrame, key: str) -> list[str]:
    """One Markdown table row per comparison row (the ``_DETAIL_HEADER`` columns), led by ``key``."""
    lines = []
    for r in rows.itertuples():
        cells = [str(getattr(r, key)), ("" if r.counts else "↳ ") + str(r.label), str(r.block), str(r.a), str(r.b)]
        if r.verdict == NOT_TESTED and not r.n_cells:
            cells += [""] * 8 + [f"{r.verdict} ({r.note})", ""]
        else:
            dof = f", df {r.df:.1f}" if np.isfinite(r.df) else ""
            design = f"{r.design}{dof}" + (f", {r.dominant}" if isinstance(r.dominant, str) and r.dominant else "")
            control = ([_pct(r.random), _ci(r.diff_random, r.ci_low_random, r.ci_high_random), str(r.vs_random)]
                       if isinstance(r.vs_random, str) else ["", "", ""])
            note = f" ({r.note})" if isinstance(r.note, str) and r.note else ""
            cells += [design, _pct(r.mean_a), _pct(r.mean_b), _ci(r.diff, r.ci_low, r.ci_high), str(r.vs_baseline),
                      *control, f"**{r.verdict}**{note}", budget_text(r.budget_low, r.budget_high)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


_DETAIL_HEADER = ("| {key} | comparison | block | A | B | design (levels, df, dominant) | A % | B % | A − B [95% CI] | "
                  "vs B | random % | A − random [95% CI] | vs random | verdict | budget |")


def findings_markdown(summary: pd.DataFrame, details: pd.DataFrame) -> str:
    """Markdown: the claims with verdicts and budgets, then every comparison row with both intervals (points)."""
    lines = ["## Findings", "", FINDINGS_NOTES, "",
             "| claim | paper's words | verdict | budget (share of the paper's compute) | "
             "confirmed / refuted / inconclusive / insufficient / explained / not tested |", "|---|---|---|---|---|"]
    for r in summary.itertuples():
        counts = " / ".join(str(getattr(r, f"n_{v.replace(' ', '_')}")) for v in VERDICTS) + f" / {r.n_not_tested}"
        lines.append(f"| {r.claim} | “{r.words}” ({r.where}) | **{r.verdict}** | {r.budget} | {counts} |")
    lines += ["", _DETAIL_HEADER.format(key="claim"), "|" + "---|" * 15]
    lines += _comparison_lines(details, "claim")
    return "\n".join(lines) + "\n"


def write_findings(results: pd.DataFrame, out_dir: str | os.PathLike[str], *,
                   episodes: EpisodeOutcomes | None = None, reads: Sequence[str | os.PathLike[str]] = ()
                   ) -> dict[str, Path]:
    """Writes ``findings.csv`` (per claim), ``findings_details.csv``, ``findings_budget.csv`` and ``findings.md``.

    Args:
      reads: the scaling studies' committed files (``budget.evidence``): the findings end with what they
        say about the budget.

    Returns:
      kind → path.
    """
    from cmtouch.report import budget  # it reads this module's budget_text

    summary, details = findings(results, episodes=episodes)
    scaling_rows = budget.evidence(reads)
    out = Path(out_dir)
    return {
        "csv": atomic_write_text(out / "findings.csv", summary.to_csv(index=False)),
        "details": atomic_write_text(out / "findings_details.csv", details.to_csv(index=False)),
        "budget": atomic_write_text(out / "findings_budget.csv", scaling_rows.to_csv(index=False)),
        "md": atomic_write_text(out / "findings.md",
                                findings_markdown(summary, details) + "\n" + budget.markdown(scaling_rows)),
    }


# ----------------------------------------------------------------------------- does pretraining learn?

_PROPS = (("target", ("props:all",)),)


def learning_checks(results: pd.DataFrame, best: str | None, *, episodes: EpisodeOutcomes | None = None) -> pd.DataFrame:
    """The question before the paper's claims: do the frozen pretrained features beat the baselines?

    On props-within, by the same verdict rule as the claims: the best objective
    (``best``, chosen on the validation carve, never on test) against raw features
    and against the frozen random encoder at 1 and at 5 shots; and each
    objective against the random encoder over all shots ("the mean over shots").

    Returns:
      One row per comparison (the columns of ``findings``' details, plus ``check``).
    """
    rows = []
    if best is not None:
        for k in (1, 5):
            for base in ("raw", RANDOM):
                comp = Comparison(f"best objective ({best}) vs {base}, props within, {k} shot", ("within",),
                                  Side((best,), filters=_PROPS), Side((base,), filters=_PROPS), shots=(k,))
                rows += [dict(check=f"best vs {base} @{k}", **r) for r in evaluate_comparison(results, comp, episodes=episodes)]
    comp = Comparison("each objective vs the frozen random encoder, props within, all shots", ("within",),
                      Side((CROSS_MODAL,), each=True, filters=_PROPS), Side((RANDOM,), filters=_PROPS))
    rows += [dict(check="objective vs random", **r) for r in evaluate_comparison(results, comp, episodes=episodes)]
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
    checks = checks.reindex(columns=["check", *DETAIL_COLUMNS[1:]])
    lines += ["", _DETAIL_HEADER.format(key="check"), "|" + "---|" * 15]
    lines += _comparison_lines(checks, "check")
    return "\n".join(lines) + "\n"


def write_learning_checks(results: pd.DataFrame, out_dir: str | os.PathLike[str], best: str | None, *,
                          episodes: EpisodeOutcomes | None = None) -> dict[str, Path]:
    """Writes ``learning_checks.csv`` and ``learning_checks.md``."""
    checks = learning_checks(results, best, episodes=episodes)
    out = Path(out_dir)
    return {"csv": atomic_write_text(out / "learning_checks.csv", checks.to_csv(index=False)),
            "md": atomic_write_text(out / "learning_checks.md", learning_checks_markdown(checks, best))}
