"""Independent stages run side by side under a CPU budget; what they produce is what a sequential run produces."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import nbformat
import pytest
from notebook_builders import cmtouch_notebook, start_pipeline, write_sleeper

from cmtouch import pipeline
from cmtouch.pipeline.schedule import check_jobs, cpu_demand

# Two independent stages, a third that needs both; `num_threads: 1` each (one core apiece).
PRESET = """stages:
  - name: a
    notebook: stamp.ipynb
    parameters: {{label: a, other: b, num_threads: {threads}}}
  - name: b
    notebook: stamp.ipynb
    parameters: {{label: b, other: a, num_threads: {threads}}}
  - name: c
    notebook: stamp.ipynb
    needs: [a, b]
    parameters: {{label: c, num_threads: {threads}}}
"""

# Writes its start time, waits (at most `wait` s) until `other` has started, writes its end time and an output.
STAMP_CELL = """import json, os, time
from pathlib import Path
stamps = Path(stamps)
def put(name, value):
    (stamps / (name + '.tmp')).write_text(json.dumps(value))
    os.replace(stamps / (name + '.tmp'), stamps / name)
put(label + '.start', time.time_ns())
put(label + '.cwd', os.getcwd())
deadline = time.time() + wait
while other and not (stamps / (other + '.start')).exists() and time.time() < deadline:
    time.sleep(0.05)
Path(out_dir).mkdir(parents=True, exist_ok=True)
(Path(out_dir) / (label + '.txt')).write_text('output of ' + label + chr(10))
put(label + '.end', time.time_ns())
"""


def write_repo(tmp_path: Path, monkeypatch, threads: int = 1) -> Path:
    """notebooks/stamp.ipynb and presets/p.yaml in ``tmp_path``; returns the stamps directory."""
    notebooks, presets, stamps = tmp_path / "notebooks", tmp_path / "presets", tmp_path / "stamps"
    for d in (notebooks, presets, stamps):
        d.mkdir()
    parameters = f"label = ''\nother = ''\nwait = 30.0\nnum_threads = 0\nstamps = {str(stamps)!r}\nout_dir = None"
    nbformat.write(cmtouch_notebook(parameters, STAMP_CELL), notebooks / "stamp.ipynb")
    (presets / "p.yaml").write_text(PRESET.format(threads=threads))
    monkeypatch.setattr(pipeline, "NOTEBOOKS", notebooks)
    monkeypatch.setattr(pipeline, "PRESETS", presets)
    return stamps


def spans(stamps: Path) -> dict[str, tuple[int, int]]:
    """Stage label → (start, end) in ns, as the notebooks (or the stand-in papermill) wrote them."""
    names = {p.name.rsplit(".", 1)[0] for p in stamps.glob("*.start")}
    return {n: (json.loads((stamps / f"{n}.start").read_text()), json.loads((stamps / f"{n}.end").read_text()))
            for n in names}


def overlap(x: tuple[int, int], y: tuple[int, int]) -> bool:
    return x[0] < y[1] and y[0] < x[1]


def dirs(tmp_path: Path, tag: str) -> dict[str, Path]:
    return dict(runs_dir=tmp_path / tag / "runs", figures_dir=tmp_path / tag / "fig",
                artifacts_dir=tmp_path / tag / "art")


def outputs(d: dict[str, Path]) -> tuple[dict[str, str], dict[str, list[str]]]:
    """The figures' contents and every record's output keys (what must not depend on the schedule)."""
    files = {str(p.relative_to(d["figures_dir"])): p.read_text() for p in d["figures_dir"].rglob("*.txt")
             if "notebooks" not in p.parts}
    records = {p.stem: sorted(json.loads(p.read_text())["outputs"]) for p in (d["runs_dir"] / ".stages").glob("*.json")}
    return files, records


@pytest.mark.slow  # six small kernels (~5 s each on busy cores)
def test_independent_stages_overlap_within_the_budget_and_give_the_sequential_outputs(tmp_path, monkeypatch,
                                                                                      capsys):
    stamps = write_repo(tmp_path, monkeypatch)
    side = dirs(tmp_path, "side")
    assert pipeline.run("p", **side, jobs=2) == ["a", "b", "c"]
    s = spans(stamps)
    assert overlap(s["a"], s["b"])  # each waited for the other to start: only side by side do both see it
    assert s["c"][0] >= max(s["a"][1], s["b"][1])  # c needs both
    out = capsys.readouterr().out
    assert "[p 1/3] a: running stamp.ipynb" in out and "[p 2/3] b: done in" in out

    for p in stamps.iterdir():
        p.unlink()
    (pipeline.PRESETS / "p.yaml").write_text(PRESET.format(threads=1).replace("other: b,", "other: b, wait: 2.0,"))
    one = dirs(tmp_path, "one")
    assert pipeline.run("p", **one, jobs=1) == ["a", "b", "c"]
    s = spans(stamps)
    assert s["a"][1] <= s["b"][0] <= s["b"][1] <= s["c"][0]  # one at a time, in the preset's order
    files, records = outputs(side)
    assert files == outputs(one)[0] == {f"{n}.txt": f"output of {n}\n" for n in "abc"}
    # A record lists what its stage wrote; a first run cannot tell which of two stages side by side wrote a
    # file while both ran, so it may list the other's too (a rerun too many, never a stale cache).
    assert outputs(one)[1] == {n: [f"figures/{n}.txt", f"runs/{n}.ipynb"] for n in "abc"}
    for n in "ab":
        assert {f"figures/{n}.txt", f"runs/{n}.ipynb"} <= set(records[n]) <= {"figures/a.txt", "figures/b.txt",
                                                                             f"runs/{n}.ipynb"}
    assert records["c"] == ["figures/c.txt", "runs/c.ipynb"]
    assert json.loads((stamps / "a.cwd").read_text()) == str(pipeline.ROOT)  # the kernel runs in the repository


# The scheduler alone, with a papermill stand-in that runs in the stage's thread (no kernel).


@pytest.fixture
def fake(tmp_path, monkeypatch):
    """The stamp preset with a papermill that writes stamps, the stage's output and its notebook; ``fail``
    maps a stage to the error it raises, ``wait`` the seconds a stage waits for the other's start."""
    import papermill as pm

    stamps = write_repo(tmp_path, monkeypatch)
    lock = threading.Lock()
    state: dict = {"fail": {}, "wait": 10.0, "writes": {}, "after": {}}

    def put(name: str, value: int) -> None:
        with lock:
            (stamps / name).write_text(json.dumps(value))

    def execute(src, out, parameters=None, **kw):
        label, other = parameters["label"], parameters.get("other", "")
        put(f"{label}.start", time.time_ns())
        deadline = time.time() + state["wait"]
        while other and not (stamps / f"{other}.start").exists() and time.time() < deadline:
            time.sleep(0.01)
        if label in state["after"]:  # still running when the stage it names has ended
            while not (stamps / f"{state['after'][label]}.end").exists():
                time.sleep(0.01)
            time.sleep(0.5)
        fig = Path(parameters["out_dir"])
        fig.mkdir(parents=True, exist_ok=True)
        (fig / f"{label}.txt").write_text(f"output of {label}\n")
        for rel, text in state["writes"].get(label, {}).items():
            (fig / rel).write_text(text)
        Path(out).write_text(json.dumps({"parameters": parameters}))
        put(f"{label}.end", time.time_ns())
        if label in state["fail"]:
            raise state["fail"][label]

    monkeypatch.setattr(pm, "execute_notebook", execute)
    return stamps, state


