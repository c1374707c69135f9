"""Notebooks run from any working directory and write only where cmtouch.paths says.

JupyterLab starts the kernel in ``notebooks/``; papermill in the pipeline at the
repository root; a person anywhere. 00 and 01 run here with tiny parameters and
their default ``out_dir`` / ``artifacts_dir`` (None), under a throw-away preset
name, from ``notebooks/`` and from a temporary directory: their figures land in
``figures/<preset>/`` and their dataset in ``artifacts/<preset>/`` (or
``$CMTOUCH_HOME/<preset>``) of the repository, every saved figure is displayed,
and nothing appears under ``notebooks/`` or in the working directory.
"""

import json
import secrets
import shutil

import pytest

from cmtouch import paths
from cmtouch.report.notebook_record import image_outputs, output_problems

NOTEBOOKS = paths.ROOT / "notebooks"
TINY = {
    "00_environment.ipynb": {"render_size": 32, "gallery_props": "4", "include_ycb": False, "episode_steps": 20,
                             "film_every": 10},
    "01_collection.ipynb": {"dataset": "props", "classes": "4,13", "per_class": 3, "test_per_class": 1,
                            "episode_steps": 20, "workers": 1, "compare_objects": "4", "compare_episodes": 1,
                            "informativeness_shots": "1,2", "informativeness_steps": 3, "sample_episodes": 1},
}
EXPECTED = {
    "00_environment.ipynb": ["env_gallery", "env_film_strip", "env_touch_traces", "env_joint_traces"],
    "01_collection.ipynb": ["collect_learning_curve", "collect_contact_stats_props", "collect_histograms_props",
                            "collect_props_sample0_frames", "collect_props_sample0_touch",
                            "collect_informativeness_props"],
}


def _stray_files():
    """Anything under notebooks/ but the source notebooks and the README."""
    return sorted(p.relative_to(NOTEBOOKS).as_posix() for p in NOTEBOOKS.rglob("*")
                  if p.is_file() and ".ipynb_checkpoints" not in p.parts
                  and not (p.parent == NOTEBOOKS and (p.suffix == ".ipynb" or p.name == "README.md")))


@pytest.mark.slow  # runs notebooks 00 and 01 (simulation, collection) twice with papermill
@pytest.mark.parametrize("where", ["notebooks", "elsewhere"])
def test_00_and_01_run_from_any_working_directory(where, tmp_path):
    import papermill as pm

    preset = f"_test-cwd-{secrets.token_hex(3)}"
    cwd = NOTEBOOKS if where == "notebooks" else tmp_path / "cwd"
    cwd.mkdir(exist_ok=True)
    before = _stray_files()
    figures, artifacts = paths.figures_dir(preset), paths.artifacts_dir(preset)
    try:
        for name, params in TINY.items():
            out = tmp_path / name
            pm.execute_notebook(str(NOTEBOOKS / name), str(out), parameters={"preset": preset, **params},
                                kernel_name="cmtouch", cwd=str(cwd), progress_bar=False)
            nb = json.loads(out.read_text())
            for stem in EXPECTED[name]:
                for ext in ("png", "pdf"):
                    assert (figures / f"{stem}.{ext}").is_file(), (name, stem, ext)
            assert len(image_outputs(nb)) >= len(EXPECTED[name]), f"{name}: figures saved but not shown"
            assert output_problems(nb) == [], output_problems(nb)
        manifest = artifacts / "data" / "props" / "manifest.json"
        assert manifest.is_file()
        assert _stray_files() == before, "a notebook wrote under notebooks/"
        if where == "elsewhere":
            assert list(cwd.iterdir()) == [], "a notebook wrote into its working directory"
    finally:
        shutil.rmtree(figures, ignore_errors=True)
        shutil.rmtree(artifacts, ignore_errors=True)
