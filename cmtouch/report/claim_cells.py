"""The cells of a claim's comparison: each side's results in a cell, paired with the other side's and aligned.

A cell is one combination of the comparison's ``match_on`` columns. Each side
of a cell is the mean over its methods of correctness per (pretraining seed,
few-shot seed, test episode) (:class:`Part`); :func:`stacked` turns a stratum
of paired cells into the one balanced array of A − B that
:func:`cmtouch.evaluate.stats.crossed_interval` takes (see
:mod:`cmtouch.report.claims`).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from cmtouch.evaluate.results import NO_PRETRAIN, EpisodeOutcomes

if TYPE_CHECKING:
    from cmtouch.report.claims import Comparison, Side


def cell_keys(comp: Comparison) -> list[str]:
    return [k for k in comp.match_on if k not in ("seed", "pretrain_seed")]


def _side_rows(df: pd.DataFrame, methods: list[str], side: Side, keys: list[str]) -> pd.DataFrame:
    """The rows of a side: its methods, its filters ("@max"/"@min" per paired cell)."""
    d = df[df["method"].isin(methods)]
    for col, allowed in side.filters:
        if allowed in (("@max",), ("@min",)):
            if d.empty:
                return d
            # Extremes per paired cell, so an experiment capped at fewer shots uses its own largest.
            ext = d.groupby(keys, dropna=False)[col].transform("max" if allowed == ("@max",) else "min")
            d = d[d[col] == ext]
        else:
            d = d[d[col].isin(allowed)]
    return d


@dataclasses.dataclass(frozen=True)
class Part:
    """One side of one cell: values ``[nP, nS, nE]`` (nP = 1 when it has no pretraining seed), their units."""

    values: np.ndarray
    units: tuple | None  # one id per episode (dataset, pool row); None: run accuracy, no episodes
    p_levels: tuple[int, ...]  # () when no method of the side depends on a pretraining seed
    s_levels: tuple[int, ...]


def _outcome(row: Any, episodes: EpisodeOutcomes | None) -> tuple[np.ndarray, tuple | None] | None:
    """A result row's per-episode correctness and episode ids; its accuracy alone without a sidecar (None: absent)."""
    if episodes is None:
        return np.array([row.accuracy], dtype=np.float64), None
    ps = NO_PRETRAIN if pd.isna(row.pretrain_seed) else int(row.pretrain_seed)
    hit = episodes.get((row.experiment, row.source, row.target, row.object, row.method, int(row.shot), int(row.seed), ps))
    if hit is None:
        return None
    dataset = str(row.target).split(":")[0]
    return np.asarray(hit[1], dtype=np.float64), tuple((dataset, int(r)) for r in hit[0])


Runs = dict[tuple, object]  # (pretraining seed or None, few-shot seed) → result row (a namedtuple)


def _index(rows: pd.DataFrame, keys: list[str]) -> dict[tuple, dict[str, Runs]]:
    """Result rows by cell key, then method, then (pretraining seed, few-shot seed); read once per comparison."""
    out: dict[tuple, dict[str, Runs]] = {}
    for r in rows.itertuples(index=False):
        runs = out.setdefault(tuple(getattr(r, k) for k in keys), {}).setdefault(r.method, {})
        run = (None if pd.isna(r.pretrain_seed) else int(r.pretrain_seed), int(r.seed))
        if run in runs:
            raise ValueError(f"method {r.method!r}: duplicate (pretraining seed, seed) {run} in cell {keys}")
        runs[run] = r
    return out


def _part(by_method: dict[str, Runs], methods: list[str], episodes: EpisodeOutcomes | None) -> Part | None:
    """The mean over ``methods`` of one cell's side on the (pretraining seed, few-shot seed) grid they all have.

    A method without a pretraining seed (raw, scratch) enters every pretraining seed's slot with its one run.
    None when a method, a grid point or a per-episode record is missing.
    """
    if any(m not in by_method for m in methods):
        return None
    runs = [by_method[m] for m in methods]
    with_p = [{p for p, _ in r if p is not None} for r in runs if any(p is not None for p, _ in r)]
    p_levels = tuple(sorted(set.intersection(*with_p))) if with_p else ()
    s_levels = tuple(sorted(set.intersection(*({s for _, s in r} for r in runs))))
    if (with_p and not p_levels) or not s_levels:
        return None
    vectors: list[np.ndarray] = []
    units = None
    for r in runs:
        depends = any(p is not None for p, _ in r)
        for p in p_levels or (None,):
            for s in s_levels:
                row = r.get((p if depends else None, s))
                got = _outcome(row, episodes) if row is not None else None
                if got is None:
                    return None
                if units is not None and got[1] != units:
                    raise ValueError(f"methods {methods}: different test episodes in one cell")
                units = got[1]
                vectors.append(got[0])
    shape = (len(methods), max(len(p_levels), 1), len(s_levels), -1)
    return Part(np.stack(vectors).reshape(shape).mean(axis=0), units, p_levels, s_levels)