def test_a_stage_never_starts_before_its_needs_and_jobs_1_runs_one_at_a_time(tmp_path, fake):
    stamps, state = fake
    assert pipeline.run("p", **dirs(tmp_path, "side"), jobs=2) == ["a", "b", "c"]
    s = spans(stamps)
    assert overlap(s["a"], s["b"]) and s["c"][0] >= max(s["a"][1], s["b"][1])
    for p in stamps.iterdir():
        p.unlink()
    state["wait"] = 0.3
    assert pipeline.run("p", **dirs(tmp_path, "one"), jobs=1) == ["a", "b", "c"]
    s = spans(stamps)
    assert s["a"][1] <= s["b"][0] and s["b"][1] <= s["c"][0]
    assert outputs(dirs(tmp_path, "one"))[0] == outputs(dirs(tmp_path, "side"))[0]


def test_stages_whose_cores_do_not_fit_together_run_one_at_a_time(tmp_path, fake, monkeypatch):
    stamps, state = fake
    state["wait"] = 0.3
    (pipeline.PRESETS / "p.yaml").write_text(PRESET.format(threads=2))  # 2 cores each
    pipeline.run("p", **dirs(tmp_path, "two"), jobs=2)
    s = spans(stamps)
    assert not overlap(s["a"], s["b"])
    for p in stamps.iterdir():
        p.unlink()
    monkeypatch.setenv("CMTOUCH_JOBS", "4")  # the default budget
    pipeline.run("p", **dirs(tmp_path, "four"))
    assert overlap(*(spans(stamps)[n] for n in "ab"))


