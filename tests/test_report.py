"""Tests of cmtouch.report: tables, paper numbers, figures and the findings table."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from cmtouch.evaluate import stats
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
                 seed: int = 0, capped: int | None = None, pretrain_seeds: tuple[int, ...] | None = None,
                 methods: tuple[str, ...] = METHODS) -> pd.DataFrame:
    """Synthetic tidy results: accuracy = f(shot) + effect[experiment][method] + noise.

    With ``pretrain_seeds`` every method but raw and scratch has one run per
    (pretraining seed, few-shot seed) and raw / scratch one per few-shot seed
    (empty ``pretrain_seed``), as ``run_experiment`` writes them.
    """
    rng = np.random.default_rng(seed)
    effect = effect or {}
    rows = []

    def add(exp, src, tgt, obj, m, k, s, ps):
        base = dict(experiment=exp, source=src, target=tgt, object=obj, method=m, shot=k, seed=s, n_classes=10,
                    n_test=5, pretrain_seed=ps, pretrain_touch_steps=np.nan if ps is None else 240_000)
        if capped is not None and k > capped:
            rows.append(dict(base, accuracy=np.nan, n_train=0, steps=0,
                             note=f"n/a: fewer than {k} train episodes per class (min {capped})"))
            return
        acc = 0.2 + 0.6 * np.log(k + 1) / np.log(101) + effect.get(exp, {}).get(m, 0.0) + rng.normal(0, noise)
        rows.append(dict(base, accuracy=float(np.clip(acc, 0, 1)), n_train=k * 10, steps=10, note=""))

    def runs(m):
        if pretrain_seeds is None or m in ("raw", "scratch"):
            return [None]
        return list(pretrain_seeds)

    tasks = [(exp, src, tgt, "") for exp, src, tgt in TASKS] + [("pose", "ycb:all", "ycb:pose", o) for o in OBJECTS]
    for exp, src, tgt, obj in tasks:
        for m in methods:
            for ps in runs(m):
                for k in SHOTS:
                    for s in range(seeds):
                        add(exp, src, tgt, obj, m, k, s, ps)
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

WITH_RANDOM = (*METHODS, "random-frozen")


def _verdicts(df, **kw):
    summary, details = claims.findings(df, **kw)
    return dict(zip(summary["claim"], summary["verdict"])), details


SSL = ("cpc", "cpc_h", "gen", "cmc", "cmdc", "l3", "tcn")


def _confirming(noise: float = 0.01) -> pd.DataFrame:
    eff = {exp: {m: 0.08 for m in SSL} | {"raw": -0.1} for exp in ("within", "unseen", "cross", "pose")}
    eff["within"]["gen"] = 0.2                       # C3: CM-GEN best within a dataset
    eff["cross"]["gen"] = -0.2                       # C5: CM-GEN worst across datasets
    eff["pose"]["gen"] = -0.2                        # C6: CM-GEN poor on pose
    df = make_results(eff, noise=noise, pretrain_seeds=(0, 1, 2), methods=WITH_RANDOM)
    # C4: CM-GEN best at 1-5 shots on unseen objects, TCN/L3 better than it at 50-100.
    low = (df.experiment == "unseen") & (df.method == "gen") & df.shot.isin([1, 3, 5])
    high = (df.experiment == "unseen") & (df.method == "gen") & df.shot.isin([50, 100])
    df.loc[low, "accuracy"] += 0.1
    df.loc[high, "accuracy"] -= 0.1
    # C7: props easier than YCB.
    df.loc[(df.experiment == "within") & (df.target == "props:all"), "accuracy"] += 0.1
    return df


def test_claims_confirmed_on_data_built_to_confirm():
    v, details = _verdicts(_confirming())
    assert v == {c.id: "confirmed" for c in claims.CLAIMS}, details[details.verdict != "confirmed"]
    c1 = details[(details.claim == "C1") & details.counts].iloc[0]
    assert c1["diff"] > 0.15 and c1["ci_low"] > 0 and c1["vs_random"] == "confirmed"
    assert c1["design"] == "P3 × S3" and c1["dominant"] in ("pretraining seeds", "few-shot seeds", "PS")
    assert c1["budget_low"] == c1["budget_high"] == 240_000
    assert len(details[details.claim == "C3"]) == 6  # CM-GEN vs each of the six others
    # Breakdown rows: one per experiment block, not counted in the verdict.
    blocks = details[(details.claim == "C1") & ~details.counts]
    assert set(blocks["block"]) == {" ".join(t) for t in TASKS} | {"pose ycb:all ycb:pose"}


def test_a_gain_the_random_encoder_matches_is_explained_by_the_architecture():
    df = _confirming()
    df.loc[df.method == "random-frozen", "accuracy"] += 0.08  # the untrained encoder does as well as the objectives
    v, details = _verdicts(df)
    assert v["C1"] == v["C2"] == stats.EXPLAINED
    c2 = details[(details.claim == "C2") & details.counts].iloc[0]
    assert c2["vs_baseline"] == "confirmed" and c2["vs_random"] != "confirmed"
    assert v["C3"] == "confirmed"  # objective-vs-objective claims need no control


def test_one_pretraining_seed_is_insufficient_replication():
    eff = {exp: {m: 0.08 for m in SSL} | {"raw": -0.1} for exp in ("within", "unseen", "cross", "pose")}
    v, details = _verdicts(make_results(eff, pretrain_seeds=(0,), methods=WITH_RANDOM))
    assert v["C1"] == v["C2"] == stats.INSUFFICIENT
    assert details.loc[details.claim == "C1", "design"].str.startswith("P1").all()


def test_claims_refuted_when_the_opposite_holds():
    eff = {exp: {m: -0.08 for m in SSL} for exp in ("within", "unseen", "cross", "pose")}
    eff["within"]["gen"] = -0.3
    eff["cross"]["gen"] = 0.1
    eff["pose"]["gen"] = 0.1
    df = make_results(eff, pretrain_seeds=(0, 1, 2), methods=WITH_RANDOM)
    v, _ = _verdicts(df)
    assert v["C1"] == v["C2"] == v["C3"] == v["C5"] == v["C6"] == "refuted"


def test_claims_inconclusive_on_noise():
    df = make_results(noise=0.03, seeds=3, seed=4, pretrain_seeds=(0, 1, 2), methods=WITH_RANDOM)
    # Identical method distributions: the CI of any difference should straddle 0.
    v, details = _verdicts(df)
    assert v["C2"] in ("inconclusive", stats.INSUFFICIENT) and v["C1"] in ("inconclusive", stats.INSUFFICIENT)
    assert not details.loc[details.claim == "C2", "verdict"].isin(["confirmed", "refuted"]).any()


def test_source_statistics_claim_reads_the_src_rows():
    df = _confirming()
    src = df[(df.experiment == "cross") & df.method.isin([*SSL, "random-frozen"])].copy()
    src["method"] += "~src"
    src["accuracy"] -= 0.3  # the source rule hurts every encoder on the other dataset
    v, details = _verdicts(pd.concat([df, src], ignore_index=True))
    assert v["C1"] == "confirmed"
    cross = details[(details.claim == "C1-src") & (details.block == "cross props:all ycb:all")].iloc[0]
    assert cross["verdict"] == "refuted" and cross["diff"] < -0.1
    head = details[(details.claim == "C1") & (details.block == "cross props:all ycb:all")].iloc[0]
    assert head["verdict"] == "confirmed"
    rules = tables.input_rules_table(pd.concat([df, src], ignore_index=True), shots=[1, 5])
    assert "gen~src" in rules.rows and tables.display_name("gen~src") == "CM-GEN (source stats)"


def test_missing_methods_are_not_tested_and_outputs_are_written(tmp_path):
    df = _confirming()
    df = df[df.method != "raw"]
    v, details = _verdicts(df)
    assert v["C1"] == claims.NOT_TESTED and "no results" in details[details.claim == "C1"].iloc[0]["note"]
    no_random = _verdicts(_confirming()[lambda d: d.method != "random-frozen"])[0]
    assert no_random["C2"] == claims.NOT_TESTED and no_random["C3"] == "confirmed"
    paths = claims.write_findings(_confirming(), tmp_path)
    md = paths["md"].read_text()
    assert all(f"| {c.id} |" in md for c in claims.CLAIMS)
    assert re.search(r"\[[+-]\d+\.\d, [+-]\d+\.\d\]", md) and "1/4,000" in md and "insufficient replication" in md
    assert len(pd.read_csv(paths["csv"])) == len(claims.CLAIMS)


def test_findings_are_deterministic():
    df = make_results(noise=0.03, pretrain_seeds=(0, 1), methods=WITH_RANDOM)
    pd.testing.assert_frame_equal(claims.findings(df)[1], claims.findings(df)[1])
