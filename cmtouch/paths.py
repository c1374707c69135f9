"""Where a preset's artifacts and figures live.

Relative paths resolve against the repository root, so a notebook opened in
JupyterLab (cwd ``notebooks/``) and a papermill run (cwd = root) agree.
Artifacts (datasets, checkpoints, features, results) default to
``artifacts/<preset>`` and move with ``$CMTOUCH_HOME``; figures go to
``figures/<preset>``; executed notebooks to ``runs/<preset>``. Nothing is
ever written under ``notebooks/`` (the source notebooks stay output-free).

Imported inside a Jupyter kernel (every notebook's first code cell imports it),
this module also sets up what the notebook shows (:mod:`cmtouch.display`:
saved figures inline, progress bars as widgets in the lab and as a short text
log in papermill runs).
"""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"


def resolve(path: str | os.PathLike[str]) -> Path:
    """An absolute path: relative ones are taken from the repository root."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else ROOT / p


def artifacts_dir(preset: str, override: str | os.PathLike[str] | None = None) -> Path:
    """The preset's artifact root (``override`` > ``$CMTOUCH_HOME/<preset>`` > ``artifacts/<preset>``)."""
    if override:
        return resolve(override)
    home = os.environ.get("CMTOUCH_HOME")
    return (resolve(home) if home else ROOT / "artifacts") / preset


def figures_dir(preset: str, override: str | os.PathLike[str] | None = None) -> Path:
    """The preset's figure directory (``override`` > ``figures/<preset>``)."""
    return resolve(override) if override else ROOT / "figures" / preset


def runs_dir(preset: str, override: str | os.PathLike[str] | None = None) -> Path:
    """Where the pipeline writes a preset's executed notebooks (``override`` > ``runs/<preset>``)."""
    return resolve(override) if override else ROOT / "runs" / preset


def policies_dir(override: str | os.PathLike[str] | None = None) -> Path:
    """The committed exploration agent's weights and curve (``override`` > ``policies/``)."""
    return resolve(override) if override else ROOT / "policies"


def notebook_record_dir(preset: str) -> Path:
    """The committed, readable copies of a preset's executed notebooks: ``figures/<preset>/notebooks``."""
    return ROOT / "figures" / preset / "notebooks"


def _setup_notebook() -> None:
    try:
        from cmtouch import display
    except Exception:  # pragma: no cover - never let display setup break an import
        return
    display.setup()


_setup_notebook()