def test_a_failure_stops_new_starts_lets_the_running_finish_and_names_the_notebook(tmp_path, fake, capsys):
    import papermill as pm

    stamps, state = fake
    state["fail"]["a"] = pm.PapermillExecutionError(1, 1, "ValueError", "bad", "ValueError: bad", [])
    state["after"]["b"] = "a"
    d = dirs(tmp_path, "side")
    with pytest.raises(pipeline.PipelineError) as err:
        pipeline.run("p", **d, jobs=2)
    assert str(err.value).startswith(f"stage a failed; executed notebook: {d['runs_dir'] / 'a.ipynb'}\n")
    records = d["runs_dir"] / ".stages"
    assert (records / "b.json").is_file()  # b ran beside a and finished: its work is kept
    assert not (records / "a.json").exists() and (records / "a.running").exists()
    assert "c.start" not in {p.name for p in stamps.iterdir()} and not (d["runs_dir"] / "c.ipynb").exists()
    assert "[p 1/3] a: failed; starting nothing more, waiting for b to finish" in capsys.readouterr().err


def test_stages_whose_records_list_one_file_with_other_contents_run_one_after_the_other(tmp_path, fake):
    stamps, state = fake
    state["writes"] = {"a": {"shared.txt": "a's\n"}, "b": {"shared.txt": "b's\n"}}
    state["wait"] = 0.3
    d = dirs(tmp_path, "side")
    pipeline.run("p", **d, jobs=2)  # no records yet: nothing says they share a file
    for p in stamps.iterdir():
        p.unlink()
    pipeline.run("p", **d, jobs=2, force=True)
    s = spans(stamps)
    assert s["a"][1] <= s["b"][0]  # the records list shared.txt: a first, as the preset orders them
    assert (d["figures_dir"] / "shared.txt").read_text() == "b's\n"


def test_cpu_demand_and_the_budget():
    assert cpu_demand({"workers": 2, "num_threads": 1}, {}, 16) == 2
    assert cpu_demand({"workers": 3}, {"num_threads": 0}, 2) == 2  # torch's default: every core, capped
    assert cpu_demand({}, {"workers": 1, "num_threads": 0}, 8) == 8
    assert cpu_demand({"num_threads": 1}, {}, 8) == 1
    # A notebook without a num_threads parameter (environment, collection, reports) runs one thread a process.
    assert cpu_demand({}, {}, 8) == 1
    assert cpu_demand({"workers": 3}, {"workers": 1}, 8) == 3
    assert check_jobs("3") == 3
    for bad in ("0", "-1", "two", "1.5", ""):
        with pytest.raises(pipeline.PipelineError, match="whole number of cores"):
            check_jobs(bad)


def test_a_bad_jobs_value_is_one_line_and_dry_run_shows_the_waves(tmp_path, fake, capsys, monkeypatch):
    args = ["--preset", "p", "--runs-dir", str(tmp_path / "r"), "--figures-dir", str(tmp_path / "f"),
            "--artifacts-dir", str(tmp_path / "a")]
    assert pipeline.main(args + ["--jobs", "1; touch X"]) == 1
    assert capsys.readouterr().err == "error: --jobs must be a whole number of cores ≥ 1, got '1; touch X'\n"
    monkeypatch.setenv("CMTOUCH_JOBS", "many")
    assert pipeline.main(args) == 1
    assert "CMTOUCH_JOBS must be a whole number" in capsys.readouterr().err
    assert pipeline.main(args + ["--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "[p] wave 1: a, b\n[p] wave 2: c\n" in out


@pytest.mark.slow  # two kernels started and killed
def test_sigterm_kills_every_kernel_that_runs_side_by_side_in_one_line(tmp_path):
    import os
    import signal
    import tempfile

    started = [tmp_path / "1", tmp_path / "2"]
    write_sleeper(tmp_path, "stages:\n" + "".join(
        f"  - name: sleeper-{i}\n    notebook: sleeper.ipynb\n    parameters: {{started: '{p}', num_threads: 1}}\n"
        for i, p in enumerate(started, 1)))
    proc = start_pipeline(tmp_path, "--jobs", "2")
    try:
        deadline = time.monotonic() + 600  # kernels start in seconds; a starved CPU takes minutes
        while not all(p.exists() for p in started) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert all(p.exists() for p in started), proc.communicate(timeout=60)  # both run at once
        kernels = [p.read_text().split(" ", 1) for p in started]
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 128 + signal.SIGTERM
    assert err == "interrupted; rerun to resume at the first stage without a record\n", err
    for pid, connection_file in kernels:
        gone = time.monotonic() + 60
        while Path(f"/proc/{pid}").exists() and time.monotonic() < gone:
            time.sleep(0.1)
        assert not Path(f"/proc/{pid}").exists(), "a kernel outlived the pipeline"
        assert not Path(connection_file).exists()
    assert not list(Path(tempfile.gettempdir()).glob(f"cmtouch-kernel-{proc.pid}-*"))
    records = tmp_path / "runs" / ".stages"
    assert not list(records.glob("*.json")) and len(list(records.glob("*.running"))) == 2
