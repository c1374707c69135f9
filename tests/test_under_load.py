"""The under-load benchmark (benchmarks/under_load.py): its fair-share arithmetic, its choice rule, a worker's output."""

from __future__ import annotations

import pytest
from benchmark_module import load_benchmark

U = load_benchmark("under_load")


def test_fair_slowdown_is_the_lost_cpu_share():
    # One thread beside two spinners on 2 cores: 3 runnable, 2/3 of a core each.
    assert U.fair_slowdown(1, 2, 2) == pytest.approx(1.5)
    # Two threads alone own 2 cores; beside two spinners they get 2 of 4 shares, one core.
    assert U.fair_slowdown(2, 2, 2) == pytest.approx(2.0)
    assert U.fair_slowdown(1, 0, 2) == pytest.approx(1.0)
    assert U.fair_slowdown(1, 1, 2) == pytest.approx(1.0)  # a core each


def _row(setting: str, alone: float, loaded: float) -> object:
    return U.Row("pretrain", setting, 1, False, alone, loaded, 1.5)


def test_choice_skips_settings_over_the_limit_and_minimises_the_worse_regret():
    rows = [_row("fast alone, collapses", 1.0, 20.0), _row("steady", 1.5, 3.0), _row("slow", 3.0, 4.5)]
    chosen = [r.setting for r in U.choose(rows) if r.chosen]
    assert chosen == ["steady"]
    # When every setting fails the limit the rule still names one (the least regret), and says it fails.
    failing = [_row("a", 1.0, 10.0), _row("b", 2.0, 8.0)]
    picked = [r for r in U.choose(failing) if r.chosen]
    assert [r.setting for r in picked] == ["a"] and picked[0].slowdown > U.LIMIT  # regrets 1.25 vs 2.0


def test_page_and_csv_mark_the_choice(tmp_path):
    rows = U.choose([_row("steady", 1.5, 3.0), _row("slow", 3.0, 4.5)])
    md = tmp_path / "under_load.md"
    U.write(rows, {"CPU": "test"}, md, md.with_suffix(".csv"))
    text = md.read_text()
    assert "| pretrain: One CM-GEN optimizer step at the small preset's shape | **steady** |" in text
    assert "2.00×" in text and "| yes |" in text
    assert md.with_suffix(".csv").read_text().splitlines()[1].startswith("pretrain,steady,1,False,1.5000,3.0000,2.000")


@pytest.mark.slow  # a fresh process imports torch and runs the extraction work twice
def test_worker_process_reports_positive_seconds():
    seconds = U.measure_once("extraction", U.Setting(1, True), busy=0, reps=2, quick=True)
    assert len(seconds) == 2 and all(s > 0 for s in seconds)
