"""Notebooks: committed without outputs, parameterised; the smoke pipeline runs end to end."""

import io
import json
import re
from pathlib import Path

import pandas as pd
import pytest

from cmtouch import pipeline
from cmtouch.report.notebook_record import image_outputs, output_problems

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_papermill_parses_every_parameter(path, caplog):
    # papermill's parser gives up on a line whose comment holds "=" (and then warns at run time).
    import papermill as pm

    params = pm.inspect_notebook(str(path))
    assert set(params) == pipeline.notebook_parameters(path)
    assert "Unable to parse" not in caplog.text


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_committed_without_outputs_and_has_parameters(path):
    nb = json.loads(path.read_text())
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            assert cell.get("outputs") == [], f"{path.name}: a code cell has outputs"
            assert cell.get("execution_count") is None, f"{path.name}: a code cell has an execution count"
    assert pipeline.notebook_parameters(path), f"{path.name}: no parameters cell"
    assert nb["metadata"]["kernelspec"]["name"] == "cmtouch"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_says_how_to_use_it_and_resolves_paths_from_the_repo(path):
    cells = json.loads(path.read_text())["cells"]
    first = "".join(cells[0]["source"]).lower()
    assert cells[0]["cell_type"] == "markdown"
    for what in ("needs first", "defaults", "2 cores"):
        assert what in first, f"{path.name}: the first cell does not say {what!r}"
    assert "writes" in first or "outputs" in first, f"{path.name}: the first cell does not say where outputs go"
    code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    # Paths come from cmtouch.paths, never from the kernel's working directory (notebooks/ in JupyterLab).
    assert "cmtouch.paths" in code, f"{path.name}: does not use cmtouch.paths"
    bare = re.findall(r"Path\((?:\"[^/\"]|'[^/']|out_dir\)|artifacts_dir\))", code)
    assert not bare, f"{path.name}: a path relative to the working directory: {bare}"
    assert "os.getcwd" not in code and "Path.cwd" not in code


def test_every_preset_is_valid():
    names = pipeline.available_presets()
    assert {"smoke", "small", "paper"} <= set(names)
    for name in names:
        assert pipeline.load_preset(name)


def test_unknown_preset_and_parameter_are_clear_errors(tmp_path, monkeypatch):
    with pytest.raises(pipeline.PipelineError, match="unknown preset 'nope'.*smoke"):
        pipeline.load_preset("nope")
    (tmp_path / "bad.yaml").write_text("stages:\n  - notebook: 00_environment.ipynb\n    parameters: {rendr_size: 3}\n")
    monkeypatch.setattr(pipeline, "PRESETS", tmp_path)
    with pytest.raises(pipeline.PipelineError, match="unknown parameters \\['rendr_size'\\]"):
        pipeline.load_preset("bad")


EXPECTED_FIGURES = [
    "env_gallery", "env_film_strip", "env_touch_traces", "env_joint_traces",
    "collect_learning_curve", "collect_contact_stats_props", "collect_histograms_ycb",
    *[f"pretrain_loss_{o}" for o in ("l3", "cmdc", "tcn", "cmc", "cpc", "cpc_h", "gen")],
    "figures/curves_within", "figures/curves_unseen", "figures/curves_cross", "figures/curves_pose",
    "figures/pose_radar", "figures/pose_confusion_gen_1shot",
]
# Supplement Table 4 (per-object pose accuracy) is written at the smoke preset's own pose shot, 1.
EXPECTED_TABLES = ["fewshot_main", "supplement_table1", "supplement_table2", "supplement_table3",
                   "pose_mean", "pose_objects_1shot"]
METHODS = ["L3", "CMDC", "TCN", "CMC", "CM-CPC", "CM-CPC-H", "CM-GEN", "scratch", "raw", "random"]


