"""Stage keys see the notebook, the parameters, the library and upstream keys; --dry-run names why."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from cmtouch import pipeline, source

PRESET = """stages:
  - notebook: 00_environment.ipynb
    parameters: {render_size: 48}
  - notebook: 02_pretraining.ipynb
    foreach: {objective: [l3, cmc]}
    needs: ["00_environment"]
    parameters: {steps: 3}
  - notebook: 04_tables.ipynb
    needs: ["02_pretraining-*"]
"""
ALL = ["00_environment", "02_pretraining-l3", "02_pretraining-cmc", "04_tables"]


@pytest.fixture
def env(tmp_path, monkeypatch):
    """A fake repository (library + notebooks + preset) and a papermill that only writes its output."""
    import papermill as pm

    repo = tmp_path / "repo"
    (repo / "cmtouch" / "objectives").mkdir(parents=True)
    (repo / "cmtouch" / "objectives" / "cmc.py").write_text("def loss(): return 1\n")
    (repo / "cmtouch" / "sim").mkdir()
    (repo / "cmtouch" / "sim" / "env.py").write_text("X = 1\n")
    (repo / "requirements.lock").write_text("torch==2.13.0\n")
    monkeypatch.setattr(source, "REPO_ROOT", repo)
    notebooks = repo / "notebooks"
    notebooks.mkdir()
    for nb in ("00_environment.ipynb", "02_pretraining.ipynb", "04_tables.ipynb"):
        shutil.copy(pipeline.NOTEBOOKS / nb, notebooks / nb)
    monkeypatch.setattr(pipeline, "NOTEBOOKS", notebooks)
    presets = repo / "presets"
    presets.mkdir()
    (presets / "p.yaml").write_text(PRESET)
    monkeypatch.setattr(pipeline, "PRESETS", presets)
    calls: list[str] = []

    def execute(src, out, parameters=None, **kw):
        calls.append(Path(out).stem)
        Path(out).write_text(json.dumps({"parameters": parameters}))

    monkeypatch.setattr(pm, "execute_notebook", execute)
    dirs = dict(runs_dir=tmp_path / "runs", figures_dir=tmp_path / "fig", artifacts_dir=tmp_path / "art")
    return repo, calls, dirs


def statuses(dirs) -> dict[str, str]:
    return {p.stage.name: p.status for p in pipeline.dry_run("p", **dirs)}


def test_dry_run_starts_nothing_and_writes_nothing(env, capsys):
    repo, calls, dirs = env
    assert set(statuses(dirs).values()) == {"would run: never run (no record)"}
    assert calls == [] and not dirs["runs_dir"].exists() and not dirs["figures_dir"].exists()
    out = capsys.readouterr().out
    assert "[p 1/4] 00_environment: would run: never run (no record)" in out and "4 of 4 stage(s) would run" in out


def test_nothing_changed_is_cached(env):
    repo, calls, dirs = env
    assert pipeline.run("p", **dirs) == ALL and calls == ALL
    assert pipeline.run("p", **dirs) == [] and calls == ALL
    assert set(statuses(dirs).values()) == {"cached"}
    record = json.loads((dirs["runs_dir"] / ".stages" / "02_pretraining-cmc.json").read_text())
    assert set(record["components"]) >= {"notebook", "parameters", "library", "upstream"}
    assert "cmtouch/objectives/cmc.py" in record["library_files"]


@pytest.mark.parametrize("path", ["cmtouch/objectives/cmc.py", "cmtouch/sim/env.py", "requirements.lock"])
def test_a_library_edit_reruns_every_stage_naming_the_file(env, path):
    repo, calls, dirs = env
    pipeline.run("p", **dirs)
    (repo / path).write_text((repo / path).read_text() + "# edited: loss = 0\n")
    s = statuses(dirs)
    assert s["00_environment"] == f"would run: library changed ({path})"
    assert all(v.startswith(f"would run: library changed ({path})") for v in s.values())
    assert s["04_tables"].endswith("upstream changed (02_pretraining-cmc, 02_pretraining-l3)")
    assert pipeline.run("p", **dirs) == ALL
    assert pipeline.run("p", **dirs) == []


def test_a_new_library_file_counts_and_caches_do_not(env):
    repo, calls, dirs = env
    pipeline.run("p", **dirs)
    (repo / "cmtouch" / "__pycache__").mkdir()
    (repo / "cmtouch" / "__pycache__" / "x.cpython-311.pyc").write_bytes(b"\0")
    (repo / "cmtouch" / "objectives" / ".cmc.py.swp").write_bytes(b"\0")
    assert set(statuses(dirs).values()) == {"cached"}
    (repo / "cmtouch" / "objectives" / "new.py").write_text("")
    assert statuses(dirs)["00_environment"] == "would run: library changed (cmtouch/objectives/new.py)"


def test_a_parameter_change_reruns_the_stage_and_what_needs_it(env):
    repo, calls, dirs = env
    pipeline.run("p", **dirs)
    (pipeline.PRESETS / "p.yaml").write_text(PRESET.replace("{steps: 3}", "{steps: 4}"))
    s = statuses(dirs)
    assert s["00_environment"] == "cached"
    assert s["02_pretraining-l3"] == "would run: parameters changed (steps)"
    assert s["04_tables"] == "would run: upstream changed (02_pretraining-cmc, 02_pretraining-l3)"
    calls.clear()
    assert pipeline.run("p", **dirs) == ALL[1:] == calls


def test_a_notebook_edit_and_a_missing_output_are_named(env):
    repo, calls, dirs = env
    pipeline.run("p", **dirs)
    nb = pipeline.NOTEBOOKS / "04_tables.ipynb"
    data = json.loads(nb.read_text())
    data["cells"].append({"cell_type": "markdown", "metadata": {}, "source": ["more"]})
    nb.write_text(json.dumps(data))
    (dirs["runs_dir"] / "00_environment.ipynb").unlink()
    s = statuses(dirs)
    assert s["04_tables"] == "would run: notebook changed"
    assert s["00_environment"] == f"would run: executed notebook {dirs['runs_dir'] / '00_environment.ipynb'} missing"
    assert s["02_pretraining-l3"] == "cached"  # the upstream's key did not change


def test_old_or_unreadable_records_rerun_with_a_reason(env):
    repo, calls, dirs = env
    pipeline.run("p", **dirs)
    records = dirs["runs_dir"] / ".stages"
    (records / "00_environment.json").write_text(json.dumps({"key": "abc", "seconds": 1}))
    (records / "04_tables.json").write_text("{")
    s = statuses(dirs)
    assert s["00_environment"] == "would run: record from an older pipeline (no component hashes)"
    assert s["04_tables"].startswith(f"would run: unreadable record {records / '04_tables.json'}")


def test_force_and_cli_dry_run(env, capsys):
    repo, calls, dirs = env
    pipeline.run("p", **dirs)
    args = ["--preset", "p", "--runs-dir", str(dirs["runs_dir"]), "--figures-dir", str(dirs["figures_dir"]),
            "--artifacts-dir", str(dirs["artifacts_dir"]), "--dry-run"]
    assert pipeline.main(args) == 0
    assert "0 of 4 stage(s) would run" in capsys.readouterr().out
    assert pipeline.main(args + ["--force"]) == 0
    assert "would run: forced (--force)" in capsys.readouterr().out
    assert calls == ALL


def test_library_digest_of_the_real_package_is_stable_and_sees_the_source():
    files = source.library_files()
    assert "cmtouch/objectives/cmc.py" in files and "cmtouch/sim/env.py" in files and "requirements.lock" in files
    assert not any("__pycache__" in p or p.endswith(".pyc") for p in files)
    assert source.library_digest(files) == source.library_digest()
