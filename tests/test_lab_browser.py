"""A browser check, as a person sees it: JupyterLab serves an executed notebook, Chromium renders it.

Skipped when Chromium is missing (``apt-get install -y chromium``; ``.ci/run``
installs it), unless ``CMTOUCH_REQUIRE_CHROMIUM=1`` (``make lab-check``).
"""

import os
import shutil

import lab_check
import pytest

from cmtouch import paths

NEEDED = os.environ.get("CMTOUCH_REQUIRE_CHROMIUM") == "1"
pytestmark = [
    pytest.mark.slow,  # papermill, a JupyterLab server and headless Chromium
    pytest.mark.skipif(lab_check.chromium() is None and not NEEDED,
                       reason="chromium not installed (apt-get install -y chromium)"),
]


def test_jupyterlab_renders_every_image_of_an_executed_notebook(tmp_path):
    import papermill as pm

    preset = "_test-lab"
    out = tmp_path / "served" / "00_environment.ipynb"
    out.parent.mkdir()
    try:
        pm.execute_notebook(str(paths.ROOT / "notebooks" / "00_environment.ipynb"), str(out),
                            parameters={"preset": preset, "out_dir": str(tmp_path / "figures"), "render_size": 32,
                                        "include_ycb": False, "episode_steps": 20, "film_every": 10},
                            kernel_name="cmtouch", progress_bar=False)
    finally:
        shutil.rmtree(paths.figures_dir(preset), ignore_errors=True)
    source = out.parent / "source.ipynb"  # the output-free source: no image may be counted there
    shutil.copy(paths.ROOT / "notebooks" / "00_environment.ipynb", source)
    held = lab_check.image_count(out)
    assert held >= 4
    found = lab_check.check([out, source])
    assert found["00_environment.ipynb"] == (held, held), f"JupyterLab rendered {found} images"
    assert found["source.ipynb"] == (0, 0)
