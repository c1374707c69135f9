"""The pipeline's kernels: a real papermill run of a one-cell notebook through pipeline.run."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import nbformat

from cmtouch import pipeline


def test_stage_kernels_use_local_sockets_and_leave_nothing_behind(tmp_path, monkeypatch, capfd):
    notebooks = tmp_path / "notebooks"
    notebooks.mkdir()
    nb = nbformat.v4.new_notebook(metadata={"kernelspec": {"name": "cmtouch", "language": "python",
                                                           "display_name": "Python (cmtouch)"}})
    nb.cells = [nbformat.v4.new_code_cell("x = 1", metadata={"tags": ["parameters"]}),
                nbformat.v4.new_code_cell("print('x is', x)")]
    nbformat.write(nb, notebooks / "hello.ipynb")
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
