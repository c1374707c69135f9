"""The scaling study's score and its reading (``docs/scaling.md`` states the rule; this module applies it).

Every kept checkpoint of every run (``cmtouch.pretrain_scaling``) and the raw
features are scored on props within at the same shots and few-shot seeds
(:func:`score`, paired: the subsets and classifier inits of a (shot, seed)
cell are the same for every method). :func:`run_table` averages each run's
checkpoints over shots and seeds and takes Δ₀ (minus the run's own step 0)
and Δraw; :func:`slopes` fits Δ₀ against log₂ steps per run; :func:`verdicts`
turns the slopes and the largest budget's levels into the rule's words.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats as sps

from cmtouch.evaluate import experiments as ex
from cmtouch.evaluate import stats
from cmtouch.evaluate.tasks import Protocol
from cmtouch.pretrain_scaling import ScalingRun, kept_steps

#: The paper's pretraining, in touch steps: 300 000 optimizer steps of 16 sequences × 200 steps.
PAPER_TOUCH_STEPS = 300_000 * 16 * 200
#: Steps the slope is fitted over (step 0 is the reference, not a point of the fit).
SLOPE_MIN_STEP = 100
#: A slope interval inside ±FLAT_MARGIN points per doubling reads "flat".
FLAT_MARGIN = 0.5
#: The per-run slopes CSV's number format: the findings' budget table reads it back and recomputes the
#: verdicts, so it keeps enough digits for its means to round as the verdict table's (4 decimals did not:
#: a mean of 0.47500 printed +0.48 there and +0.47 here).
SLOPES_FORMAT = "%.10g"
RAW = "raw"


def method_name(run: ScalingRun, step: int) -> str:
    """The results' method name of a run's checkpoint, e.g. ``gen/props-seed100@800``."""
    return f"{run.name}@{step}"


@dataclasses.dataclass(frozen=True)
class KeptCheckpoints:
    """The study's kept checkpoints: every run's ``kept_steps``, under one artifacts root.

    Attributes:
      runs: the pretraining runs (``cmtouch.pretrain_scaling.plan``).
      root: the preset's artifacts root (``ScalingRun.directory`` under it).
      keep_steps: the steps every run keeps, up to its length (``kept_steps``).
    """

    runs: Sequence[ScalingRun]
    root: str | Path
    keep_steps: Sequence[int]


def checkpoint_features(pool: ex.EpisodePool, checkpoints: KeptCheckpoints, cache: str | Path, *,
                        pooling: str = "mean", progress: bool = True) -> dict[str, np.ndarray]:
    """Frozen episode features of every kept checkpoint (cached by checkpoint and data under ``cache``)."""
    from tqdm.auto import tqdm

    from cmtouch.evaluate.features import FeatureCache, cached_features, data_fingerprint
    from cmtouch.evaluate.run import load_frozen_encoder
    from cmtouch.train import checkpoint_path

    assert pool.inputs is not None
    fingerprint = data_fingerprint(pool.inputs)
    todo = [(r, s) for r in checkpoints.runs for s in kept_steps(r, checkpoints.keep_steps)]
    out: dict[str, np.ndarray] = {}
    for run, step in tqdm(todo, desc="features", disable=not progress):
        path = checkpoint_path(run.directory(checkpoints.root), step)
        if not path.is_file():
            raise FileNotFoundError(f"scaling: no checkpoint {path} (run notebook 07 first)")
        out[method_name(run, step)] = cached_features(load_frozen_encoder(path), path, pool.inputs, FeatureCache(cache),
                                                      pooling=pooling, fingerprint=fingerprint)
    return out


def _score_chunk(pool: ex.EpisodePool, methods: dict[str, np.ndarray], protocol: Protocol,
                 experiment: str = "within") -> pd.DataFrame:
    import torch

    torch.set_num_threads(1)
    run = ex.run_pose if experiment == "pose" else ex.run_within
    return run(pool, methods, shots=protocol.shots, seeds=protocol.seeds, config=protocol.config,
               root_seed=protocol.root_seed, progress=protocol.progress)


def score(pool: ex.EpisodePool, features: Mapping[str, np.ndarray], protocol: Protocol, *, workers: int = 2,
          report: Callable[[str], None] = print, experiment: str = "within") -> pd.DataFrame:
    """Within (``experiment`` "pose": YCB pose) results of every feature set and raw mean+max, in ``workers`` processes.

    ``protocol`` (shots, seeds, recipe, root seed) is the same for every method.
    The few-shot subsets and inits depend on (shot, seed) only, so splitting the
    methods changes no number.
    """
    if experiment not in ("within", "pose"):
        raise ValueError(f"scaling.score: experiment must be 'within' or 'pose', got {experiment!r}")
    from cmtouch.evaluate.features import raw_features

    assert pool.inputs is not None
    methods = {RAW: raw_features(pool.inputs), **features}
    bare = dataclasses.replace(pool, inputs=None)  # frozen features only: no touch inputs to ship
    names = list(methods)
    chunks = [names[i::workers] for i in range(max(1, workers))]
    if workers <= 1:
        parts = [_score_chunk(bare, methods, protocol, experiment)]
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as executor:
            futures = [executor.submit(_score_chunk, bare, {n: methods[n] for n in c}, protocol, experiment)
                       for c in chunks if c]
            parts = []
            for i, f in enumerate(futures):
                parts.append(f.result())
                report(f"scored {sum(len(p) for p in parts)} cells ({i + 1}/{len(futures)} workers done)")
    results = pd.concat(parts, ignore_index=True)
    return annotate(results)


def annotate(results: pd.DataFrame) -> pd.DataFrame:
    """Adds ``arm``, ``dataset``, ``pretrain_seed`` and ``pretrain_step`` parsed from the method names."""
    out = results.copy()
    parsed = out["method"].map(_parse_method)
    out["arm"] = [p[0] for p in parsed]
    out["pretrain_seed"] = [p[1] for p in parsed]
    out["pretrain_step"] = [p[2] for p in parsed]
    return out


def _parse_method(name: str) -> tuple[str, int, int]:
    if name == RAW:
        return RAW, -1, -1
    run, step = name.rsplit("@", 1)
    arm, rest = run.split("/", 1)
    return arm, int(rest.rsplit("-seed", 1)[1]), int(step)


def run_table(results: pd.DataFrame, shots: Sequence[int] | None = None) -> pd.DataFrame:
    """Per run and step, in points: accuracy (mean over shots and seeds), Δ₀ = minus the run's step 0, Δraw = minus raw.

    ``shots`` restricts the mean (None: every shot). Differences are taken per
    (shot, seed) cell first, so they are paired.
    """
    r = results if shots is None else results[results["shot"].isin(list(shots))]
    r = r[np.isfinite(r["accuracy"])]
    raw = r[r["arm"] == RAW].set_index(["shot", "seed"])["accuracy"]
    learned = r[r["arm"] != RAW].copy()
    step0 = learned[learned["pretrain_step"] == 0].set_index(["arm", "pretrain_seed", "shot", "seed"])["accuracy"]
    key = pd.MultiIndex.from_frame(learned[["arm", "pretrain_seed", "shot", "seed"]])
    learned["delta0"] = learned["accuracy"].to_numpy() - step0.reindex(key).to_numpy()
    learned["delta_raw"] = learned["accuracy"].to_numpy() - raw.reindex(pd.MultiIndex.from_frame(learned[["shot", "seed"]])).to_numpy()
    table = (learned.groupby(["arm", "pretrain_seed", "pretrain_step"], as_index=False)
             [["accuracy", "delta0", "delta_raw"]].mean())
    table[["accuracy", "delta0", "delta_raw"]] *= 100  # points
    return table.sort_values(["arm", "pretrain_seed", "pretrain_step"], ignore_index=True)


def ols_slope(steps: Sequence[float], values: Sequence[float]) -> float:
    """Least-squares slope of ``values`` against log₂ ``steps`` (points per doubling)."""
    x, y = np.log2(np.asarray(steps, dtype=float)), np.asarray(values, dtype=float)
    if x.size < 2 or np.ptp(x) == 0:
        raise ValueError(f"ols_slope: need >= 2 distinct steps, got {list(steps)}")
    xc = x - x.mean()
    return float(np.sum(xc * (y - y.mean())) / np.sum(xc * xc))


def slopes(table: pd.DataFrame, min_step: int = SLOPE_MIN_STEP) -> pd.DataFrame:
    """Per run: the slope of Δ₀ against log₂ steps over steps ≥ ``min_step``, and Δ₀ / Δraw at its last step."""
    rows = []
    for (arm, seed), g in table.groupby(["arm", "pretrain_seed"]):
        fit = g[g["pretrain_step"] >= max(1, min_step)]
        last = g.loc[g["pretrain_step"].idxmax()]
        rows.append(dict(arm=arm, pretrain_seed=int(seed), slope=ols_slope(fit["pretrain_step"], fit["delta0"]),
                         last_step=int(last["pretrain_step"]), delta0_last=float(last["delta0"]),
                         delta_raw_last=float(last["delta_raw"]), n_steps=int(len(fit))))
    return pd.DataFrame(rows)


@dataclasses.dataclass(frozen=True)
class Interval:
    """A mean with its two-sided t interval over ``n`` independent values."""

    mean: float
    low: float
    high: float
    n: int

    def __str__(self) -> str:
        return f"{self.mean:+.2f} [{self.low:+.2f}, {self.high:+.2f}] (n = {self.n})"

    def level(self) -> str:
        """The interval of a level (an accuracy), unsigned, one decimal."""
        return f"{self.mean:.1f} [{self.low:.1f}, {self.high:.1f}]"


def t_interval(values: Sequence[float], level: float = 0.95) -> Interval:
    """Mean and t interval (n − 1 df); one value gives an unbounded interval (no spread to estimate)."""
    s = stats.t_interval(values, level, unbounded_single=True)
    return Interval(s.mean, s.ci_low, s.ci_high, s.n)


def welch_interval(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> Interval:
    """mean(a) − mean(b) with Welch's t interval (Welch–Satterthwaite df)."""
    a_, b_ = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a_.size < 2 or b_.size < 2:
        return Interval(float(a_.mean() - b_.mean()), -math.inf, math.inf, int(a_.size + b_.size))
    va, vb = a_.var(ddof=1) / a_.size, b_.var(ddof=1) / b_.size
    se = math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (a_.size - 1) + vb**2 / (b_.size - 1)) if se > 0 else a_.size + b_.size - 2
    half = float(sps.t.ppf(0.5 + level / 2, df)) * se
    diff = float(a_.mean() - b_.mean())
    return Interval(diff, diff - half, diff + half, int(a_.size + b_.size))


