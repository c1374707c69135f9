"""Notebooks and pipeline runs of the pipeline tests, built in a test's directory the way the repository holds them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import nbformat

ROOT = Path(__file__).resolve().parents[1]

# Writes "<kernel pid> <connection file>" to `started` (atomically), then sleeps: a stage to interrupt.
SLEEPER_CELL = ("import os, time\nfrom pathlib import Path\nfrom ipykernel.connect import get_connection_file\n"
                "Path(started + '.tmp').write_text(f'{os.getpid()} {get_connection_file()}')\n"
                "os.replace(started + '.tmp', started)\ntime.sleep(120)")

# Runs the pipeline's preset `p` on `<dir>/notebooks` and `<dir>/presets`, writing under `<dir>`; further
# arguments go to `cmtouch pipeline`. Its own process, so that a test can signal it.
RUN_PIPELINE = """
import sys
from pathlib import Path

from cmtouch import pipeline

d = Path(sys.argv[1])
pipeline.NOTEBOOKS, pipeline.PRESETS = d / "notebooks", d / "presets"
sys.exit(pipeline.main(["--preset", "p", "--runs-dir", str(d / "runs"), "--figures-dir", str(d / "fig"),
                        "--artifacts-dir", str(d / "art"), *sys.argv[2:]]))
"""


def cmtouch_notebook(parameters: str, *cells: str) -> nbformat.NotebookNode:
    """A notebook of the ``cmtouch`` kernel: a cell tagged ``parameters`` holding ``parameters``, then ``cells``."""
    nb = nbformat.v4.new_notebook(metadata={"kernelspec": {"name": "cmtouch", "language": "python",
                                                           "display_name": "Python (cmtouch)"}})
    nb.cells = [nbformat.v4.new_code_cell(parameters, metadata={"tags": ["parameters"]}),
                *(nbformat.v4.new_code_cell(c) for c in cells)]
    return nb


def write_sleeper(d: Path, preset: str) -> None:
    """``d/notebooks/sleeper.ipynb`` (parameters ``started``, the path it writes, and ``num_threads``) and
    ``d/presets/p.yaml`` holding ``preset``."""
    notebooks, presets = d / "notebooks", d / "presets"
    notebooks.mkdir()
    presets.mkdir()
    nbformat.write(cmtouch_notebook("started = ''\nnum_threads = 0", SLEEPER_CELL), notebooks / "sleeper.ipynb")
    (presets / "p.yaml").write_text(preset)


def start_pipeline(d: Path, *args: str) -> subprocess.Popen[str]:
    """The pipeline of ``d`` (:data:`RUN_PIPELINE`) started in a session of its own, its output piped."""
    (d / "run_pipeline.py").write_text(RUN_PIPELINE)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, str(d / "run_pipeline.py"), str(d), *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def run_notebooks_in_order(runs: dict[str, dict], out_dir: Path) -> None:
    """Runs each repository notebook with its parameters, in order, as JupyterLab would (kernel in notebooks/).

    Each executed notebook must show a picture and no warning, error or long log (its record's checks).
    """
    import json

    import papermill as pm

    from cmtouch.report.notebook_record import image_outputs, output_problems

    for name, params in runs.items():
        out = out_dir / name
        pm.execute_notebook(str(ROOT / "notebooks" / name), str(out), parameters=params, kernel_name="cmtouch",
                            cwd=str(ROOT / "notebooks"), progress_bar=False)
        nb = json.loads(out.read_text())
        assert image_outputs(nb) and output_problems(nb) == [], (name, output_problems(nb))
