"""Does the budget matter? The scaling studies' verdicts, as the findings cite them.

Every claim verdict is tested at one pretraining budget (its share of the
paper's compute). The scaling presets (``docs/scaling.md``) ask whether the
gain of a learned encoder over its own untrained init grows per doubling of
pretraining. This module reads their committed outputs — per study,
``presets/<name>.yaml`` (the recipe: the pretraining stage's ``batch_size``
and ``seq_len``) and ``figures/<name>/tables/*slopes.csv`` (per run: the slope,
Δ₀ and Δraw at the last step) — and applies the study's own rule
(``scaling.verdicts``) again, so the findings say what the scaling run found
without copying a number. The 04_tables notebook lists these files in its
``reads`` parameter, and the pipeline keys the stage by their content.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import pandas as pd
import yaml

from cmtouch.evaluate import scaling
from cmtouch.paths import resolve
from cmtouch.report.claims import budget_text

#: The notebook whose stage in a scaling preset holds the pretraining recipe.
PRETRAIN_NOTEBOOK = "07_scaling_pretrain.ipynb"
#: The per-run slope tables' task when they have no ``task`` column (the props arm: props within identity).
DEFAULT_TASK = "identity"
COLUMNS = ["study", "task", "arm", "headline", "seeds", "steps", "budget", "slope", "slope_verdict",
           "delta0_last", "delta0_verdict", "delta_raw_last", "delta_raw_verdict"]


def recipe(preset_yaml: Path) -> tuple[int, int]:
    """(batch_size, seq_len) of a scaling preset's pretraining stage.

    Raises:
      ValueError: the file has no stage of :data:`PRETRAIN_NOTEBOOK` with both parameters (named in the message).
    """
    doc = yaml.safe_load(preset_yaml.read_text())
    stages = doc.get("stages") if isinstance(doc, dict) else None
    for stage in stages or []:
        if isinstance(stage, dict) and stage.get("notebook") == PRETRAIN_NOTEBOOK:
            params = stage.get("parameters") or {}
            try:
                return int(params["batch_size"]), int(params["seq_len"])
            except (KeyError, TypeError, ValueError) as err:
                raise ValueError(f"{preset_yaml}: stage {PRETRAIN_NOTEBOOK} needs integer batch_size and seq_len "
                                 f"({type(err).__name__}: {err})") from None
    raise ValueError(f"{preset_yaml}: no stage runs {PRETRAIN_NOTEBOOK} (no pretraining recipe to read)")


def _headline(arms: Sequence[str]) -> str | None:
    """The row a study's answer reads: the pooled arm, else its only arm that is no control or difference."""
    pooled = [a for a in arms if a.startswith("pooled")]
    plain = [a for a in arms if "shuffled" not in a and " − " not in a]
    return pooled[0] if pooled else plain[0] if len(plain) == 1 else None


def study_rows(name: str, preset_yaml: Path, slopes_csv: Path) -> list[dict]:
    """One study's verdict rows (one per task and arm), by its own rule, from its per-run slopes."""
    batch, seq = recipe(preset_yaml)
    try:
        per_run = pd.read_csv(slopes_csv)
    except (OSError, ValueError) as err:
        raise ValueError(f"{slopes_csv}: cannot read the per-run slopes ({err})") from None
    missing = {"arm", "pretrain_seed", "slope", "last_step", "delta0_last", "delta_raw_last"} - set(per_run.columns)
    if missing:
        raise ValueError(f"{slopes_csv}: missing columns {sorted(missing)}")
    if "shots" in per_run:  # the YCB arm also lists per-shot slopes (description); the rule reads "all"
        per_run = per_run[per_run["shots"].astype(str) == "all"]
    if "task" not in per_run:
        per_run = per_run.assign(task=DEFAULT_TASK)
    rows = []
    for task, runs in per_run.groupby("task", sort=False):
        last = int(runs["last_step"].max())
        steps = f"{scaling.SLOPE_MIN_STEP}–{last}"
        budget = budget_text(scaling.SLOPE_MIN_STEP * batch * seq, last * batch * seq)
        table = scaling.verdicts(runs.drop(columns=["task"]))
        head = _headline(list(table["arm"]))
        for r in table.fillna("").to_dict("records"):
            rows.append(dict(study=name, task=task, arm=r["arm"], headline=r["arm"] == head, seeds=int(r["seeds"]),
                             steps=steps, budget=budget, **{c: r.get(c, "") for c in COLUMNS[7:]}))
    return rows