def slope_verdict(ci: Interval) -> str:
    """Rule 1 of docs/scaling.md."""
    if ci.low > 0:
        return "grows with compute"
    if ci.high < 0:
        return "shrinks with compute"
    if -FLAT_MARGIN <= ci.low and ci.high <= FLAT_MARGIN:
        return "flat"
    return "inconclusive"


def level_verdict(ci: Interval, baseline: str) -> str:
    """Rule 2 of docs/scaling.md."""
    if ci.low > 0:
        return f"beats {baseline}"
    if ci.high < 0:
        return f"below {baseline}"
    return f"not distinguishable from {baseline}"


def verdicts(per_run: pd.DataFrame, *, pooled_arms: Sequence[str] = ("gen", "cmc"), control: str = "gen-shuffled",
             paired_arm: str = "gen") -> pd.DataFrame:
    """The rule's verdicts: per arm and pooled (slope, Δ₀ and Δraw at the last step) and the cross-modal test."""
    groups: dict[str, pd.DataFrame] = {arm: g for arm, g in per_run.groupby("arm")}
    pooled = per_run[per_run["arm"].isin(list(pooled_arms))]
    if len(pooled) and len(set(pooled["arm"])) > 1:
        groups["pooled (" + " + ".join(a for a in pooled_arms if a in groups) + ")"] = pooled
    rows = []
    for arm, g in groups.items():
        s, d0, dr = t_interval(g["slope"]), t_interval(g["delta0_last"]), t_interval(g["delta_raw_last"])
        rows.append(dict(arm=arm, seeds=len(g), slope=str(s), slope_verdict=slope_verdict(s),
                         delta0_last=str(d0), delta0_verdict=level_verdict(d0, "its random init"),
                         delta_raw_last=str(dr), delta_raw_verdict=level_verdict(dr, "raw"),
                         slope_mean=s.mean, slope_low=s.low, slope_high=s.high))
    out = pd.DataFrame(rows)
    if paired_arm in groups and control in groups:
        diff = welch_interval(groups[paired_arm]["slope"], groups[control]["slope"])
        control_grows = slope_verdict(t_interval(groups[control]["slope"])) == "grows with compute"
        needs = diff.low > 0 and not control_grows
        word = ("needs the pairing" if needs else
                "grows without the pairing too" if control_grows else "not shown to need the pairing")
        out = pd.concat([out, pd.DataFrame([dict(arm=f"{paired_arm} − {control} (slope)", seeds=diff.n, slope=str(diff),
                                                 slope_verdict=word, slope_mean=diff.mean, slope_low=diff.low,
                                                 slope_high=diff.high)])], ignore_index=True)
    return out


