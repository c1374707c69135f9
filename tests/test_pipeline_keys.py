"""Stage keys see the notebook, the parameters, the library and upstream keys; --dry-run names why."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from cmtouch import pipeline, source
from cmtouch.files import sha256_file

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
#: A library that the real notebooks' imports reach in part: 00 imports cmtouch.sim.env, 02 imports
#: cmtouch.objectives.registry (which imports cmc), 04 imports cmtouch.report.claims; nothing imports unused.
FAKE_LIBRARY = {
    "cmtouch/objectives/cmc.py": "def loss(): return 1\n",
    "cmtouch/objectives/registry.py": "def names():\n    from cmtouch.objectives import cmc\n    return [cmc]\n",
    "cmtouch/sim/env.py": "X = 1\n",
    "cmtouch/report/claims.py": "def draw(): return 'a plot'\n",
    "cmtouch/unused.py": "Y = 2\n",
    "cmtouch/pipeline/runner.py": "Z = 3\n",
    "requirements.lock": "torch==2.13.0\n",
}


@pytest.fixture
def env(tmp_path, monkeypatch):
    """A fake repository (library + notebooks + preset) and a papermill that only writes its output."""
    import papermill as pm

    repo = tmp_path / "repo"
    for path, text in FAKE_LIBRARY.items():
        (repo / path).parent.mkdir(parents=True, exist_ok=True)
        (repo / path).write_text(text)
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
    monkeypatch.setenv("CMTOUCH_JOBS", "1")  # `calls` in the preset's order (tests/test_pipeline_parallel.py: side by side)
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
    assert "cmtouch/objectives/cmc.py" in record["library_files"]  # through registry's function-level import
    first = json.loads((dirs["runs_dir"] / ".stages" / "00_environment.json").read_text())
    assert "cmtouch/objectives/cmc.py" not in first["library_files"] and "requirements.lock" in first["library_files"]


CHANGED = "would run: library changed ({})"
UPSTREAM_00 = "would run: upstream changed (00_environment)"
UPSTREAM_02 = "would run: upstream changed (02_pretraining-cmc, 02_pretraining-l3)"


@pytest.mark.parametrize("path, expected", [
    # a module only pretraining imports: pretraining and what needs it
    ("cmtouch/objectives/cmc.py", {"00_environment": "cached", "02_pretraining-l3": CHANGED,
                                   "02_pretraining-cmc": CHANGED, "04_tables": UPSTREAM_02}),
    # a module the first stage imports: it, and everything downstream of it
    ("cmtouch/sim/env.py", {"00_environment": CHANGED, "02_pretraining-l3": UPSTREAM_00,
                            "02_pretraining-cmc": UPSTREAM_00, "04_tables": UPSTREAM_02}),
    # a plotting module: only the stage that draws
    ("cmtouch/report/claims.py", {"00_environment": "cached", "02_pretraining-l3": "cached",
                                  "02_pretraining-cmc": "cached", "04_tables": CHANGED}),
    # the environment and the pipeline: every stage
    ("requirements.lock", dict.fromkeys(ALL, CHANGED)),
    ("cmtouch/pipeline/runner.py", dict.fromkeys(ALL, CHANGED)),
    # a module nothing imports: no stage
    ("cmtouch/unused.py", dict.fromkeys(ALL, "cached")),
])
def test_a_library_edit_reruns_the_stages_that_import_it_naming_the_file(env, path, expected):
    repo, calls, dirs = env
    pipeline.run("p", **dirs)
    (repo / path).write_text((repo / path).read_text() + "# edited: loss = 0\n")
    s = statuses(dirs)
    for name, want in expected.items():
        assert s[name].startswith(want.format(path)), (name, s[name])
    calls.clear()
    assert pipeline.run("p", **dirs) == [n for n in ALL if expected[n] != "cached"] == calls
    assert pipeline.run("p", **dirs) == []


def test_a_new_import_counts_a_new_asset_counts_and_caches_do_not(env):
    repo, calls, dirs = env
    pipeline.run("p", **dirs)
    (repo / "cmtouch" / "__pycache__").mkdir()
    (repo / "cmtouch" / "__pycache__" / "x.cpython-311.pyc").write_bytes(b"\0")
    (repo / "cmtouch" / "objectives" / ".cmc.py.swp").write_bytes(b"\0")
    (repo / "cmtouch" / "objectives" / "new.py").write_text("")  # imported by nothing yet
    assert set(statuses(dirs).values()) == {"cached"}
    registry = repo / "cmtouch" / "objectives" / "registry.py"
    registry.write_text(registry.read_text() + "KNOWN = 'cmtouch.objectives.new:Loss'\n")  # a module named in a string
    s = statuses(dirs)
    assert s["02_pretraining-cmc"] == ("would run: library changed (cmtouch/objectives/new.py, "
                                       "cmtouch/objectives/registry.py)")
    assert s["00_environment"] == "cached"
    (repo / "cmtouch" / "sim" / "hand.xml").write_text("<mujoco/>")  # not a module: every stage's
    assert statuses(dirs)["00_environment"] == "would run: library changed (cmtouch/sim/hand.xml)"


def test_the_import_closure_follows_every_kind_of_import(tmp_path):
    files = {
        "cmtouch/__init__.py": "",
        "cmtouch/a/__init__.py": "from . import b\n",                    # relative, a package's init
        "cmtouch/a/b.py": "def f():\n    import cmtouch.c\n",           # function-level
        "cmtouch/c.py": "from cmtouch.d import thing\n",                # an attribute: its module
        "cmtouch/d.py": "REG = {'x': 'cmtouch.e.f:G'}\nthing = 1\n",    # a module named in a string
        "cmtouch/e/__init__.py": "",
        "cmtouch/e/f.py": "import os\n",
        "cmtouch/g.py": "import cmtouch.a\n",                            # imports the others, imported by none
        "cmtouch/h/__init__.py": "CODE = ('cmtouch/k',)\nRUN = ['-m', 'cmtouch.m']\n",  # reads k, runs m
        "cmtouch/h/x.py": "",
        "cmtouch/k/y.py": "import cmtouch.g\n",                          # read as data: not followed
        "cmtouch/m/__init__.py": "",
        "cmtouch/m/__main__.py": "",
    }
    for path, text in files.items():
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text(text)
    digests = dict.fromkeys(files, "h")
    got = source.import_closure(["cmtouch.a.b"], digests, tmp_path)
    assert got == {"cmtouch/__init__.py", "cmtouch/a/__init__.py", "cmtouch/a/b.py", "cmtouch/c.py", "cmtouch/d.py",
                   "cmtouch/e/__init__.py", "cmtouch/e/f.py"}
    assert source.import_closure(["cmtouch.h"], digests, tmp_path) == {
        "cmtouch/__init__.py", "cmtouch/h/__init__.py", "cmtouch/k/y.py", "cmtouch/m/__init__.py", "cmtouch/m/__main__.py"}
    assert source.import_closure(["cmtouch.e.f.G"], digests, tmp_path) == {
        "cmtouch/__init__.py", "cmtouch/e/__init__.py", "cmtouch/e/f.py"}
    nb = tmp_path / "n.ipynb"
    nb.write_text(json.dumps({"cells": [{"cell_type": "code", "source": ["%matplotlib inline\n", "from cmtouch import c\n"]},
                                        {"cell_type": "markdown", "source": ["import cmtouch.g"]}]}))
    assert source.notebook_imports(nb) == {"cmtouch", "cmtouch.c"}
    assert set(source.stage_library_files(nb, digests, tmp_path)) == {
        "cmtouch/__init__.py", "cmtouch/c.py", "cmtouch/d.py", "cmtouch/e/__init__.py", "cmtouch/e/f.py"}
    nb.write_text(json.dumps({"cells": [{"cell_type": "code", "source": ["from cmtouch import c\n", "x = (\n"]}]}))
    assert source.stage_library_files(nb, digests, tmp_path) == digests  # does not parse: all of it


def test_the_real_stages_depend_on_their_part_of_the_library():
    files = source.library_files()
    part = {nb: source.stage_library_files(pipeline.NOTEBOOKS / f"{nb}.ipynb", files)
            for nb in ("01_collection", "02_pretraining", "04_tables")}
    assert "cmtouch/objectives/cmc.py" in part["02_pretraining"] and "cmtouch/train/loop.py" in part["02_pretraining"]
    assert "cmtouch/report/claims.py" not in part["02_pretraining"] and "cmtouch/sim/env.py" not in part["02_pretraining"]
    assert "cmtouch/collect/mpo.py" in part["01_collection"]  # reached only through the policy registry's string
    assert "cmtouch/report/claims.py" in part["04_tables"] and "cmtouch/report/claims.py" not in part["01_collection"]
    assert all("requirements.lock" in p and "cmtouch/pipeline/keys.py" in p for p in part.values())
    # a checkpoint hashes the training code (TRAINING_CODE): pretraining depends on every file of it
    training = {f for f in files if f.startswith(("cmtouch/models/", "cmtouch/objectives/", "cmtouch/train/"))}
    assert "cmtouch/train/__main__.py" in training and training <= set(part["02_pretraining"])


def test_the_static_closure_covers_every_module_a_notebook_loads():
    """Each notebook's imports, executed in a fresh interpreter, load no library module outside its closure."""
    import subprocess
    import sys

    probe = (
        "import ast, json, sys\n"
        "cells = json.load(open(sys.argv[1]))['cells']\n"
        "code = '\\n'.join(''.join(c['source']) for c in cells if c['cell_type'] == 'code')\n"
        "code = '\\n'.join('' if l.lstrip().startswith(('%', '!')) else l for l in code.split('\\n'))\n"
        "tree = ast.parse(code)\n"
        "for node in ast.walk(tree):\n"
        "    if isinstance(node, (ast.Import, ast.ImportFrom)):\n"
        "        exec(compile(ast.Module([node], []), 'imports', 'exec'), {})\n"
        "import cmtouch\n"
        "print(json.dumps(sorted(getattr(m, '__file__', '') or '' for n, m in sys.modules.items()\n"
        "                        if n == 'cmtouch' or n.startswith('cmtouch.'))))\n"
    )
    files = source.library_files()
    for nb in sorted(pipeline.NOTEBOOKS.glob("*.ipynb")):
        out = subprocess.run([sys.executable, "-c", probe, str(nb)], capture_output=True, text=True, check=True)
        loaded = {Path(f).resolve().relative_to(source.REPO_ROOT).as_posix() for f in json.loads(out.stdout) if f}
        assert loaded, nb.name
        assert loaded <= set(source.stage_library_files(nb, files)), (nb.name, sorted(loaded - set(source.stage_library_files(nb, files))))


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


