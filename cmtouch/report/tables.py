"""Few-shot tables laid out like the paper's, as CSV + Markdown + LaTeX.

Tables (rows = methods, values = accuracy in %, mean ± std over seeds):
* ``main_table``: few-shot object classification, blocks Props | YCB
  (experiment "within"), columns shots + mean;
* ``supplement_table(1|2|3)``: unseen objects (Props, YCB) and cross-dataset,
  two blocks each as in supplement Tables 1–3;
* ``pose_table``: pose estimation, mean over objects per shot (+ mean);
* ``pose_object_table``: 10-shot pose accuracy per object (supplement Table 4);
* ``input_rules_table``: unseen and cross-dataset, each frozen encoder under the
  headline input rule (the target task's training statistics) and under the
  source set's (``<method>~src``, shown "(source stats)"), beside raw and scratch.

Rows are runs counted once: a method without a pretraining seed (raw, scratch)
has one run per few-shot seed, the others one per (pretraining, few-shot) seed.

The "mean" column is the mean over the shot columns that have results for
every method of the block (the header says which when shots are missing).
The best value per column is marked (bold in Markdown and LaTeX, ``best``
in the cell CSV). Every shown number is finite; an empty cell carries a note
(e.g. "n/a: fewer than 100 train episodes per class (min 40)", "n/a: not run").

``compare_with_paper`` lines up every cell of supplement Tables 1–4 with ours.
Reads results tables only (``cmtouch.evaluate.experiments.RESULT_COLUMNS``).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from cmtouch.data.splits import SHOTS
from cmtouch.evaluate.stats import with_run_ids
from cmtouch.files import atomic_write_text
from cmtouch.report.paper_numbers import (
    PAPER_METHODS,
    SUPPLEMENT_BLOCKS,
    YCB_OBJECT_COLUMNS,
    PaperBlock,
    paper_method_name,
)

NOT_RUN = "n/a: not run"


@dataclasses.dataclass(frozen=True)
class Cell:
    """One table cell: a value with spread, or a note saying why it is empty.

    Attributes:
      value: mean accuracy in %, or None.
      std: std over seeds in %, or None.
      n: number of seeds behind the value.
      note: why ``value`` is None ("" when it is set).
      n_test: test episodes behind one seed's accuracy (0: unknown). With the
        seeds it says how finely a cell can move: one episode of 8 is 12.5 points
        (``make verify`` reads it).
    """

    value: float | None
    std: float | None = None
    n: int = 0
    note: str = ""
    n_test: int = 0

    def __post_init__(self) -> None:
        if self.value is None and not self.note:
            raise ValueError("an empty cell must carry a note")
        if self.value is not None and not math.isfinite(self.value):
            raise ValueError(f"cell value must be finite, got {self.value}")


@dataclasses.dataclass(frozen=True)
class Block:
    """Columns under one header (e.g. "Props: set1 → set2")."""

    title: str
    columns: tuple[str, ...]
    cells: dict[tuple[str, str], Cell]  # (row, column) → cell


@dataclasses.dataclass(frozen=True)
class Table:
    """A paper-style table.

    Attributes:
      name: file stem.
      caption: caption text.
      rows: row labels (methods), in order.
      blocks: column blocks.
    """

    name: str
    caption: str
    rows: tuple[str, ...]
    blocks: tuple[Block, ...]

    def best(self, block: Block, column: str) -> set[str]:
        """Rows holding the highest value of a column (ties all count)."""
        vals = {r: block.cells[(r, column)].value for r in self.rows}
        vals = {r: v for r, v in vals.items() if v is not None}
        if not vals:
            return set()
        top = max(vals.values())
        return {r for r, v in vals.items() if abs(v - top) < 1e-9}


SOURCE_STATS = "~src"  # the source-statistics variant of a frozen encoder (cmtouch.evaluate.run)


def is_variant(method: str) -> bool:
    """A feature variant (``cmc@last``) or an input-rule variant (``cmc~src``), not a headline row."""
    return "@" in method or method.endswith(SOURCE_STATS)


def display_name(method: str) -> str:
    """The paper's row name where it has one, else the method name as is (``cmc@last`` → ``CMC @last``)."""
    if method.endswith(SOURCE_STATS):
        return f"{display_name(method[: -len(SOURCE_STATS)])} (source stats)"
    if "@" in method:
        base, pooling = method.split("@", 1)
        return f"{display_name(base)} @{pooling}"
    return paper_method_name(method) or method


