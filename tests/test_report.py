"""Tests of cmtouch.report: tables, paper numbers, figures and the findings table."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from cmtouch.evaluate.experiments import RESULT_COLUMNS
from cmtouch.report import claims, paper_numbers, radar, tables

METHODS = ("cpc", "cpc_h", "gen", "cmc", "cmdc", "l3", "tcn", "scratch", "raw")
SHOTS = (1, 3, 5, 10, 25, 50, 100)
OBJECTS = paper_numbers.YCB_OBJECT_COLUMNS
TASKS = (
    ("within", "props:all", "props:all"), ("within", "ycb:all", "ycb:all"),
    ("unseen", "props:set1", "props:set2"), ("unseen", "props:set2", "props:set1"),
    ("unseen", "ycb:set1", "ycb:set2"), ("unseen", "ycb:set2", "ycb:set1"),
    ("cross", "props:all", "ycb:all"), ("cross", "ycb:all", "props:all"),
)


def make_results(effect: dict[str, dict[str, float]] | None = None, noise: float = 0.01, seeds: int = 3,
                 seed: int = 0, capped: int | None = None) -> pd.DataFrame:
    """Synthetic tidy results: accuracy = f(shot) + effect[experiment][method] + noise."""
    rng = np.random.default_rng(seed)
    effect = effect or {}
    rows = []

    def add(exp, src, tgt, obj, m, k, s):
        if capped is not None and k > capped:
            rows.append(dict(experiment=exp, source=src, target=tgt, object=obj, method=m, shot=k, seed=s,
                             accuracy=np.nan, n_classes=10, n_train=0, n_test=5, steps=0,
                             note=f"n/a: fewer than {k} train episodes per class (min {capped})"))
            return
        acc = 0.2 + 0.6 * np.log(k + 1) / np.log(101) + effect.get(exp, {}).get(m, 0.0) + rng.normal(0, noise)
        rows.append(dict(experiment=exp, source=src, target=tgt, object=obj, method=m, shot=k, seed=s,
                         accuracy=float(np.clip(acc, 0, 1)), n_classes=10, n_train=k * 10, n_test=5, steps=10, note=""))

    for exp, src, tgt in TASKS:
        for m in METHODS:
            for k in SHOTS:
                for s in range(seeds):
                    add(exp, src, tgt, "", m, k, s)
    for obj in OBJECTS:
        for m in METHODS:
            for k in SHOTS:
                for s in range(seeds):
                    add("pose", "ycb:all", "ycb:pose", obj, m, k, s)
    return pd.DataFrame(rows, columns=list(RESULT_COLUMNS))


# ----------------------------------------------------------------------------- paper numbers

def test_paper_numbers_are_complete_and_consistent():
    blocks = paper_numbers.SUPPLEMENT_BLOCKS
    assert [b.table for b in blocks] == ["Table 1"] * 2 + ["Table 2"] * 2 + ["Table 3"] * 2 + ["Table 4"]
    for b in blocks:
        assert tuple(b.values) == paper_numbers.PAPER_METHODS
        for name, vals in b.values.items():
            assert len(vals) == len(b.columns)
            if b.shot is None:  # printed mean agrees with the seven shots (rounding of unrounded values)
                assert abs(np.mean(vals[:7]) - vals[7]) <= 0.1 + 1e-9, (b.title, name)
    # Spot checks against the supplement (and SPEC §6's quoted means).
    t1 = blocks[0].values
    assert t1["CM-CPC"][0] == 30.0 and t1["L3-NET"][-1] == 64.7 and t1["scratch"][-1] == 66.0
    assert blocks[2].values["CM-GEN"][-1] == 52.6 and blocks[2].values["scratch"][-1] == 41.9
    assert blocks[5].values["CM-CPC"][0] == 9.3 and blocks[5].values["CM-GEN"][-1] == 36.8
    assert blocks[6].values["scratch"] == (38.7, 33.1, 20.8, 18.0, 41.7, 17.1, 48.9, 34.8, 49.2, 11.5)


def test_method_names_map_to_paper_rows():
    assert paper_numbers.paper_method_name("cpc_h") == "CM-CPC-H"
    assert paper_numbers.paper_method_name("L3-net") == "L3-NET"
    assert paper_numbers.paper_method_name("gen") == "CM-GEN"
    assert paper_numbers.paper_method_name("raw") is None
    assert tables.order_methods(["raw", "scratch", "tcn", "gen", "cpc"]) == ["cpc", "gen", "tcn", "scratch", "raw"]


# ----------------------------------------------------------------------------- tables

def _all_tables(df):
    return [tables.main_table(df), tables.supplement_table(df, 1), tables.supplement_table(df, 2),
            tables.supplement_table(df, 3), tables.pose_table(df), tables.pose_object_table(df, 10)]


def test_tables_list_every_method_and_shot_with_finite_numbers():
    df = make_results()
    for t in _all_tables(df):
        assert set(t.rows) == set(METHODS)
        for b in t.blocks:
            if t.name.startswith("pose_objects"):
                assert b.columns == OBJECTS
            else:
                assert b.columns == tuple(str(k) for k in SHOTS) + ("mean",)
            for cell in b.cells.values():
                assert cell.value is not None and np.isfinite(cell.value) and cell.n == 3
    main = tables.main_table(df)
    # The mean column is the mean over shots of the per-seed values.
    d = df[(df.experiment == "within") & (df.target == "props:all") & (df.method == "tcn")]
    assert main.blocks[0].cells[("tcn", "mean")].value == pytest.approx(d.accuracy.mean() * 100)


def test_missing_cells_say_why_and_best_is_bold(tmp_path):
    df = make_results(effect={"within": {"gen": 0.1}}, capped=50)
    t = tables.main_table(df)
    block = t.blocks[0]
    assert block.cells[("gen", "100")].value is None
    assert "fewer than 100 train episodes" in block.cells[("gen", "100")].note
    assert block.columns[-1] == "mean (1,3,5,10,25,50)"
    assert t.best(block, "10") == {"gen"}
    paths = tables.write_table(t, tmp_path)
    md = paths["md"].read_text()
    assert "**" in md and "CM-GEN" in md and "n/a: fewer than 100" in md
    gen_line = next(line for line in md.splitlines() if line.startswith("| CM-GEN"))
    assert gen_line.count("**") >= 2 * 6
    tex = paths["tex"].read_text()
    assert r"\textbf{" in tex and r"\begin{tabular}" in tex and "nan" not in tex.lower()
    wide = pd.read_csv(paths["csv"])
    assert len(wide) == len(METHODS)
    for col in wide.columns[1:]:
        for v in wide[col]:
            assert (isinstance(v, str) and v.startswith("n/a")) or np.isfinite(float(v))


def test_absent_methods_are_marked_not_run():
    df = make_results()
    df = df[~((df.method == "tcn") & (df.experiment == "within") & (df.target == "ycb:all"))]
    t = tables.main_table(df)
    ycb = t.blocks[1]
    assert ycb.cells[("tcn", "1")].note == tables.NOT_RUN
    assert ycb.columns[-1] == "mean"  # no shot has every method: the mean column says so
    assert ycb.cells[("gen", "mean")].value is None and ycb.cells[("gen", "mean")].note


def test_compare_with_paper_covers_every_supplement_cell(tmp_path):
    df = make_results()
    comp = tables.compare_with_paper(df)
    assert len(comp) == 6 * 8 * 8 + 8 * 10
    assert comp["ours"].notna().all()
    row = comp[(comp.table == "Table 4") & (comp.method == "CM-GEN") & (comp.column == "mug")].iloc[0]
    ours = df[(df.experiment == "pose") & (df.method == "gen") & (df.object == "mug") & (df.shot == 10)].accuracy.mean() * 100
    assert row.paper == 35.2 and row.ours == pytest.approx(ours) and row["diff"] == pytest.approx(ours - 35.2)
    partial = tables.compare_with_paper(df[df.experiment != "cross"])
    assert (partial.loc[partial.table == "Table 3", "note"] == tables.NOT_RUN).all()
    written = tables.write_all(df, tmp_path)
    assert {"fewshot_main", "supplement_table1", "supplement_table2", "supplement_table3", "pose_mean",
            "pose_objects_10shot", "paper_comparison"} <= set(written)
    # A preset whose pose shots differ: its own columns, and the per-object table at its shot.
    own = tables.write_all(df, tmp_path / "own", shots=[1, 10], pose_shots=[1], pose_object_shot=1)
    assert "pose_objects_1shot" in own
    header = [line for line in own["pose_mean"]["md"].read_text().splitlines() if line.startswith("| method")][0]
    main = [line for line in own["fewshot_main"]["md"].read_text().splitlines() if line.startswith("| method")][0]
    assert "| 10 |" not in header and "10" in main


# ----------------------------------------------------------------------------- figures

def _nonempty(paths):
    assert {p.suffix for p in paths} == {".png", ".pdf"}
    for p in paths:
        data = p.read_bytes()
        assert len(data) > 1000
        assert data.startswith(b"\x89PNG") if p.suffix == ".png" else data.startswith(b"%PDF")


@pytest.mark.slow  # renders every radar, curve and confusion figure as PNG and PDF (~4 s)
def test_radar_curves_and_confusions_write_png_and_pdf(tmp_path):
    df = make_results()
    df = df[df.experiment.isin(["within", "pose"])]
    rng = np.random.default_rng(0)
    conf = {("gen", o, 10): rng.integers(0, 5, size=(60, 60)) for o in OBJECTS[:3]}
    paths = radar.write_all(df, tmp_path, conf)
    pngs = sorted(p.name for p in paths if p.suffix == ".png")
    assert pngs == ["curves_pose.png", "curves_within.png", "pose_confusion_gen_10shot.png", "pose_radar.png"]
    _nonempty([p for p in paths if p.suffix in (".png", ".pdf")])
    with pytest.raises(ValueError, match="no matrices"):
        radar.pose_confusion(conf, tmp_path / "x", "tcn", 10)
    with pytest.raises(ValueError, match="no pose results"):
        radar.pose_radar(df[df.experiment != "pose"], tmp_path / "y")
    with pytest.raises(ValueError, match="no results"):
        radar.accuracy_curves(df, tmp_path / "z", "cross")


# ----------------------------------------------------------------------------- claims

def _verdicts(df, **kw):
    summary, details = claims.findings(df, n_boot=1000, **kw)
    return dict(zip(summary["claim"], summary["verdict"])), details


SSL = ("cpc", "cpc_h", "gen", "cmc", "cmdc", "l3", "tcn")


def test_claims_confirmed_on_data_built_to_confirm():
    eff = {exp: {m: 0.08 for m in SSL} | {"raw": -0.1} for exp in ("within", "unseen", "cross", "pose")}
    eff["within"]["gen"] = 0.2                       # C3: CM-GEN best within a dataset
    eff["cross"]["gen"] = -0.2                       # C5: CM-GEN worst across datasets
    eff["pose"]["gen"] = -0.2                        # C6: CM-GEN poor on pose
    df = make_results(eff)
    # C4: CM-GEN best at 1-5 shots on unseen objects, TCN/L3 better than it at 50-100.
    low = (df.experiment == "unseen") & (df.method == "gen") & df.shot.isin([1, 3, 5])
    high = (df.experiment == "unseen") & (df.method == "gen") & df.shot.isin([50, 100])
    df.loc[low, "accuracy"] += 0.1
    df.loc[high, "accuracy"] -= 0.1
    # C7: props easier than YCB.
    df.loc[(df.experiment == "within") & (df.target == "props:all"), "accuracy"] += 0.1
    v, details = _verdicts(df)
    assert v == {f"C{i}": "confirmed" for i in range(1, 8)}, details[details.verdict != "confirmed"]
    c1 = details[details.claim == "C1"].iloc[0]
    assert c1["diff"] > 0.15 and c1["ci_low"] > 0 and c1["relative"] > 0
    assert len(details[details.claim == "C3"]) == 6  # CM-GEN vs each of the six others


def test_claims_refuted_when_the_opposite_holds():
    eff = {exp: {m: -0.08 for m in SSL} for exp in ("within", "unseen", "cross", "pose")}
    eff["within"]["gen"] = -0.3
    eff["cross"]["gen"] = 0.1
    eff["pose"]["gen"] = 0.1
    df = make_results(eff)
    v, _ = _verdicts(df)
    assert v["C1"] == v["C2"] == v["C3"] == v["C5"] == v["C6"] == "refuted"


def test_claims_inconclusive_on_noise():
    df = make_results(noise=0.03, seeds=2, seed=4)
    # Identical method distributions: the CI of any difference should straddle 0.
    summary, details = claims.findings(df, n_boot=1000)
    v = dict(zip(summary["claim"], summary["verdict"]))
    assert v["C2"] == "inconclusive" and v["C1"] == "inconclusive"
    assert (details.loc[details.claim == "C2", "verdict"] == "inconclusive").all()


def test_missing_methods_are_not_tested_and_outputs_are_written(tmp_path):
    df = make_results()
    df = df[df.method != "raw"]
    v, details = _verdicts(df)
    assert v["C1"] == claims.NOT_TESTED and "no results" in details[details.claim == "C1"].iloc[0]["note"]
    paths = claims.write_findings(df, tmp_path, n_boot=200)
    md = paths["md"].read_text()
    assert all(f"| C{i} |" in md for i in range(1, 8))
    assert re.search(r"\[[+-]\d+\.\d, [+-]\d+\.\d\]", md)
    assert len(pd.read_csv(paths["csv"])) == 7


def test_findings_are_deterministic():
    df = make_results(noise=0.03)
    a = claims.findings(df, n_boot=500, seed=1)[1]
    b = claims.findings(df, n_boot=500, seed=1)[1]
    pd.testing.assert_frame_equal(a, b)