def test_workers_rerun_nothing_but_other_parameters_do(env):
    # workers spread a stage over processes and write the same files (EXECUTION_ONLY); num_threads does not.
    repo, calls, dirs = env
    pipeline.run("p", **dirs)
    (pipeline.PRESETS / "p.yaml").write_text(PRESET.replace("{steps: 3}", "{steps: 3, workers: 2}"))
    assert set(statuses(dirs).values()) == {"cached"}
    (pipeline.PRESETS / "p.yaml").write_text(PRESET.replace("{steps: 3}", "{steps: 3, workers: 2, num_threads: 1}"))
    s = statuses(dirs)
    assert s["02_pretraining-l3"] == "would run: parameters changed (num_threads)"
    assert s["00_environment"] == "cached"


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


# --------------------------------------------------------------------------
# Issue 20: a record lists its stage's outputs with digests; it is removed when a rerun starts.


def _writing_execute(calls, writes=None, fail=None):
    """A papermill that writes the notebook and, per stage, a figure and an artifact (``writes`` adds more)."""
    import papermill as pm

    def execute(src, out, parameters=None, **kw):
        name = Path(out).stem
        calls.append(name)
        Path(out).write_text(json.dumps({"parameters": parameters}))
        figures, artifacts = Path(parameters["out_dir"]), Path(parameters.get("artifacts_dir") or parameters["out_dir"])
        figures.mkdir(parents=True, exist_ok=True)
        (figures / f"{name}.csv").write_text(f"table of {name}\n")
        (artifacts / name).mkdir(parents=True, exist_ok=True)
        (artifacts / name / "ckpt.pt").write_bytes(name.encode() * 100)
        (artifacts / name / ".lock").write_text("not an output")
        for rel, text in (writes or {}).get(name, {}).items():
            (figures / rel).write_text(text)
        if fail and name in fail:
            raise fail[name]

    pm.execute_notebook = execute  # the env fixture's monkeypatch restores the original
    return execute