def evidence(reads: Sequence[str | os.PathLike[str]]) -> pd.DataFrame:
    """The scaling studies among ``reads`` (repo-relative or absolute): ``presets/<name>.yaml`` pairs with the
    ``*slopes.csv`` files under ``figures/<name>/``; a study whose slopes file does not exist yet is left out
    (its preset has not been run and committed). Columns :data:`COLUMNS`."""
    paths = [resolve(p) for p in reads]
    rows: list[dict] = []
    for preset_yaml in (p for p in paths if p.suffix in (".yaml", ".yml")):
        name = preset_yaml.stem
        for csv in (p for p in paths if p.suffix == ".csv" and name in (p.parent.parent.name, p.parent.name)):
            if csv.is_file():
                rows += study_rows(name, preset_yaml, csv)
    return pd.DataFrame(rows, columns=COLUMNS)


def answer(table: pd.DataFrame) -> str:
    """One paragraph: where the scaling run says the budget matters (a headline slope that grows), where it
    does not (flat or shrinking) and where it cannot tell; and what the cross-modal control says."""
    if table.empty:
        return "No scaling study was read (run and commit `make reproduce PRESET=scaling`): this says nothing on budget."
    heads = table[table["headline"]]
    said = {word: [f"`{r.study}` {r.task} ({r.arm}: {r.slope} points a doubling over steps {r.steps}, {r.budget} "
                   "of the paper's compute)" for r in heads.itertuples() if r.slope_verdict == word]
            for word in ("grows with compute", "flat", "shrinks with compute", "inconclusive")}
    parts = []
    if said["grows with compute"]:
        parts.append("**The budget matters** for " + "; ".join(said["grows with compute"]))
    if said["flat"] or said["shrinks with compute"]:
        parts.append("it does not help " + "; ".join(said["flat"] + said["shrinks with compute"]))
    if said["inconclusive"]:
        parts.append("the run cannot tell for " + "; ".join(said["inconclusive"]))
    controls = [f"`{r.study}` {r.task}, {r.arm}: {r.slope_verdict} ({r.slope})"
                for r in table.itertuples() if " − " in r.arm]
    text = ". ".join(p[0].upper() + p[1:] for p in parts) + "."
    if controls:
        text += " The shuffled-pairs control: " + "; ".join(controls) + "."
    if said["grows with compute"]:
        text += (" Where the gain grows, a verdict above is a statement about its budget, not the method's "
                 "limit: more pretraining may change it.")
    return text


def markdown(table: pd.DataFrame) -> str:
    """The findings' section: the answer, then every study row."""
    lines = ["## Does the budget matter? (the scaling studies, docs/scaling.md)", "", answer(table), ""]
    if not table.empty:
        lines += ["| study | task | arm | seeds | steps | budget | slope, points a doubling [95% CI] | verdict | "
                  "Δ its random init at the last step | verdict | Δ raw at the last step | verdict |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in table.itertuples():
            arm = f"**{r.arm}**" if r.headline else r.arm
            lines.append(f"| {r.study} | {r.task} | {arm} | {r.seeds} | {r.steps} | {r.budget} | {r.slope} | "
                         f"{r.slope_verdict} | {r.delta0_last} | {r.delta0_verdict} | {r.delta_raw_last} | "
                         f"{r.delta_raw_verdict} |")
        lines += ["", "Bold: the row each study's answer reads (the pooled arm where there is one). Recomputed by the "
                  "study's rule from its committed per-run slopes (4 decimals), so a last digit can differ from "
                  "its own verdict table."]
    return "\n".join(lines) + "\n"