def compute_share(step: int, batch_size: int, seq_len: int) -> float:
    """A checkpoint's pretraining in touch steps as a share of the paper's."""
    return step * batch_size * seq_len / PAPER_TOUCH_STEPS


def up_to(table: pd.DataFrame, max_step: int, min_step: int = SLOPE_MIN_STEP) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The rule read over the checkpoints ≤ ``max_step`` only: (per-run slopes and levels, verdicts).

    An earlier range reported beside the full one (docs/scaling.md: the props arm's
    100–1 600 reading next to its 100–3 200 one); levels are then those at ``max_step``.
    """
    part = table[table["pretrain_step"] <= max_step]
    if part.empty or int(part["pretrain_step"].max()) != max_step:
        raise ValueError(f"up_to: no checkpoint at step {max_step} (steps: {sorted(set(table['pretrain_step']))})")
    per_run = slopes(part, min_step)
    return per_run, verdicts(per_run)


def verdict_markdown(verdict_table: pd.DataFrame, min_step: int, max_step: int) -> str:
    """The verdict table as Markdown, with the range it was read over."""
    shown = verdict_table.drop(columns=["slope_mean", "slope_low", "slope_high"]).fillna("")
    header = ("# Scaling: verdicts (docs/scaling.md)\n\nSlopes in points of accuracy per doubling of pretraining "
              f"(steps {min_step}–{max_step}); levels at step {max_step}; "
              "mean [95 % t interval] (n = seeds).\n\n")
    return header + markdown_table(shown) + "\n"


def write(out_dir: str | os.PathLike[str], results: pd.DataFrame, table: pd.DataFrame, per_run: pd.DataFrame,
          verdict_table: pd.DataFrame, min_step: int = SLOPE_MIN_STEP) -> dict[str, Path]:
    """Writes the study's tables under ``out_dir/tables/`` (CSV and a Markdown verdict table)."""
    from cmtouch.files import atomic_write_text

    tables = Path(out_dir) / "tables"
    tables.mkdir(parents=True, exist_ok=True)
    paths = {"results": tables / "scaling_results.csv", "runs": tables / "scaling_runs.csv",
             "slopes": tables / "scaling_slopes.csv", "verdicts": tables / "scaling_verdicts.md"}
    atomic_write_text(paths["results"], results.to_csv(index=False, float_format="%.6g"))
    atomic_write_text(paths["runs"], table.to_csv(index=False, float_format="%.4f"))
    atomic_write_text(paths["slopes"], per_run.to_csv(index=False, float_format=SLOPES_FORMAT))
    atomic_write_text(paths["verdicts"], verdict_markdown(verdict_table, min_step, int(table["pretrain_step"].max())))
    return paths