def test_a_record_lists_its_outputs_and_a_missing_or_changed_one_reruns_the_stage(env):
    repo, calls, dirs = env
    _writing_execute(calls)
    assert pipeline.run("p", **dirs) == ALL
    record = json.loads((dirs["runs_dir"] / ".stages" / "02_pretraining-l3.json").read_text())
    assert set(record["outputs"]) == {"runs/02_pretraining-l3.ipynb", "figures/02_pretraining-l3.csv",
                                      "artifacts/02_pretraining-l3/ckpt.pt"}  # dot-files are not outputs
    assert record["outputs"]["figures/02_pretraining-l3.csv"]["sha256"] == sha256_file(
        dirs["figures_dir"] / "02_pretraining-l3.csv")
    ckpt = dirs["artifacts_dir"] / "02_pretraining-l3" / "ckpt.pt"
    figure = dirs["figures_dir"] / "00_environment.csv"
    ckpt.unlink()
    figure.write_text("edited by hand\n")
    s = statuses(dirs)
    assert s["02_pretraining-l3"] == f"would run: output missing: {ckpt}"
    assert s["00_environment"] == f"would run: output changed: {figure}"
    assert s["02_pretraining-cmc"] == s["04_tables"] == "cached"  # their inputs' keys did not change
    calls.clear()
    assert pipeline.run("p", **dirs) == ["00_environment", "02_pretraining-l3"] == calls
    assert ckpt.is_file() and set(statuses(dirs).values()) == {"cached"}
    os.utime(figure, (1, 1))  # touched, not changed: the sha256 decides
    assert statuses(dirs)["00_environment"] == "cached"
    (dirs["runs_dir"] / ".stages" / "04_tables.json").write_text(json.dumps(
        {k: v for k, v in json.loads((dirs["runs_dir"] / ".stages" / "04_tables.json").read_text()).items()
         if k not in ("outputs", "outputs_format")}))
    assert statuses(dirs)["04_tables"] == "would run: record from an older pipeline (lists no outputs)"


