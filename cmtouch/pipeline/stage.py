"""What the pipeline works with: a stage, the directories of a run, and its one error type."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


class PipelineError(RuntimeError):
    """A preset, parameter or stage problem, with a message naming it."""


@dataclass(frozen=True)
class Stage:
    """One papermill run.

    Attributes:
      name: the executed notebook's name under ``runs/<preset>/``.
      notebook: the source notebook (file name under ``notebooks/``).
      parameters: papermill parameters (``out_dir`` is added).
      needs: names of the earlier stages it depends on.
    """

    name: str
    notebook: str
    parameters: dict = field(default_factory=dict)
    needs: tuple[str, ...] = ()


@dataclass
class Context:
    """Where a preset's run reads and writes (see :func:`cmtouch.pipeline.run`).

    Attributes:
      preset: the preset's name.
      runs_dir: executed notebooks (``runs/<preset>``) and stage records (``.stages/``).
      figures_dir: figures and tables (``figures/<preset>``).
      artifacts_dir: datasets, checkpoints, results (``artifacts/<preset>``).
      notebooks: the source notebooks (``notebooks/``).
    """

    preset: str
    runs_dir: Path
    figures_dir: Path
    artifacts_dir: Path
    notebooks: Path

    @property
    def records(self) -> Path:
        return self.runs_dir / ".stages"