Cell = tuple[tuple, Part, Part]  # (cell key, side A, side B)


def paired_cells(df: pd.DataFrame, comp: Comparison, a_methods: list[str], b_methods: list[str], side_a: Side,
                  side_b: Side, episodes: EpisodeOutcomes | None) -> list[Cell]:
    """Every cell both sides have, each side averaged over its methods (one method per cell when keyed by method)."""
    keys = cell_keys(comp)
    index_a = _index(_side_rows(df, a_methods, side_a, keys), keys)
    index_b = _index(_side_rows(df, b_methods, side_b, keys), keys)
    out = []
    for key in sorted(set(index_a) & set(index_b), key=str):
        ma, mb = (a_methods, b_methods) if "method" not in keys else ([key[keys.index("method")]],) * 2
        pa, pb = _part(index_a[key], ma, episodes), _part(index_b[key], mb, episodes)
        if pa is not None and pb is not None:
            out.append((key, pa, pb))
    return out


def align(a: Part, b: Part) -> tuple[np.ndarray, np.ndarray, tuple[int, ...], tuple[int, ...]] | None:
    """Both sides on their common (pretraining seed, few-shot seed) grid; a side without one is broadcast."""
    ps = tuple(sorted(set(a.p_levels or b.p_levels) & set(b.p_levels or a.p_levels)))
    ss = tuple(sorted(set(a.s_levels) & set(b.s_levels)))
    if not ss or ((a.p_levels or b.p_levels) and not ps):
        return None

    def take(part: Part) -> np.ndarray:
        rows = [part.p_levels.index(p) for p in ps] if part.p_levels else [0] * max(len(ps), 1)
        return part.values[rows][:, [part.s_levels.index(s) for s in ss]]

    return take(a), take(b), ps, ss


def stacked(cells: list[Cell]) -> tuple[np.ndarray, tuple[str, ...], float, float] | None:
    """One stratum's cells as one balanced array over (P,) S (, E), the mean of A and of B over cells.

    With episodes, unit u is one test episode: ``D[p, s, u]`` sums every cell's
    ``±value / (C · n_episodes)`` at that episode (+ for A, − for B), scaled by
    the unit count, so the mean of D is the mean over cells of mean(A) − mean(B)
    and an episode shared by several cells is one unit.
    """
    aligned = [align(pa, pb) for _, pa, pb in cells]
    if any(x is None for x in aligned):
        return None
    grids = {(x[2], x[3]) for x in aligned if x is not None}
    if len(grids) != 1:
        return None
    ps, _ = grids.pop()
    n = len(cells)
    mean_a = float(np.mean([x[0].mean() for x in aligned if x is not None]))
    mean_b = float(np.mean([x[1].mean() for x in aligned if x is not None]))
    if cells[0][1].units is None:  # run accuracies: the cells' mean difference per (p, s)
        d = sum((x[0][..., 0] - x[1][..., 0]) for x in aligned if x is not None) / n
        return (d if ps else d[0]), (("P", "S") if ps else ("S",)), mean_a, mean_b
    index: dict = {}
    for _, pa, pb in cells:
        for u in (*pa.units, *pb.units):  # type: ignore[misc]
            index.setdefault(u, len(index))
    d = np.zeros((*aligned[0][0].shape[:2], len(index)))  # type: ignore[index]
    for (_, pa, pb), (va, vb, _, _) in zip(cells, aligned):  # type: ignore[misc]
        d[:, :, np.array([index[u] for u in pa.units or ()], dtype=np.int64)] += va / (n * va.shape[-1])
        d[:, :, np.array([index[u] for u in pb.units or ()], dtype=np.int64)] -= vb / (n * vb.shape[-1])
    d *= len(index)
    return (d if ps else d[0]), (("P", "S", "E") if ps else ("S", "E")), mean_a, mean_b