@pytest.mark.parametrize("how", ["interrupted", "failed"])
def test_an_interrupted_or_failed_rerun_is_never_cached(env, how):
    import papermill as pm

    repo, calls, dirs = env
    _writing_execute(calls)
    pipeline.run("p", **dirs)
    ckpt = dirs["artifacts_dir"] / "02_pretraining-cmc" / "ckpt.pt"
    ckpt.unlink()
    error = KeyboardInterrupt() if how == "interrupted" else pm.PapermillExecutionError(
        1, 1, "KeyboardInterrupt", "", "KeyboardInterrupt", [])
    _writing_execute(calls, fail={"02_pretraining-cmc": error})
    with pytest.raises(KeyboardInterrupt if how == "interrupted" else pipeline.PipelineError):
        pipeline.run("p", force=True, **dirs)  # the key matches the old record: it must go all the same
    records = dirs["runs_dir"] / ".stages"
    assert not (records / "02_pretraining-cmc.json").exists() and (records / "02_pretraining-cmc.running").exists()
    assert statuses(dirs)["02_pretraining-cmc"] == "would run: the last run of it did not finish (no record)"
    calls.clear()
    _writing_execute(calls)
    assert "02_pretraining-cmc" in pipeline.run("p", **dirs) and calls[0] == "02_pretraining-cmc"
    assert not (records / "02_pretraining-cmc.running").exists() and statuses(dirs)["02_pretraining-cmc"] == "cached"


def test_what_an_unfinished_attempt_wrote_is_listed_by_the_run_that_finishes_it(env):
    repo, calls, dirs = env
    _writing_execute(calls, writes={"02_pretraining-cmc": {"shard-1.csv": "first attempt"}},
                     fail={"02_pretraining-cmc": KeyboardInterrupt()})
    with pytest.raises(KeyboardInterrupt):
        pipeline.run("p", **dirs)
    (dirs["figures_dir"] / "00_environment.csv").write_text("edited\n")  # 00 reruns first, after cmc's attempt
    _writing_execute(calls)  # the resumed attempt finds shard-1 on disk and leaves it
    assert pipeline.run("p", **dirs) == ["00_environment", "02_pretraining-cmc", "04_tables"]
    record = json.loads((dirs["runs_dir"] / ".stages" / "02_pretraining-cmc.json").read_text())
    assert "figures/shard-1.csv" in record["outputs"]
    assert "figures/00_environment.csv" not in record["outputs"]  # written since, but 00's record lists it
    (dirs["figures_dir"] / "shard-1.csv").unlink()
    assert statuses(dirs)["02_pretraining-cmc"].startswith("would run: output missing:")