def write_earlier(out_dir: str | os.PathLike[str], earlier: Mapping[int, tuple[pd.DataFrame, pd.DataFrame]],
                  min_step: int = SLOPE_MIN_STEP) -> dict[str, Path]:
    """Writes each :func:`up_to` reading (max step → per-run slopes, verdicts) beside :func:`write`'s tables,
    as ``scaling_{slopes,verdicts}_to<step>.{csv,md}`` (paths keyed ``slopes_to<step>``, ``verdicts_to<step>``)."""
    from cmtouch.files import atomic_write_text

    tables = Path(out_dir) / "tables"
    tables.mkdir(parents=True, exist_ok=True)
    paths = {}
    for max_step, (part_runs, part_verdicts) in earlier.items():
        paths[f"slopes_to{max_step}"] = tables / f"scaling_slopes_to{max_step}.csv"
        paths[f"verdicts_to{max_step}"] = tables / f"scaling_verdicts_to{max_step}.md"
        atomic_write_text(paths[f"slopes_to{max_step}"], part_runs.to_csv(index=False, float_format=SLOPES_FORMAT))
        atomic_write_text(paths[f"verdicts_to{max_step}"], verdict_markdown(part_verdicts, min_step, max_step))
    return paths


def markdown_table(frame: pd.DataFrame) -> str:
    """A plain GitHub Markdown table of ``frame`` (cells as text; ``|`` escaped)."""
    cell = lambda v: str(v).replace("|", "\\|")  # noqa: E731
    lines = ["| " + " | ".join(cell(c) for c in frame.columns) + " |", "|" + " --- |" * len(frame.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join(lines)


_COLORS = {"gen": "C0", "cmc": "C1", "gen-shuffled": "C2", RAW: "0.3"}


def _x(steps: np.ndarray, first: float) -> np.ndarray:
    """Step 0 sits at half the first positive step on the log axis (its tick says 0)."""
    return np.where(steps == 0, first / 2, steps)


def arm_label(arm: str) -> str:
    """The paper's name of an arm (``CM-GEN shuffled pairs`` for the control)."""
    from cmtouch.objectives.registry import PAPER_NAMES

    base = arm.removesuffix("-shuffled")
    return PAPER_NAMES.get(base, base) + (" shuffled pairs" if arm.endswith("-shuffled") else "")


def _step_axes(ax: Any, ticks: Sequence[int], first: float, batch_size: int, seq_len: int, vision_steps: int) -> None:
    """Log step axis with step 0 marked; the top axis gives touch steps, frames seen and the share of the paper's."""
    t = np.asarray(sorted(set(int(s) for s in ticks)))
    ax.set_xscale("log")
    ax.set_xticks(_x(t, first), [str(v) for v in t], fontsize=6)
    ax.minorticks_off()
    top = ax.secondary_xaxis("top")
    top.set_xticks(_x(t, first), ["" if v == 0 else f"{v * batch_size * seq_len:.2g}\n{v * batch_size * vision_steps:.2g}\n"
                                  f"1/{1 / compute_share(int(v), batch_size, seq_len):.0f}" for v in t], fontsize=5)
    top.minorticks_off()
    top.set_xlabel("touch steps · frames · share of the paper's touch steps", fontsize=6)


def plot_accuracy(results: pd.DataFrame, *, batch_size: int, seq_len: int, vision_steps: int,
                  stem: str | os.PathLike[str], task: str = "props") -> list[Path]:
    """Accuracy against pretraining steps per arm (seeds thin, mean and 95 % t band bold), raw dashed; per shot.

    ``task`` names the task on the y axis (e.g. "props", "YCB identity", "YCB pose").
    """
    import matplotlib.pyplot as plt

    from cmtouch.files import save_figure

    shots = sorted(int(k) for k in results["shot"].unique())
    panels: list[tuple[str, list[int]]] = [("mean over shots", shots)] + [(f"{k}-shot", [k]) for k in shots]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.3 * len(panels), 3.4), squeeze=False)
    for ax, (title, use) in zip(axes[0], panels):
        r = results[results["shot"].isin(use) & np.isfinite(results["accuracy"])]
        raw = 100 * r[r["arm"] == RAW]["accuracy"].mean()
        per_run = (r[r["arm"] != RAW].groupby(["arm", "pretrain_seed", "pretrain_step"], as_index=False)["accuracy"]
                   .mean())
        first = float(per_run.loc[per_run["pretrain_step"] > 0, "pretrain_step"].min())
        for arm, g in per_run.groupby("arm"):
            color = _COLORS.get(str(arm), None)
            for _, run in g.groupby("pretrain_seed"):
                ax.plot(_x(run["pretrain_step"].to_numpy(), first), 100 * run["accuracy"], color=color, lw=0.5, alpha=0.4)
            steps = np.array(sorted(g["pretrain_step"].unique()))
            cis = [t_interval(100 * g[g["pretrain_step"] == s]["accuracy"].to_numpy()) for s in steps]
            mean = np.array([c.mean for c in cis])
            low = np.array([c.low if np.isfinite(c.low) else c.mean for c in cis])
            high = np.array([c.high if np.isfinite(c.high) else c.mean for c in cis])
            label = f"{arm_label(str(arm))} ({g['pretrain_seed'].nunique()} seeds)"
            ax.plot(_x(steps, first), mean, color=color, lw=1.6, marker="o", ms=2.5, label=label)
            ax.fill_between(_x(steps, first), low, high, color=color, alpha=0.15, lw=0)
        ax.axhline(raw, color=_COLORS[RAW], ls="--", lw=1, label="raw mean+max")
        _step_axes(ax, sorted(per_run["pretrain_step"].unique()), first, batch_size, seq_len, vision_steps)
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("pretraining steps (8 × 50 windows)" if batch_size == 8 and seq_len == 50 else "pretraining steps",
                      fontsize=7)
        ax.set_ylabel(f"{task} {int(r['n_classes'].max())}-way accuracy (%)", fontsize=7)
        ax.tick_params(labelsize=6)
    axes[0][0].legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    return save_figure(fig, stem)


