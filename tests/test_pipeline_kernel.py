"""The pipeline's kernels: a real papermill run through pipeline.run; signals end it cleanly."""

from __future__ import annotations

import os
import signal
import tempfile
from pathlib import Path

import nbformat
import pytest
from notebook_builders import cmtouch_notebook, start_pipeline, write_sleeper

from cmtouch import pipeline


def test_stage_kernels_use_local_sockets_and_leave_nothing_behind(tmp_path, monkeypatch, capfd):
    notebooks = tmp_path / "notebooks"
    notebooks.mkdir()
    nbformat.write(cmtouch_notebook("x = 1", "print('x is', x)"), notebooks / "hello.ipynb")
    presets = tmp_path / "presets"
    presets.mkdir()
    (presets / "p.yaml").write_text("stages:\n  - notebook: hello.ipynb\n    parameters: {x: 7}\n")
    monkeypatch.setattr(pipeline, "NOTEBOOKS", notebooks)
    monkeypatch.setattr(pipeline, "PRESETS", presets)
    # This process's kernel sockets only: a pipeline running beside the tests has its own (its pid).
    mine = f"cmtouch-kernel-{os.getpid()}-*"
    before = set(Path(tempfile.gettempdir()).glob(mine))

    pipeline.run("p", tmp_path / "runs", tmp_path / "fig", artifacts_dir=tmp_path / "art")

    executed = nbformat.read(tmp_path / "runs" / "hello.ipynb", as_version=4)
    assert "x is 7" in "".join(o.get("text", "") for c in executed.cells for o in c.get("outputs", []))
    err = capfd.readouterr().err
    assert "without encryption" not in err   # ipykernel's warning for TCP kernels
    assert set(Path(tempfile.gettempdir()).glob(mine)) == before   # sockets removed


@pytest.mark.slow  # a kernel started and killed (~8 s each)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_the_pipeline_in_one_line_and_leaves_no_kernel_socket_or_record(tmp_path, signum):
    import time

    started = tmp_path / "started"
    write_sleeper(tmp_path, f"stages:\n  - notebook: sleeper.ipynb\n    parameters: {{started: '{started}'}}\n")
    proc = start_pipeline(tmp_path)
    try:
        deadline = time.monotonic() + 600  # a kernel starts in seconds; a starved CPU takes minutes
        while not started.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert started.exists(), proc.communicate(timeout=60)
        kernel_pid, connection_file = started.read_text().split(" ", 1)
        # Ctrl-C reaches the terminal's whole process group (the kernel has a session of its own);
        # SIGTERM (kill, a CI timeout) the pipeline alone.
        if signum == signal.SIGINT:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 128 + signum
    assert err == "interrupted; rerun to resume at the first stage without a record\n", err  # no kernel traceback
    gone = time.monotonic() + 60
    while Path(f"/proc/{kernel_pid}").exists() and time.monotonic() < gone:
        time.sleep(0.1)
    assert not Path(f"/proc/{kernel_pid}").exists(), "the kernel outlived the pipeline"
    assert not Path(connection_file).exists()
    assert not list(Path(tempfile.gettempdir()).glob(f"cmtouch-kernel-{proc.pid}-*"))  # its sockets removed
    records = tmp_path / "runs" / ".stages"
    assert not (records / "sleeper.json").exists() and (records / "sleeper.running").exists()
    assert not [p for p in (tmp_path / "runs").rglob("*") if ".tmp-" in p.name]