def order_methods(methods: Sequence[str]) -> list[str]:
    """Paper rows first in the paper's order, then the others (raw, random, fine-tune) sorted."""
    def key(m: str) -> tuple[int, int | str]:
        p = paper_method_name(m)
        return (0, PAPER_METHODS.index(p)) if p is not None else (1, m)

    return sorted(dict.fromkeys(methods), key=key)


def _n_test(rows: pd.DataFrame) -> int:
    """Test episodes behind one seed's accuracy: the smallest over the rows (0 when not recorded)."""
    if "n_test" not in rows or rows.empty:
        return 0
    n = pd.to_numeric(rows["n_test"], errors="coerce").dropna()
    return int(n.min()) if not n.empty else 0


def _cell_from(acc: pd.Series, notes: pd.Series, n_test: int = 0) -> Cell:
    vals = acc.dropna().to_numpy(dtype=float)
    if vals.size == 0:
        reasons = sorted({n for n in notes if isinstance(n, str) and n})
        return Cell(None, note="; ".join(reasons) if reasons else NOT_RUN)
    std = float(vals.std(ddof=1)) * 100 if vals.size > 1 else 0.0
    return Cell(float(vals.mean()) * 100, std, int(vals.size), n_test=n_test)


def _select(results: pd.DataFrame, experiment: str, source: str, target: str) -> pd.DataFrame:
    r = with_run_ids(results)  # mean ± std over runs (pretraining seed × few-shot seed)
    return r[(r["experiment"] == experiment) & (r["source"] == source) & (r["target"] == target)]


def _per_seed(df: pd.DataFrame, average_objects: bool) -> pd.DataFrame:
    """(method, shot, seed) → accuracy; for pose, the mean over objects (all must be present)."""
    if "n_test" not in df:
        df = df.assign(n_test=0)
    if not average_objects:
        return df[["method", "shot", "seed", "accuracy", "note", "n_test"]]
    n_obj = df["object"].nunique()
    g = df.groupby(["method", "shot", "seed"], sort=False)
    # A seed's mean over objects rests on all their test episodes together.
    out = g.agg(accuracy=("accuracy", "mean"), n=("accuracy", "count"), note=("note", "first"),
                n_test=("n_test", "sum")).reset_index()
    # A seed counts only when every object has a result; otherwise the mean would mix objects.
    out.loc[out["n"] < n_obj, "accuracy"] = np.nan
    short = (out["n"] < n_obj) & (out["note"] == "")
    out.loc[short, "note"] = f"n/a: results for fewer than {n_obj} objects"
    return out.drop(columns="n")


def shot_block(
    results: pd.DataFrame,
    title: str,
    experiment: str,
    source: str,
    target: str,
    methods: Sequence[str],
    shots: Sequence[int] = SHOTS,
    average_objects: bool = False,
) -> Block:
    """A block of columns shots + "mean" for one (experiment, source, target).

    Args:
      results: tidy results.
      title: block header.
      experiment: experiment name.
      source: pretraining set.
      target: few-shot set.
      methods: rows.
      shots: shot columns.
      average_objects: pose: average over objects per seed first.

    Returns:
      The ``Block``.
    """
    df = _per_seed(_select(results, experiment, source, target), average_objects)
    cells: dict[tuple[str, str], Cell] = {}
    for m in methods:
        dm = df[df["method"] == m]
        for k in shots:
            dk = dm[dm["shot"] == k]
            cells[(m, str(k))] = _cell_from(dk["accuracy"], dk["note"], _n_test(dk))
    # Mean over the shots every method of the block has.
    common = [k for k in shots if all(cells[(m, str(k))].value is not None for m in methods)]
    col = "mean" if len(common) == len(shots) else f"mean ({','.join(map(str, common))})" if common else "mean"
    for m in methods:
        dm = df[(df["method"] == m) & (df["shot"].isin(common))].dropna(subset=["accuracy"])
        if all(cells[(m, str(k))].note == NOT_RUN for k in shots):
            cells[(m, col)] = Cell(None, note=NOT_RUN)
            continue
        if not common:
            cells[(m, col)] = Cell(None, note="n/a: no shot count has results for every method")
            continue
        per_seed = dm.groupby("seed")["accuracy"].agg(["mean", "count"])
        per_seed = per_seed[per_seed["count"] == len(common)]["mean"]
        if per_seed.empty:
            cells[(m, col)] = Cell(None, note=f"n/a: no seed has all shots {common}")
            continue
        std = float(per_seed.std(ddof=1)) * 100 if per_seed.size > 1 else 0.0
        cells[(m, col)] = Cell(float(per_seed.mean()) * 100, std, int(per_seed.size), n_test=_n_test(dm))
    return Block(title, tuple(str(k) for k in shots) + (col,), cells)


