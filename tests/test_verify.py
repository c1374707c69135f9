"""``make verify``'s comparison (cmtouch/report/verify.py), on copies of the committed smoke record."""

from __future__ import annotations

import csv
import math
import shutil
from pathlib import Path

import pytest

from cmtouch.report import verify

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "figures" / "smoke"
COMPARED = ("collect_contact_stats_*.csv", "tables/*_cells.csv", "tables/findings.csv")


@pytest.fixture()
def rerun(tmp_path: Path) -> Path:
    """A copy of the compared files of figures/smoke (what a bit-identical rerun would write)."""
    out = tmp_path / "rerun"
    for pattern in COMPARED:
        for p in SMOKE.glob(pattern):
            dest = out / p.relative_to(SMOKE)
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(p, dest)
    return out


def _read_rows(path: Path) -> tuple[list[dict[str, str]], list[str]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return list(reader), list(reader.fieldnames or [])


def _write_rows(path: Path, rows: list[dict[str, str]], fields: list[str]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def _row(path: Path, where: dict[str, str], rows: list[dict[str, str]] | None = None) -> dict[str, str]:
    """The first row of ``path`` (or of ``rows`` read from it) matching ``where``."""
    for row in rows if rows is not None else _read_rows(path)[0]:
        if all(row[k] == v for k, v in where.items()):
            return row
    raise AssertionError(f"no row {where} in {path}")


def _edit(path: Path, where: dict[str, str], column: str, value) -> dict[str, str]:
    """Sets ``column`` of the first row matching ``where``; returns the row as it was."""
    rows, fields = _read_rows(path)
    assert fields
    row = _row(path, where, rows)
    old = dict(row)
    row[column] = str(value)
    _write_rows(path, rows, fields)
    return old


def _set_n_test(path: Path, n_test: int) -> None:
    """Sets (or adds) every row's ``n_test``: 0 = unknown, the rule of tables written before it was recorded."""
    rows, fields = _read_rows(path)
    if "n_test" not in fields:
        fields.append("n_test")
    for row in rows:
        row["n_test"] = str(n_test)
    _write_rows(path, rows, fields)


def _by_name(results) -> dict[str, verify.TableResult]:
    return {r.name: r for r in results}


def test_a_directory_matches_itself(rerun: Path, capsys) -> None:
    results = verify.compare_dirs(SMOKE, SMOKE)
    assert results and all(r.ok for r in results)
    names = {r.name for r in results}
    assert {"collect_contact_stats_props.csv", "tables/fewshot_main_cells.csv", "tables/findings.csv"} <= names
    cells = _by_name(results)["tables/fewshot_main_cells.csv"]
    assert cells.matched == sum(1 for _ in open(SMOKE / "tables" / "fewshot_main_cells.csv")) - 1
    # The CLI, on a copy: exit 0, every table named.
    assert verify.main(["--preset", "smoke", "--compare-only", str(rerun), "--reference-artifacts", str(rerun)]) == 0
    out = capsys.readouterr().out
    assert "MISMATCH" not in out and "MATCH         tables/findings.csv: 8/8" in out


def test_a_cell_moved_beyond_its_ci_is_named(rerun: Path, capsys, tmp_path: Path) -> None:
    reference = tmp_path / "reference"
    shutil.copytree(rerun, reference)
    cells = rerun / "tables" / "fewshot_main_cells.csv"
    for d in (reference, rerun):   # large test sets: the seeds' spread decides
        _set_n_test(d / "tables" / "fewshot_main_cells.csv", 10_000)
    row = {"block": "Props", "method": "CM-CPC", "column": "1"}
    cell = _row(cells, row)
    mean, std, n = float(cell["mean"]), float(cell["std"]), int(cell["n_seeds"])
    assert n >= 2 and std > 0, cell   # a spread over seeds, so the seeds decide the tolerance
    tol = max(2 * math.sqrt(2 * std ** 2 / n), verify.CELL_FLOOR)   # the same spread in both runs
    _edit(cells, row, "mean", mean + 0.9 * tol)                       # within
    assert _by_name(verify.compare_dirs(reference, rerun))["tables/fewshot_main_cells.csv"].ok
    _edit(cells, row, "mean", mean + 1.5 * tol)                       # beyond
    r = _by_name(verify.compare_dirs(reference, rerun))["tables/fewshot_main_cells.csv"]
    assert not r.ok and len(r.mismatches) == 1
    assert "Props / CM-CPC / column 1" in r.mismatches[0] and f"{mean + 1.5 * tol:.4g}" in r.mismatches[0]
    assert verify.main(["--preset", "smoke", "--reference", str(reference), "--compare-only", str(rerun),
                        "--reference-artifacts", str(rerun)]) == 1
    out = capsys.readouterr().out
    assert "MISMATCH      tables/fewshot_main_cells.csv" in out and "Props / CM-CPC / column 1" in out
    assert "mismatched: tables/fewshot_main_cells.csv" in out


def test_one_seed_cells_use_the_floor(rerun: Path, tmp_path: Path) -> None:
    reference = tmp_path / "reference"
    shutil.copytree(rerun, reference)
    cells = rerun / "tables" / "supplement_table1_cells.csv"
    row = {"block": "Props: set1 → set2", "method": "CM-CPC", "column": "1"}
    for d in (reference, rerun):   # test set size unknown (tables written before n_test): std and the floor decide
        _set_n_test(d / "tables" / "supplement_table1_cells.csv", 0)
        _edit(d / "tables" / "supplement_table1_cells.csv", row, "std", 0.0)  # seeds that agree: no spread
        _edit(d / "tables" / "supplement_table1_cells.csv", row, "mean", 100.0)
    _edit(cells, row, "mean", 100.0 - verify.CELL_FLOOR)
    assert _by_name(verify.compare_dirs(reference, rerun))["tables/supplement_table1_cells.csv"].ok
    _edit(cells, row, "mean", 100.0 - verify.CELL_FLOOR - 0.5)
    assert not _by_name(verify.compare_dirs(reference, rerun))["tables/supplement_table1_cells.csv"].ok
    assert _by_name(verify.compare_dirs(reference, rerun, floor=6.0))["tables/supplement_table1_cells.csv"].ok


def test_small_test_sets_allow_their_own_granularity(rerun: Path, tmp_path: Path) -> None:
    """Two seeds that agree by chance (std 0) on 8 test episodes: one episode (12.5 points) is noise there,
    not on 480 episodes."""
    reference = tmp_path / "reference"
    shutil.copytree(rerun, reference)
    name = "tables/fewshot_main_cells.csv"
    row = {"block": "Props", "method": "CM-CPC", "column": "1"}
    for d in (reference, rerun):
        _edit(d / name, row, "std", 0.0)
        _edit(d / name, row, "mean", 25.0)
    _edit(rerun / name, row, "mean", 37.5)
    for n_test, ok in ((8, True), (480, False), (0, False)):
        for d in (reference, rerun):
            _set_n_test(d / name, n_test)
        assert _by_name(verify.compare_dirs(reference, rerun))[name].ok is ok, n_test
    # the spread itself: binomial on a smoothed rate, 0 when unknown
    assert verify._test_set_spread(25.0, 8) == pytest.approx(100 * (2.5 / 9 * 6.5 / 9 / 8) ** 0.5)
    assert verify._test_set_spread(100.0, 8) > 0 and verify._test_set_spread(50.0, 0) == 0


def test_seed_counts_empty_cells_and_missing_rows(rerun: Path) -> None:
    cells = rerun / "tables" / "pose_mean_cells.csv"
    _edit(cells, {"method": "CM-CPC", "column": "1"}, "n_seeds", 3)
    _edit(cells, {"method": "CM-CPC", "column": "2"}, "mean", 50.0)     # n/a in the reference
    r = _by_name(verify.compare_dirs(SMOKE, rerun))["tables/pose_mean_cells.csv"]
    assert len(r.mismatches) == 2
    assert any("2 seeds → 3 seeds" in m for m in r.mismatches)
    assert any("column 2: empty → 50" in m for m in r.mismatches)
    (rerun / "tables" / "supplement_table3_cells.csv").unlink()
    r = _by_name(verify.compare_dirs(SMOKE, rerun))["tables/supplement_table3_cells.csv"]
    assert r.mismatches == ["in the reference, missing from the rerun"]


def test_a_flipped_verdict_is_a_mismatch(rerun: Path, capsys) -> None:
    findings = rerun / "tables" / "findings.csv"
    was = next(r for r in csv.DictReader(open(findings)) if r["claim"] == "C1")["verdict"]
    flipped = "confirmed" if was == "refuted" else "refuted"
    _edit(findings, {"claim": "C1"}, "verdict", flipped)
    claims = sum(1 for _ in csv.DictReader(open(findings)))
    r = _by_name(verify.compare_dirs(SMOKE, rerun))["tables/findings.csv"]
    assert r.mismatches == [f"C1: {was} → {flipped}"] and r.matched == claims - 1
    assert verify.main(["--preset", "smoke", "--compare-only", str(rerun), "--reference-artifacts", str(rerun)]) == 1
    assert f"C1: {was} → {flipped}" in capsys.readouterr().out


def test_contact_stats_tolerances(rerun: Path) -> None:
    stats = rerun / "collect_contact_stats_props.csv"
    scripted, mpo = _row(stats, {"policy": "scripted"}), _row(stats, {"policy": "mpo"})
    _edit(stats, {"policy": "scripted"}, "frac_ge1", float(scripted["frac_ge1"]) + verify.CONTACT_ABS_TOL * 0.9)
    _edit(stats, {"policy": "scripted"}, "mean_fingertips",
          float(scripted["mean_fingertips"]) + verify.FINGERTIPS_ABS_TOL * 0.9)
    assert _by_name(verify.compare_dirs(SMOKE, rerun))["collect_contact_stats_props.csv"].ok
    _edit(stats, {"policy": "mpo"}, "coverage", float(mpo["coverage"]) + verify.CONTACT_ABS_TOL * 1.2)
    _edit(stats, {"policy": "random"}, "episodes", 3)
    r = _by_name(verify.compare_dirs(SMOKE, rerun))["collect_contact_stats_props.csv"]
    assert sorted(m.split(":")[0] for m in r.mismatches) == ["mpo.coverage", "random.episodes"]


def _informativeness(path: Path, rows: list[tuple[int, int, float]], n_test: int = 8) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["shots", "seed", "accuracy", "n_train", "n_test", "n_classes", "chance", "classifier"])
        for shots, seed, acc in rows:
            w.writerow([shots, seed, acc, 8 * shots, n_test, 8, 0.125, "encoder"])


def test_informativeness_within_seed_spread_or_binomial(tmp_path: Path) -> None:
    ref, new = tmp_path / "ref.csv", tmp_path / "new.csv"
    # Three seeds: se = std/√3; 0.80, 0.85, 0.90 → se 0.029; two such runs: tolerance 2·√2·0.029 = 0.082.
    _informativeness(ref, [(5, s, a) for s, a in enumerate((0.80, 0.85, 0.90))])
    _informativeness(new, [(5, s, a + 0.07) for s, a in enumerate((0.80, 0.85, 0.90))])
    assert verify.compare_informativeness(ref, new).ok
    _informativeness(new, [(5, s, a + 0.10) for s, a in enumerate((0.80, 0.85, 0.90))])
    assert not verify.compare_informativeness(ref, new).ok
    # One seed: the binomial se of 1 000 test episodes at p = 0.9 is 0.0095 → tolerance max(0.027, floor 0.05).
    _informativeness(ref, [(1, 0, 0.90)], n_test=1000)
    _informativeness(new, [(1, 0, 0.86)], n_test=1000)
    assert verify.compare_informativeness(ref, new).ok
    _informativeness(new, [(1, 0, 0.84)], n_test=1000)
    r = verify.compare_informativeness(ref, new)
    assert not r.ok and "1 shots" in r.mismatches[0]
    _informativeness(new, [(1, 0, 0.90)], n_test=999)
    assert "split sizes" in verify.compare_informativeness(ref, new).mismatches[0]


def test_informativeness_found_in_artifacts(tmp_path: Path, rerun: Path) -> None:
    ref_art, new_art = tmp_path / "ref_art", tmp_path / "new_art"
    reference = tmp_path / "reference"   # the compared tables without figures' own informativeness CSVs
    shutil.copytree(rerun, reference)
    _informativeness(ref_art / "data" / "props" / "informativeness.csv", [(1, 0, 0.625), (2, 0, 0.625)])
    _informativeness(new_art / "data" / "props" / "informativeness.csv", [(1, 0, 0.625), (2, 0, 0.625)])
    results = _by_name(verify.compare_dirs(reference, rerun, ref_art, new_art))
    assert results["informativeness (props)"].ok and results["informativeness (props)"].matched == 2
    assert results["informativeness (ycb)"].skipped  # Not in the reference: reported, not failed.
    (new_art / "data" / "props" / "informativeness.csv").unlink()
    assert not _by_name(verify.compare_dirs(reference, rerun, ref_art, new_art))["informativeness (props)"].ok
    text = verify.format_report(verify.compare_dirs(reference, rerun, ref_art, new_art))
    assert "NOT COMPARED  informativeness (ycb)" in text and "MISMATCH      informativeness (props)" in text


def test_usage_errors(tmp_path: Path) -> None:
    assert verify.main(["--preset", "smoke", "--compare-only", str(tmp_path / "nope")]) == 2
    assert verify.main(["--preset", "smoke", "--reference", str(tmp_path / "nope"), "--compare-only", str(tmp_path)]) == 2


def test_compare_only_takes_a_rerun_a_checkout_or_a_figures_directory(rerun: Path, tmp_path: Path) -> None:
    """COMPARE_ONLY=DIR: verify's own rerun (DIR/figures), a clone that ran the preset
    (DIR/figures/<preset>, DIR/artifacts/<preset>), or the figures directory itself."""
    for p in SMOKE.glob("collect_informativeness_*.csv"):   # a whole rerun writes them too
        shutil.copy(p, rerun / p.name)
    own, clone = tmp_path / "own", tmp_path / "clone"
    shutil.copytree(rerun, own / "figures")
    shutil.copytree(rerun, clone / "figures" / "smoke")
    (clone / "artifacts" / "smoke").mkdir(parents=True)
    assert verify._layout(own, "smoke") == (own / "figures", None)
    assert verify._layout(clone, "smoke") == (clone / "figures" / "smoke", clone / "artifacts" / "smoke")
    assert verify._layout(rerun, "smoke") == (rerun, None)
    for d in (own, clone, rerun):
        assert verify.main(["--preset", "smoke", "--compare-only", str(d)]) == 0, d


def test_the_rerun_is_the_one_the_caller_gives(rerun: Path, tmp_path: Path, capsys) -> None:
    """``main`` reruns through the callable it is given (the pipeline's, from the command line)."""
    calls: list[tuple[str, Path]] = []

    for p in SMOKE.glob("collect_informativeness_*.csv"):  # a whole rerun writes them too
        shutil.copy(p, rerun / p.name)

    def copies(preset: str, work: Path) -> None:
        calls.append((preset, work))
        shutil.copytree(rerun, work / "figures")

    work = tmp_path / "work"
    args = ["--preset", "smoke", "--work", str(work), "--reference-artifacts", str(rerun)]
    assert verify.main(args, rerun=copies) == 0 and calls == [("smoke", work)]
    assert "MATCH         tables/findings.csv: 8/8" in capsys.readouterr().out

    def fails(preset: str, work: Path) -> str:
        return "stage 04_tables failed"

    assert verify.main(args, rerun=fails) == 1
    err = capsys.readouterr().err
    assert f"verify: the rerun failed: stage 04_tables failed; its notebooks are in {work / 'runs'}" in err
    assert verify.main(["--preset", "smoke"]) == 2  # nothing to rerun with: only --compare-only works
    assert "--compare-only" in capsys.readouterr().err


def test_the_comparison_does_not_import_the_pipeline() -> None:
    import subprocess
    import sys

    code = "import sys, cmtouch.report.verify; sys.exit('cmtouch.pipeline' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT).returncode == 0