def plot_slopes(table: pd.DataFrame, per_run: pd.DataFrame, verdict_table: pd.DataFrame,
                stem: str | os.PathLike[str], min_step: int = SLOPE_MIN_STEP) -> list[Path]:
    """Δ₀ against log₂ steps per run with its least-squares line (one panel per arm), and the slopes' intervals."""
    import matplotlib.pyplot as plt

    from cmtouch.files import save_figure

    arms = list(dict.fromkeys(per_run["arm"]))
    fig, axes = plt.subplots(1, len(arms) + 1, figsize=(3.0 * (len(arms) + 1), 2.8), squeeze=False)
    for ax, arm in zip(axes[0], arms):
        color = _COLORS.get(arm, None)
        for seed, g in table[table["arm"] == arm].groupby("pretrain_seed"):
            fit = g[g["pretrain_step"] >= max(1, min_step)]
            x = np.log2(fit["pretrain_step"].to_numpy(dtype=float))
            b = ols_slope(fit["pretrain_step"], fit["delta0"])
            a = float(np.mean(fit["delta0"]) - b * np.mean(x))
            ax.plot(x, fit["delta0"], "o", color=color, ms=3, alpha=0.7)
            ax.plot(x, a + b * x, color=color, lw=0.8, alpha=0.8, label=f"seed {seed}: {b:+.2f}/doubling")
        ax.axhline(0, color="0.5", lw=0.6)
        ax.set_title(f"{arm_label(arm)}: Δ₀ (vs its step 0)", fontsize=8)
        ax.set_xlabel("log₂ pretraining steps", fontsize=7)
        ax.set_ylabel("points", fontsize=7)
        ax.legend(fontsize=5)
        ax.tick_params(labelsize=6)
    ax = axes[0][-1]
    shown = verdict_table[np.isfinite(verdict_table["slope_low"])].reset_index(drop=True)
    for i, row in shown.iterrows():
        y = len(shown) - 1 - i
        ax.errorbar([row["slope_mean"]], [y], xerr=[[row["slope_mean"] - row["slope_low"]],
                    [row["slope_high"] - row["slope_mean"]]], fmt="o", color="k", ms=3, capsize=2)
    ax.set_yticks(range(len(shown))[::-1], [str(a) for a in shown["arm"]], fontsize=6)
    ax.axvline(0, color="0.5", lw=0.6)
    ax.axvspan(-FLAT_MARGIN, FLAT_MARGIN, color="0.9", lw=0)
    ax.set_xlabel("slope of Δ₀, points per doubling (95 % t)", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.set_title("slopes (grey: ±0.5 'flat')", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, stem)


def release(results: pd.DataFrame, runs: Sequence[ScalingRun], root: str | Path, out_dir: str | os.PathLike[str], *,
            objectives: Sequence[str] = ("gen", "cmc"), pooling: str = "mean") -> dict[str, Path]:
    """Exports each objective's final touch encoder of its first seed (fixed before the run) with a model card.

    Writes ``out_dir/pretrained/<objective>.pt`` (``cmtouch.pretrained``
    format) and ``<objective>.md``: data, steps, seed, input statistics, the
    few-shot accuracy of that checkpoint per shot with a t interval over the
    few-shot seeds, the arm's spread over pretraining seeds, and the limits.
    """
    from cmtouch.data.dataset import resolve_dataset
    from cmtouch.files import atomic_write_text
    from cmtouch.pretrained import export_touch_encoder, read_released
    from cmtouch.train import checkpoint_path

    out: dict[str, Path] = {}
    for objective in objectives:
        mine = [r for r in runs if r.objective == objective and not r.shuffled and r.dataset == "props"]
        if not mine:
            continue
        run = mine[0]
        data = resolve_dataset(Path(root) / "data" / run.dataset).identity()
        record_data: dict[str, Any] = {k: data[k] for k in ("dataset", "digest", "test_per_class") if k in data}
        path = export_touch_encoder(checkpoint_path(run.directory(root), run.steps),
                                    Path(out_dir) / "pretrained" / f"{objective}.pt", data=record_data)
        card = model_card(run, read_released(path), results, pooling=pooling, arm_runs=len(mine))
        atomic_write_text(path.with_suffix(".md"), card)
        out[objective] = path
    return out


def model_card(run: ScalingRun, record: dict[str, Any], results: pd.DataFrame, *, pooling: str, arm_runs: int) -> str:
    """The Markdown model card of a released encoder (numbers from ``results``, the study's own scoring)."""
    cfg = record["config"]
    r = results[np.isfinite(results["accuracy"])]
    mine = r[r["method"] == method_name(run, run.steps)]
    raw = r[r["arm"] == RAW]
    step0 = r[r["method"] == method_name(run, 0)]
    n_classes, n_test = int(mine["n_classes"].max()), int(mine["n_test"].max())
    held_out = record["data"].get("test_per_class", "?")
    share = compute_share(int(cfg["steps"]), int(cfg["batch_size"]), int(cfg["seq_len"]))
    lines = [f"# {arm_label(run.objective)} touch encoder (props, {run.steps} steps, seed {run.seed})", "",
             "Load it: `from cmtouch import load_pretrained; encoder = load_pretrained(\"" + run.objective + "\")` — "
             "raw touch `[B, T, 63]` (`cmtouch.data.schema.touch_input`) → latents `[B, T, 128]`, input "
             f"standardisation inside; episode feature = the {pooling} over steps.", "",
             "## How it was made", "",
             f"- Objective: {arm_label(run.objective)} (paper §3.2), the paper's init and learning rate.",
             f"- Data: `{record['data'].get('dataset', run.dataset)}` training episodes of the scaling preset "
             f"(all {n_classes} props; {held_out} episodes per class held out and never read); "
             f"manifest digest `{str(record['data'].get('digest', '?'))[:16]}`.",
             f"- Pretraining: {cfg['steps']} steps of {cfg['batch_size']} windows × {cfg['seq_len']} steps, "
             f"{cfg['vision_steps']} vision frames a window, precision {cfg['precision']}, seed {cfg['seed']} "
             f"(1/{1 / share:.0f} of the paper's touch steps). The released seed is the first of the study's seeds, fixed before any scoring.",
             f"- Input statistics: per-channel mean / std of those training episodes (63 channels; std range "
             f"{float(record['normalizer']['std'].min()):.3g}–{float(record['normalizer']['std'].max()):.3g}).", "",
             f"## Measured (scaling preset, props within, {n_classes}-way, {n_test} test episodes)", "",
             f"Mean accuracy (%) over {mine['seed'].nunique()} few-shot seeds (subsets and classifier inits) with a 95 % t interval over them; "
             "the same subsets score raw features and this run's own untrained init (step 0).", "",
             "| shots | this encoder | its step 0 | raw mean+max |", "| --- | --- | --- | --- |"]
    for shot in sorted(int(k) for k in mine["shot"].unique()):
        cells = [t_interval(100 * f[f["shot"] == shot]["accuracy"].to_numpy()).level() for f in (mine, step0, raw)]
        lines.append(f"| {shot} | " + " | ".join(cells) + " |")
    lines += ["", f"The arm's {arm_runs} pretraining seeds, and the slope of its gain over pretraining, are "
              "in `figures/scaling/tables/scaling_verdicts.md`.", "",
              "## Limits", "",
              f"- 1/{1 / share:.0f} of the paper's pretraining touch steps, on simulated touch (MuJoCo Shadow Hand, this project's "
              "props and exploration policy): not the paper's encoder, and not validated on other hands or sensors.",
              f"- Few-shot numbers rest on one test split ({held_out} episodes per prop) and one classifier recipe "
              "(MLP, ≤ 300 steps); they are this study's measurements, not the paper's.",
              "- Only the touch encoder is released (the vision encoder and heads are not)."]
    return "\n".join(lines) + "\n"