def _methods_in(results: pd.DataFrame, experiment: str, methods: Sequence[str] | None) -> tuple[str, ...]:
    if methods is not None:
        return tuple(methods)
    have = results.loc[results["experiment"] == experiment, "method"].unique().tolist()
    # Feature and input-rule variants have their own tables; the main tables show the headline rows.
    return tuple(order_methods([m for m in have if not is_variant(m)]))


def feature_variants_table(results: pd.DataFrame, shots: Sequence[int] = SHOTS, headline: str | None = None) -> Table:
    """Every method under every episode feature (within experiment): blocks Props | YCB.

    Rows are ``<method>`` (the headline feature) and ``<method>@<pooling>``
    (``raw@last`` = the raw last step), grouped by method.
    """
    have = [m for m in results.loc[results["experiment"] == "within", "method"].unique().tolist() if "+" not in m]
    base = order_methods(dict.fromkeys(m.split("@", 1)[0] for m in have))
    rows = tuple(m for b in base for m in sorted((m for m in have if m.split("@", 1)[0] == b), key=lambda m: ("@" in m, m)))
    blocks = tuple(shot_block(results, title, "within", f"{ds}:all", f"{ds}:all", rows, shots)
                   for title, ds in (("Props", "props"), ("YCB", "ycb")))
    say = f"plain names = the headline feature ({headline}, chosen on validation episodes)" if headline else "plain names = the headline feature"
    return Table("feature_variants", f"Episode features: last step, mean over steps, both ({say}); accuracy %, mean ± std over runs.",
                 rows, blocks)


def input_rules_table(results: pd.DataFrame, shots: Sequence[int] = SHOTS) -> Table:
    """Unseen and cross-dataset under both input rules: each frozen encoder, then its ``~src`` twin; raw, scratch.

    The headline rule standardises every encoder's inputs with the target
    task's label-free training statistics; "(source stats)" rows use the
    pretraining set's, the rule that favours raw features. Raw features need none.
    """
    exps = [e for e in ("unseen", "cross") if (results["experiment"] == e).any()]
    have = results.loc[results["experiment"].isin(exps), "method"].unique().tolist()
    base = order_methods([m for m in have if not is_variant(m) and "+" not in m])
    rows = tuple(m for b in base for m in (b, b + SOURCE_STATS) if m in have)
    pbs = [b for b in SUPPLEMENT_BLOCKS if b.experiment in exps and b.shot is None]
    blocks = tuple(shot_block(results, b.title, b.experiment, b.source, b.target, rows, shots) for b in pbs)
    return Table("input_rules", "Input statistics: the target task's training episodes (plain rows, the headline) "
                 "vs the source set's ((source stats) rows); unseen objects and cross-dataset, accuracy %, "
                 "mean ± std over runs.", rows, blocks)


def main_table(results: pd.DataFrame, methods: Sequence[str] | None = None, shots: Sequence[int] = SHOTS) -> Table:
    """Few-shot classification, pretrained on the whole dataset: blocks Props | YCB."""
    rows = _methods_in(results, "within", methods)
    blocks = tuple(
        shot_block(results, title, "within", f"{ds}:all", f"{ds}:all", rows, shots)
        for title, ds in (("Props", "props"), ("YCB", "ycb"))
    )
    return Table("fewshot_main", "Few-shot classification - Props and YCB dataset (accuracy %, mean ± std over seeds).",
                 rows, blocks)


def _supplement_blocks(number: int) -> list[PaperBlock]:
    blocks = [b for b in SUPPLEMENT_BLOCKS if b.table == f"Table {number}"]
    if not blocks:
        raise ValueError(f"no supplement Table {number}; valid: 1, 2, 3, 4")
    return blocks


