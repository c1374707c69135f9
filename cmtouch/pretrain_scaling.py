"""The scaling study's pretraining runs: which runs, where each lives, and running them side by side.

The study (``presets/scaling.yaml``, decision rule in ``docs/scaling.md``)
asks whether the gain of learned touch features grows with pretraining
compute and whether it needs the touch–vision pairing. Its runs
(:func:`plan`): each objective of ``objectives`` on props-all for every seed,
the shuffled-pairs control (CM-GEN whose frames come from a fixed derangement
of the episodes, ``PretrainConfig.shuffled_pairs``) for its seeds, and a YCB
arm; every run keeps the checkpoints of ``keep_steps`` (0 = its own untrained
init, the paired random encoder). :func:`run_all` trains them in ``workers``
processes of one torch thread each (on 2 cores two one-thread processes
finish the work in half the time; two threads in one process do not), the
longest first, each process reading a dataset's training episodes once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cmtouch.train import PretrainConfig


@dataclasses.dataclass(frozen=True)
class ScalingRun:
    """One pretraining run of the study.

    Attributes:
      objective: canonical objective name (``gen``, ``cmc``, ...).
      dataset: ``props`` or ``ycb`` (the ``all`` object set).
      seed: pretraining seed.
      steps: optimizer steps; ``keep_steps`` up to it are kept.
      shuffled: the shuffled-pairs control.
    """

    objective: str
    dataset: str
    seed: int
    steps: int
    shuffled: bool = False

    @property
    def arm(self) -> str:
        """The run's arm: the objective, ``<objective>-shuffled`` for the control."""
        return f"{self.objective}-shuffled" if self.shuffled else self.objective

    @property
    def name(self) -> str:
        """E.g. ``gen/props-seed100``, ``gen-shuffled/props-seed100``."""
        return f"{self.arm}/{self.dataset}-seed{self.seed}"

    def directory(self, root: str | Path) -> Path:
        """The run directory under the preset's artifacts."""
        return Path(root) / "pretrain-scaling" / self.arm / f"{self.dataset}-seed{self.seed}"


def plan(objectives: Sequence[str], seeds: Sequence[int], steps: int, *, control_seeds: Sequence[int] = (),
         ycb_seeds: Sequence[int] = (), ycb_steps: int = 0, control_objective: str = "gen",
         ycb_objective: str = "gen") -> list[ScalingRun]:
    """The study's runs: props arm, shuffled-pairs control, YCB arm."""
    runs = [ScalingRun(o, "props", int(s), int(steps)) for o in objectives for s in seeds]
    runs += [ScalingRun(control_objective, "props", int(s), int(steps), shuffled=True) for s in control_seeds]
    runs += [ScalingRun(ycb_objective, "ycb", int(s), int(ycb_steps)) for s in ycb_seeds]
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        raise ValueError(f"scaling plan: a run is listed twice: {sorted(n for n in names if names.count(n) > 1)}")
    return runs


def kept_steps(run: ScalingRun, keep_steps: Sequence[int]) -> tuple[int, ...]:
    """The checkpoints a run keeps: ``keep_steps`` up to its length, always 0 and its last step."""
    return tuple(sorted({0, run.steps, *(int(s) for s in keep_steps if int(s) <= run.steps)}))


def run_config(run: ScalingRun, recipe: PretrainConfig, root: str | Path, keep_steps: Sequence[int]) -> PretrainConfig:
    """The run's ``PretrainConfig``: the recipe with the run's objective, data, seed, length and checkpoints."""
    from cmtouch.train import PretrainConfig

    fields = recipe.to_dict()
    fields.update(objective=run.objective, out_dir=str(run.directory(root)), steps=run.steps, seed=run.seed,
                  keep_steps=list(kept_steps(run, keep_steps)), data_dir=str(Path(root) / "data" / run.dataset),
                  classes=None, shuffled_pairs=run.shuffled, plot_loss=False)  # notebook 07 plots every run
    return PretrainConfig.from_dict(fields)


def relative_cost(run: ScalingRun) -> float:
    """Scheduling weight: optimizer steps × the objective's measured cost a step (CM-GEN ~2.5× CMC on this CPU)."""
    return run.steps * (2.5 if run.objective == "gen" else 1.0)


def run_all(runs: Sequence[ScalingRun], recipe: PretrainConfig, root: str | Path, keep_steps: Sequence[int], *,
            workers: int = 2, report: Callable[[str], None] = print) -> dict[str, Path]:
    """Trains (or resumes) every run in ``workers`` processes, the costliest first; returns run name → final checkpoint.

    A finished run returns at once; a run directory of other parameters is
    moved aside (``ExistingRun(on_config_change="replace")``). Props runs
    are scheduled before YCB runs within equal cost, so each process
    switches dataset at most once.
    """
    from cmtouch.pretrain_plan import train_side_by_side

    order = sorted(runs, key=lambda r: (r.dataset != "props", -relative_cost(r), r.name))
    configs = [run_config(r, recipe, root, keep_steps) for r in order]
    paths = train_side_by_side(configs, workers, report)
    return {r.name: paths[str(r.directory(root))] for r in runs}
