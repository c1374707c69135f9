"""The findings' budget section: the scaling studies' own rule applied again to their committed per-run slopes."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd
import pytest

from cmtouch.paths import ROOT
from cmtouch.report import budget

PRESET = """stages:
  - notebook: 07_scaling_pretrain.ipynb
    parameters: {batch_size: 8, seq_len: 50}
"""


def _study(tmp_path: Path, name: str, slopes: dict[str, list[float]], task: str | None = None) -> list[Path]:
    """presets/<name>.yaml and figures/<name>/tables/slopes.csv with the given per-seed slopes per arm."""
    (tmp_path / "presets").mkdir(parents=True, exist_ok=True)
    preset = tmp_path / "presets" / f"{name}.yaml"
    preset.write_text(PRESET)
    rows = [dict(arm=arm, pretrain_seed=100 + i, slope=s, last_step=1600, delta0_last=4 * s, delta_raw_last=4 * s,
                 n_steps=5) for arm, values in slopes.items() for i, s in enumerate(values)]
    frame = pd.DataFrame(rows)
    if task:
        frame.insert(0, "task", task)
    csv = tmp_path / "figures" / name / "tables" / "slopes.csv"
    csv.parent.mkdir(parents=True)
    frame.to_csv(csv, index=False)
    return [preset, csv]


def test_a_growing_slope_says_the_budget_matters_and_a_flat_one_that_it_does_not(tmp_path):
    reads = (_study(tmp_path, "grows", {"gen": [0.9, 1.0, 1.1], "cmc": [0.8, 1.2, 1.0]})
             + _study(tmp_path, "flat", {"gen": [0.05, -0.05, 0.0, 0.02]}, task="pose"))
    table = budget.evidence(reads)
    heads = table[table["headline"]].set_index("study")
    assert heads.loc["grows", "arm"] == "pooled (gen + cmc)" and heads.loc["grows", "slope_verdict"] == "grows with compute"
    assert heads.loc["flat", "slope_verdict"] == "flat" and heads.loc["flat", "task"] == "pose"
    assert set(table["steps"]) == {"100–1600"} and set(table["budget"]) == {"1/24,000–1/1,500"}
    text = budget.answer(table)
    assert text.startswith("**The budget matters** for `grows` identity (pooled (gen + cmc): +1.00")
    assert "It does not help `flat` pose (gen:" in text and "cannot tell" not in text


def test_too_few_seeds_cannot_tell_and_the_control_is_reported(tmp_path):
    reads = _study(tmp_path, "s", {"gen": [0.2, 1.5], "gen-shuffled": [0.1, -0.2]})
    table = budget.evidence(reads)
    assert list(table["arm"]) == ["gen", "gen-shuffled", "gen − gen-shuffled (slope)"]
    text = budget.answer(table)
    assert text.startswith("The run cannot tell for `s` identity (gen:")
    assert "The shuffled-pairs control: `s` identity, gen − gen-shuffled (slope): not shown to need the pairing" in text


def test_an_unrun_study_is_left_out_and_a_bad_preset_is_named(tmp_path):
    preset, csv = _study(tmp_path, "s", {"gen": [1.0, 1.1]})
    csv.unlink()
    assert budget.evidence([preset, csv]).empty
    assert "No scaling study was read" in budget.answer(budget.evidence([]))
    preset.write_text("stages: [{notebook: 07_scaling_pretrain.ipynb, parameters: {seq_len: 50}}]\n")
    _study(tmp_path / "again", "s", {"gen": [1.0, 1.1]})
    with pytest.raises(ValueError, match=re.escape(str(preset)) + ".*batch_size"):
        budget.evidence([preset, tmp_path / "again" / "figures" / "s" / "tables" / "slopes.csv"])


def _committed_verdicts(md: Path) -> dict[tuple[str, str], str]:
    """(task, arm) → slope verdict of a study's own committed verdict table."""
    lines = [line for line in md.read_text().splitlines() if line.startswith("| ") and "---" not in line]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    out = {}
    for line in lines[1:]:
        row = dict(zip(header, (c.strip() for c in line.strip("|").split("|"))))
        out[(row.get("task", budget.DEFAULT_TASK), row["arm"])] = row["slope_verdict"]
    return out


@pytest.mark.parametrize("name, slopes, verdicts", [
    ("scaling", "scaling_slopes.csv", "scaling_verdicts.md"),
    ("scaling_ycb", "ycb_scaling_slopes.csv", "ycb_scaling_verdicts.md")])
def test_the_committed_studies_read_back_to_their_own_verdicts(name, slopes, verdicts):
    tables = ROOT / "figures" / name / "tables"
    table = budget.evidence([ROOT / "presets" / f"{name}.yaml", tables / slopes])
    assert {(r.task, r.arm): r.slope_verdict for r in table.itertuples()} == _committed_verdicts(tables / verdicts)