def supplement_table(results: pd.DataFrame, number: int, methods: Sequence[str] | None = None,
                     shots: Sequence[int] = SHOTS) -> Table:
    """Supplement Table 1 (Props unseen), 2 (YCB unseen) or 3 (cross-dataset), our numbers."""
    if number not in (1, 2, 3):
        raise ValueError(f"supplement_table takes 1, 2 or 3 (Table 4 is pose_object_table), got {number}")
    pbs = _supplement_blocks(number)
    rows = _methods_in(results, pbs[0].experiment, methods)
    blocks = tuple(shot_block(results, b.title, b.experiment, b.source, b.target, rows, shots) for b in pbs)
    captions = {
        1: "Evaluation on unseen objects - Props classification, from Set1 to Set2, and from Set2 to Set1.",
        2: "Evaluation on unseen objects - YCB objects classification, from Set1 to Set2, and from Set2 to Set1.",
        3: "Evaluation on unseen objects across datasets, from Props to YCB objects, and from YCB objects to Props.",
    }
    return Table(f"supplement_table{number}", captions[number] + " Accuracy %, mean ± std over seeds.", rows, blocks)


def pose_table(results: pd.DataFrame, methods: Sequence[str] | None = None, shots: Sequence[int] = SHOTS) -> Table:
    """Pose estimation: accuracy averaged over objects, per shot count (+ mean)."""
    rows = _methods_in(results, "pose", methods)
    block = shot_block(results, "YCB pose (mean over objects)", "pose", "ycb:all", "ycb:pose", rows, shots,
                       average_objects=True)
    return Table("pose_mean", "Pose estimation: accuracy across all objects (%, mean over objects, then mean ± std over seeds).",
                 rows, (block,))


def pose_object_table(results: pd.DataFrame, shot: int = 10, methods: Sequence[str] | None = None) -> Table:
    """Pose accuracy per YCB object at one shot count (supplement Table 4 at 10 shots)."""
    rows = _methods_in(results, "pose", methods)
    df = _select(results, "pose", "ycb:all", "ycb:pose")
    df = df[df["shot"] == shot]
    cells = {}
    for m in rows:
        for obj in YCB_OBJECT_COLUMNS:
            d = df[(df["method"] == m) & (df["object"] == obj)]
            cells[(m, obj)] = _cell_from(d["accuracy"], d["note"], _n_test(d))
    block = Block(f"{shot}-shot pose estimation", YCB_OBJECT_COLUMNS, cells)
    return Table(f"pose_objects_{shot}shot", f"Evaluation on {shot}-shots pose estimation of all ten YCB objects (%).",
                 rows, (block,))


# ----------------------------------------------------------------------------- rendering

def _fmt(cell: Cell) -> str:
    if cell.value is None:
        return cell.note
    return f"{cell.value:.1f} ± {cell.std:.1f}" if cell.n > 1 else f"{cell.value:.1f}"


def to_markdown(table: Table) -> str:
    """Markdown: one header row "block | column", best per column in bold."""
    header = ["method"] + [f"{b.title}: {c}" if len(table.blocks) > 1 else c for b in table.blocks for c in b.columns]
    lines = [f"**{table.caption}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in table.rows:
        out = [display_name(r)]
        for b in table.blocks:
            for c in b.columns:
                s = _fmt(b.cells[(r, c)])
                out.append(f"**{s}**" if r in table.best(b, c) else s)
        lines.append("| " + " | ".join(out) + " |")
    return "\n".join(lines) + "\n"


_TEX = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
        "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\\": r"\textbackslash{}",
        "±": r"$\pm$", "→": r"$\rightarrow$"}


def _tex(s: str) -> str:
    return "".join(_TEX.get(ch, ch) for ch in s)