def test_a_file_that_a_later_stage_rewrites_reruns_neither_stage(env):
    repo, calls, dirs = env
    shared = {"02_pretraining-l3": {"cache.csv": "l3's part\n"}, "02_pretraining-cmc": {"cache.csv": "l3 + cmc\n"}}
    _writing_execute(calls, writes=shared)
    assert pipeline.run("p", **dirs) == ALL
    assert set(statuses(dirs).values()) == {"cached"}  # l3's digest of cache.csv is old; cmc's record is the latest
    assert pipeline.run("p", **dirs) == []
    (dirs["figures_dir"] / "cache.csv").unlink()
    s = statuses(dirs)
    assert s["02_pretraining-l3"].startswith("would run: output missing") and s["02_pretraining-cmc"] == s["02_pretraining-l3"]


def test_a_second_pipeline_in_the_same_runs_directory_is_refused_with_the_holders_pid(env, capsys):
    from cmtouch.locks import DirectoryLock

    repo, calls, dirs = env
    args = ["--preset", "p", "--runs-dir", str(dirs["runs_dir"]), "--figures-dir", str(dirs["figures_dir"]),
            "--artifacts-dir", str(dirs["artifacts_dir"])]
    with DirectoryLock(dirs["runs_dir"], name=".pipeline.lock", what="pipeline run"):
        assert pipeline.main(args) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"another pipeline run is writing to {dirs['runs_dir']}" in err
    assert f"held by pid {os.getpid()} on " in err and calls == []
    assert pipeline.main(args) == 0 and calls == ALL  # released


def test_kernel_sockets_left_by_a_killed_pipeline_are_removed(env, tmp_path):
    import socket
    import subprocess
    import sys
    import tempfile

    repo, calls, dirs = env
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    tmp = Path(tempfile.gettempdir())
    left = tmp / f"cmtouch-kernel-{dead}-1"
    live = tmp / f"cmtouch-kernel-{os.getppid()}-1"  # a live pid's
    listening = tmp / f"cmtouch-kernel-{dead}-2"  # a dead pid's, but listened on: a pid of another namespace
    socks = []
    try:
        for path in (left, live, listening):
            s = socket.socket(socket.AF_UNIX)
            s.bind(str(path))
            socks.append(s)
        socks[-1].listen()
        pipeline.run("p", **dirs)
        assert not left.exists() and live.exists() and listening.exists()
    finally:
        for s in socks:
            s.close()
        for path in (left, live, listening):
            path.unlink(missing_ok=True)


def test_the_library_digest_covers_every_module_of_the_pipeline_package():
    """Editing any module of the package (not just its ``__init__``) changes the stage keys."""
    files = source.library_files()
    modules = {f"cmtouch/pipeline/{p.name}" for p in Path(pipeline.__file__).parent.glob("*.py")}
    assert len(modules) > 2 and modules <= set(files)


def test_the_files_a_stage_reads_key_it_by_their_content(env, tmp_path):
    """04_tables cites another preset's committed tables (its ``reads``): a new commit of them reruns it alone."""
    repo, calls, dirs = env
    table = tmp_path / "slopes.csv"
    table.write_text("arm,slope\ngen,0.5\n")
    (pipeline.PRESETS / "p.yaml").write_text(PRESET + f"    parameters: {{reads: ['{table}']}}\n")
    assert pipeline.run("p", **dirs) == ALL
    record = json.loads((dirs["runs_dir"] / ".stages" / "04_tables.json").read_text())
    assert record["components"]["reads"] == {str(table): sha256_file(table)}
    assert "reads" not in json.loads((dirs["runs_dir"] / ".stages" / "00_environment.json").read_text())["components"]
    table.write_text("arm,slope\ngen,0.9\n")
    s = statuses(dirs)
    assert s["04_tables"] == f"would run: read files changed ({table})"
    assert {v for k, v in s.items() if k != "04_tables"} == {"cached"}
    calls.clear()
    assert pipeline.run("p", **dirs) == ["04_tables"] == calls
    table.unlink()
    assert statuses(dirs)["04_tables"] == f"would run: read files changed ({table})"
