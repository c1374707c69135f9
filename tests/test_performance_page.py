"""The performance page writer (benchmarks/performance.py) on tiny sizes: every stage row, finite positive rates."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
from benchmark_module import load_benchmark

from cmtouch.evaluate.fewshot import FIT_GROUP

P = load_benchmark("performance")

TINY = P.Sizes(reps=1, matmul_n=128, batch=2, seq_len=8, vision_steps=2, env_cases=("rigid prop",), env_episodes=1,
               env_steps=4, frame_steps=3, render_frames=2, fewshot_classes=4, fewshot_shots=(1, 5),
               fewshot_test_per_class=2, fewshot_dim=16, fewshot_steps=5, extract_episodes=4, extract_steps=6,
               extract_batches=(2, 4))

STAGES = ["pretraining CMC", "pretraining CM-GEN", "few-shot frozen MLP, 1 shot", "few-shot frozen MLP, 5 shots",
          f"few-shot frozen MLP, 1 shot, batched × {FIT_GROUP}", f"few-shot frozen MLP, 5 shots, batched × {FIT_GROUP}",
          "feature extraction, batch 2", "feature extraction, batch 4", "collection physics, rigid prop",
          "collection episode with frames, rigid prop", "render, rigid prop"]


@pytest.fixture(scope="module")
def page(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, list[dict[str, str]]]:
    tmp = tmp_path_factory.mktemp("perf")
    runs = tmp / "runs"
    (runs / ".stages").mkdir(parents=True)
    (runs / ".stages" / "00_environment.json").write_text(json.dumps({"seconds": 30.0}))
    (runs / ".stages" / "01_collection-props.json").write_text(json.dumps({"seconds": 90.0}))
    (runs / ".stages" / "01_collection-ycb.running").write_text("{}")  # a running stage has no record yet
    results = P.measure(TINY, runs, note="test machine", progress=lambda _s: None)
    md, csv_path = tmp / "performance.md", tmp / "performance.csv"
    P.write_page(results, md, csv_path)
    with csv_path.open() as f:
        return md.read_text(), list(csv.DictReader(f))


@pytest.mark.slow
def test_every_stage_has_a_row_with_finite_positive_rates(page: tuple[str, list[dict[str, str]]]) -> None:
    text, rows = page
    measured = [r for r in rows if r["unit"] != "s"]
    assert sorted({r["stage"] for r in measured}) == sorted(STAGES)
    assert sum(r["stage"].startswith("pretraining") for r in measured) == 4  # two limits each
    for r in measured:
        rate, limit, ratio = float(r["rate"]), float(r["limit"]), float(r["ratio"])
        assert all(math.isfinite(x) and x > 0 for x in (rate, limit, ratio)), r
        expected = limit / rate if r["unit"] == "ms/frame" else rate / limit
        assert ratio == pytest.approx(expected, rel=1e-3, abs=1e-4), r  # the CSV keeps 4 decimals
        assert ratio >= P.TARGET or r["note"], f"{r['stage']} is below {P.TARGET:.0%} without a note"
        assert f"| {r['stage']} |" in text
    matmul = [r for r in measured if "matmul" in r["limit_what"]]
    by_label: dict[str, set[str]] = {}
    for r in matmul:
        by_label.setdefault(r["limit_what"], set()).add(r["limit"])
    assert matmul and all(len(v) == 1 for v in by_label.values())  # one limit for every row that names it
    assert all("fp32 matmul" in r["limit_what"] for r in matmul if not r["stage"].startswith("pretraining"))


@pytest.mark.slow
def test_header_and_stage_times(page: tuple[str, list[dict[str, str]]]) -> None:
    text, rows = page
    for key in ("**date**", "**CPU**", "**ISA flags**", "**torch**", "**load before**", "**load after**",
                "**loaded**", "**machine**: test machine", "precision"):
        assert key in text, key
    assert "| 00_environment | 30 | 0.5 | 25% |" in text
    assert "| 01_collection-props | 90 | 1.5 | 75% |" in text
    assert "01_collection-ycb" not in text
    assert [(r["stage"], float(r["rate"])) for r in rows if r["unit"] == "s"] == [
        ("preset stage 00_environment", 30.0), ("preset stage 01_collection-props", 90.0)]


def test_stage_times_absent_says_so(tmp_path: Path) -> None:
    assert P.stage_times(tmp_path / "nothing") is None
    results = P.Results(rows=[], limits=[], header={}, stages=None, runs=tmp_path / "nothing", seconds=0.0)
    assert "No stage records under" in P.page_markdown(results)


def test_flop_count_includes_the_lstm() -> None:
    """FlopCounterMode leaves oneDNN's LSTM out; the page's mapping adds its matmuls (forward and backward)."""
    import torch

    from cmtouch.models.touch import TouchEncoder

    enc = TouchEncoder(63, (32, 16))
    x = torch.randn(3, 7, 63)
    mlp = 2 * 3 * 7 * (63 * 32 + 32 * 16)
    lstm = 2 * 3 * 7 * 4 * 16 * (16 + 16)
    with torch.no_grad():
        total, _ = P.count_flops(lambda: enc(x))
    assert total == mlp + lstm
    total_bwd, _ = P.count_flops(lambda: enc(x.requires_grad_(True)).sum().backward())
    assert total_bwd == 3 * (mlp + lstm)


def test_precision_needs_native_bf16() -> None:
    assert P.precision(["avx2", "avx512f"]) == "fp32"
    assert P.precision(["avx512f", "amx_bf16"]) == "bf16"