@pytest.mark.slow  # the whole smoke pipeline, twice and a partial rerun: minutes
def test_smoke_pipeline_end_to_end_cache_and_partial_rerun(tmp_path, monkeypatch):
    runs, figures, artifacts = tmp_path / "runs", tmp_path / "figures", tmp_path / "artifacts"
    executed = pipeline.run("smoke", runs, figures, artifacts_dir=artifacts)
    stages = [s.name for s in pipeline.load_preset("smoke")]
    assert executed == stages
    for stem in EXPECTED_FIGURES:
        for ext in ("png", "pdf"):
            f = figures / f"{stem}.{ext}"
            assert f.is_file() and f.stat().st_size > 1000, f
    tables = figures / "tables"
    for name in EXPECTED_TABLES:
        for ext in ("csv", "md", "tex"):
            f = tables / f"{name}.{ext}"
            assert f.is_file() and f.stat().st_size > 100, f
    main = (tables / "fewshot_main.md").read_text()
    for method in METHODS:
        assert f"| {method}" in main or f"|{method}" in main, f"{method} missing from the main table"
    assert "nan" not in main.lower()
    findings = (tables / "findings.md").read_text()
    assert all(f"| C{i} " in findings for i in range(1, 8))
    # The committed scaling studies' answer on budget closes the findings (04_tables' ``reads``).
    assert "## Does the budget matter?" in findings and len(pd.read_csv(tables / "findings_budget.csv")) >= 3
    for stage in stages:
        assert (runs / f"{stage}.ipynb").is_file()
        # A readable record: every executed notebook shows its pictures, logs stay short, no warnings.
        nb = json.loads((runs / f"{stage}.ipynb").read_text())
        if not stage.startswith("01_official"):
            assert image_outputs(nb), f"{stage}: the executed notebook holds no image"
        assert output_problems(nb, max_streams=20) == [], (stage, output_problems(nb, max_streams=20))
    # Nothing changed: every stage is skipped without starting a kernel.
    assert pipeline.run("smoke", runs, figures, artifacts_dir=artifacts) == []
    # One objective's parameters change: only it and what reads its checkpoints rerun.
    preset = (pipeline.PRESETS / "smoke.yaml").read_text()
    presets = tmp_path / "presets"
    presets.mkdir()
    line = ("    parameters: {steps: 3, set_steps: 2, all_seeds: [0, 1], set_seeds: [0, 1], curve_points: 3, batch_size: 2,\n"
            "                 seq_len: 8, vision_steps: 4, ckpt_every: 0, device: cpu, num_threads: 1}\n")
    assert line in preset
    changed = preset.replace("[l3, cmdc, tcn, cmc, cpc, cpc_h, gen]", "[l3, cmdc, tcn, cmc, cpc, cpc_h]", 1).replace(
        line, line + """  - name: 02_pretraining-gen
    notebook: 02_pretraining.ipynb
    needs: ["01_collection-*"]
    parameters: {objective: gen, steps: 4, set_steps: 2, all_seeds: [0, 1], set_seeds: [0, 1], curve_points: 3,
                 batch_size: 2, seq_len: 8, vision_steps: 4, ckpt_every: 0, device: cpu, num_threads: 1}
""", 1)
    (presets / "smoke.yaml").write_text(changed)
    monkeypatch.setattr(pipeline, "PRESETS", presets)
    # The plan is what `pipeline.run` executes (the same `plan` call); asked for by a dry run, it costs no
    # kernel, where executing the eight stages would double this test's time.
    plans = pipeline.dry_run("smoke", runs, figures, artifacts_dir=artifacts, file=io.StringIO())
    rerun = [p.stage.name for p in plans if not p.cached]
    assert sorted(rerun) == sorted(["02_pretraining-gen", "03_few_shot-within", "03_few_shot-unseen",
                                    "03_few_shot-cross", "03_few_shot-pose", "04_tables", "05_radar_plots",
                                    "06_compute_curve"])


@pytest.mark.slow  # starts a papermill kernel
def test_a_failing_cell_stops_the_pipeline_naming_the_executed_notebook(tmp_path, monkeypatch):
    presets = tmp_path / "presets"
    presets.mkdir()
    (presets / "broken.yaml").write_text(
        "stages:\n  - notebook: 02_pretraining.ipynb\n    parameters: {objective: nope, synthetic_episodes: 2}\n"
        "  - notebook: 04_tables.ipynb\n    needs: ['02_pretraining']\n")
    monkeypatch.setattr(pipeline, "PRESETS", presets)
    runs = tmp_path / "runs"
    with pytest.raises(pipeline.PipelineError) as err:
        pipeline.run("broken", runs, tmp_path / "figures", artifacts_dir=tmp_path / "artifacts")
    message = str(err.value)
    assert "stage 02_pretraining failed" in message and str(runs / "02_pretraining.ipynb") in message
    assert "unknown objective 'nope'" in message.lower() or "nope" in message
    assert not (runs / "04_tables.ipynb").exists()  # the pipeline stopped there
    assert not (runs / ".stages" / "02_pretraining.json").exists()  # a failed stage is not cached