def to_latex(table: Table) -> str:
    """LaTeX tabular (booktabs), a multicolumn header per block, best per column in bold."""
    ncols = sum(len(b.columns) for b in table.blocks)
    lines = [r"\begin{table}[t]\centering", rf"\caption{{{_tex(table.caption)}}}", rf"\label{{tab:{table.name}}}",
             r"\resizebox{\linewidth}{!}{%", r"\begin{tabular}{l" + "c" * ncols + "}", r"\toprule"]
    if len(table.blocks) > 1:
        lines.append(" & " + " & ".join(rf"\multicolumn{{{len(b.columns)}}}{{c}}{{{_tex(b.title)}}}" for b in table.blocks) + r" \\")
    lines.append("method & " + " & ".join(_tex(c) for b in table.blocks for c in b.columns) + r" \\")
    lines.append(r"\midrule")
    for r in table.rows:
        out = [_tex(display_name(r))]
        for b in table.blocks:
            for c in b.columns:
                s = _tex(_fmt(b.cells[(r, c)]))
                out.append(rf"\textbf{{{s}}}" if r in table.best(b, c) else s)
        lines.append(" & ".join(out) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def to_frames(table: Table) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(wide, cells): the wide layout (mean or note per cell) and one row per cell with its statistics."""
    wide_rows, cell_rows = [], []
    for r in table.rows:
        row: dict[str, object] = {"method": display_name(r)}
        for b in table.blocks:
            best_cols = {c: table.best(b, c) for c in b.columns}
            for c in b.columns:
                cell = b.cells[(r, c)]
                key = f"{b.title}|{c}" if len(table.blocks) > 1 else c
                row[key] = round(cell.value, 2) if cell.value is not None else cell.note
                cell_rows.append(dict(table=table.name, block=b.title, method=display_name(r), result_method=r, column=c,
                                      mean=cell.value, std=cell.std, n_seeds=cell.n, n_test=cell.n_test,
                                      best=r in best_cols[c], note=cell.note))
        wide_rows.append(row)
    return pd.DataFrame(wide_rows), pd.DataFrame(cell_rows)


def write_table(table: Table, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Writes ``<name>.csv`` (wide), ``<name>_cells.csv``, ``<name>.md`` and ``<name>.tex``.

    Returns:
      kind → path.
    """
    out = Path(out_dir)
    wide, cells = to_frames(table)
    return {
        "csv": atomic_write_text(out / f"{table.name}.csv", wide.to_csv(index=False)),
        "cells": atomic_write_text(out / f"{table.name}_cells.csv", cells.to_csv(index=False)),
        "md": atomic_write_text(out / f"{table.name}.md", to_markdown(table)),
        "tex": atomic_write_text(out / f"{table.name}.tex", to_latex(table)),
    }


# ----------------------------------------------------------------------------- paper comparison

def compare_with_paper(results: pd.DataFrame, shots: Sequence[int] = SHOTS) -> pd.DataFrame:
    """Every cell of supplement Tables 1–4: paper vs ours (in %), difference ours − paper.

    A paper row is matched to the results' method whose ``paper_method_name``
    equals it. Means are compared like for like: when we ran fewer shots than
    the paper's seven, the "mean" row holds the paper's mean and ours over the
    shots *both* ran (the column and the note say which), never the paper's
    1…100 mean against ours over 1/5/20.

    Returns:
      DataFrame: table, block, method, column, paper, ours, ours_std, n_seeds, diff, note.
    """
    by_paper: dict[str, str] = {}
    for m in results["method"].unique():
        p = paper_method_name(m)
        if p is not None:
            by_paper.setdefault(p, m)
    rows = []
    for pb in SUPPLEMENT_BLOCKS:
        methods = [by_paper[p] for p in PAPER_METHODS if p in by_paper]
        if pb.shot is None:
            block = shot_block(results, pb.title, pb.experiment, pb.source, pb.target, methods, shots) if methods else None
            # Paper shot column → ours where evaluated; "mean" → our mean column (its label says over which shots).
            ours_cols = {c: c for c in block.columns[:-1]} | {"mean": block.columns[-1]} if block else {}
        else:
            block = pose_object_table(results, pb.shot, methods).blocks[0] if methods else None
            ours_cols = {c: c for c in pb.columns}
        shot_cols = [c for c in pb.columns if c != "mean"]
        both = [c for c in shot_cols if c in ours_cols] if pb.shot is None else []
        for p in PAPER_METHODS:
            for j, col in enumerate(pb.columns):
                paper = pb.values[p][j]
                cell = None
                note = NOT_RUN
                column = col
                if block is not None and p in by_paper:
                    if col == "mean" and pb.shot is None and len(both) < len(shot_cols):
                        # Like for like: both means over the shots both ran.
                        column = f"mean ({','.join(both)})" if both else "mean"
                        vals = [block.cells[(by_paper[p], c)] for c in both]
                        if both and all(v.value is not None for v in vals):
                            paper = float(np.mean([pb.values[p][pb.columns.index(c)] for c in both]))
                            cell = Cell(float(np.mean([v.value for v in vals])), None, min(v.n for v in vals))
                            note = f"means over the shots both ran ({','.join(both)}); the paper's 1…100 mean is {pb.values[p][j]:.1f}"
                        else:
                            note = "n/a: no shot count both ran has results"
                    elif col in ours_cols:
                        cell = block.cells[(by_paper[p], ours_cols[col])]
                        note = cell.note
                    else:
                        note = f"n/a: {col} shots not evaluated"
                ours = None if cell is None else cell.value
                rows.append(dict(table=pb.table, block=pb.title, method=p, column=column, paper=paper, ours=ours,
                                 ours_std=None if cell is None else cell.std, n_seeds=0 if cell is None else cell.n,
                                 diff=None if ours is None else ours - paper, note=note))
    return pd.DataFrame(rows)


def comparison_markdown(comp: pd.DataFrame) -> str:
    """Markdown of ``compare_with_paper``: paper / ours / diff per cell."""
    lines = ["| table | block | method | column | paper | ours | diff |", "|---|---|---|---|---|---|---|"]
    for r in comp.itertuples():
        ours = f"{r.ours:.1f}" if r.ours is not None and np.isfinite(r.ours) else r.note
        diff = f"{r.diff:+.1f}" if r.diff is not None and np.isfinite(r.diff) else "n/a"
        lines.append(f"| {r.table} | {r.block} | {r.method} | {r.column} | {r.paper:.1f} | {ours} | {diff} |")
    return "\n".join(lines) + "\n"


def _has_values(table: Table) -> bool:
    return any(c.value is not None for b in table.blocks for c in b.cells.values())


def write_all(results: pd.DataFrame, out_dir: str | os.PathLike[str], shots: Sequence[int] = SHOTS,
              pose_shots: Sequence[int] | None = None, pose_object_shot: int | None = 10,
              headline: str | None = None) -> dict[str, dict[str, Path]]:
    """Writes every table whose experiment has results, plus the paper comparison.

    Args:
      results: tidy few-shot results.
      out_dir: where the tables go.
      shots: columns of the classification tables.
      pose_shots: columns of the pose table (None: ``shots``); presets whose pose
        experiment has fewer train episodes per pose than the others use it.
      pose_object_shot: shot of the per-object pose table (the paper's 10;
        None: the largest pose shot run).
      headline: the headline episode feature (named in the feature-variants table).

    Returns:
      table name → kind → path.

    Raises:
      ValueError: a table would hold no value at all (every cell n/a): that is a
        pipeline failure (e.g. a shot count the preset never ran), not an output.
    """
    pose_shots = list(shots) if pose_shots is None else list(pose_shots)
    have = set(results["experiment"].unique())
    tables: list[Table] = []
    if "within" in have:
        tables.append(main_table(results, shots=shots))
        if results.loc[results["experiment"] == "within", "method"].str.contains("@").any():
            tables.append(feature_variants_table(results, shots, headline))
    if "unseen" in have:
        tables += [supplement_table(results, 1, shots=shots), supplement_table(results, 2, shots=shots)]
    if "cross" in have:
        tables.append(supplement_table(results, 3, shots=shots))
    if results["method"].str.endswith(SOURCE_STATS).any():
        tables.append(input_rules_table(results, shots))
    if "pose" in have:
        run_shots = sorted(results.loc[results["experiment"] == "pose", "shot"].unique().tolist())
        if pose_object_shot is None:
            pose_object_shot = int(run_shots[-1])
        if pose_object_shot not in run_shots:
            raise ValueError(f"pose_object_shot {pose_object_shot} was not run (pose shots: {run_shots})")
        tables += [pose_table(results, shots=pose_shots), pose_object_table(results, pose_object_shot)]
    empty = [t.name for t in tables if not _has_values(t)]
    if empty:
        raise ValueError(f"tables {empty} would hold no value (every cell n/a); check the shots and methods asked for")
    written = {t.name: write_table(t, out_dir) for t in tables}
    comp = compare_with_paper(results, sorted(set(shots) | set(pose_shots)))
    out = Path(out_dir)
    written["paper_comparison"] = {
        "csv": atomic_write_text(out / "paper_comparison.csv", comp.to_csv(index=False)),
        "md": atomic_write_text(out / "paper_comparison.md", comparison_markdown(comp)),
    }
    return written
