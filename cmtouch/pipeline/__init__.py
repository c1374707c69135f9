"""``make reproduce``: runs the numbered notebooks with papermill for a preset.

A preset (``presets/<name>.yaml``) lists stages; each stage is one notebook
run with parameters. Executed notebooks go to ``runs/<preset>/``, figures to
``figures/<preset>/`` (passed to every notebook as ``out_dir``).

A stage may expand over a list (``foreach: {objective: [l3, cmc]}`` → one
run per value, named ``02_pretraining-{objective}``) and may depend on
earlier stages (``needs: ["01_collection-*"]``, glob patterns).

Presets are validated before anything runs, and every problem is one line
naming the file, the stage and the key (:mod:`cmtouch.pipeline.preset`).

Stages are cached by content: a stage's key is the sha256 of its
components: the notebook's bytes, its parameters, the part of the library it
depends on (:func:`cmtouch.source.stage_library_files`: the ``cmtouch``
modules its notebook imports, followed through every import of the package;
the package's ``__init__`` and this pipeline; every file that is not a
module: assets, ``requirements.lock``, ``pyproject.toml``, ``policies/``),
and the keys of the stages it needs (:mod:`cmtouch.pipeline.keys`). A stage whose key
matches its record in ``runs/<preset>/.stages/`` and whose outputs are as the
record lists them is skipped without starting a kernel. So a second run with
nothing changed starts no kernel; an interrupted run resumes at the first
stage without a matching record (and the stages themselves resume:
collection and pretraining continue from what is on disk); changing one
objective's parameters reruns that objective's pretraining and the stages
that need it, nothing else; editing a module reruns the stages whose
notebooks import it (directly or through other modules) and the stages that
need them (each resumes what it can): a plotting module's edit reruns the
stages that draw, not the collection.

Each record stores the component hashes (and the per-file hashes of its part
of the library), so ``--dry-run`` (``make reproduce DRY_RUN=1``) lists every stage
as ``cached`` or ``would run: <why>`` (never run, notebook / parameters /
library (naming the files) / upstream changed, executed notebook missing,
an output missing or changed) without starting a kernel.

A record also lists the stage's outputs, each with size, mtime and sha256:
the executed notebook and every file under ``figures/<preset>/`` and
``artifacts/<preset>/`` that the stage created or changed
(:mod:`cmtouch.pipeline.outputs`). A missing output, or one whose contents
differ, reruns the stage. When a stage starts, its record is removed and a
``.stages/<name>.running`` marker written; the record comes back only when
the stage succeeds, so an interrupted or failed rerun is never cached.

Independent stages run side by side under a CPU budget (``--jobs N``,
``CMTOUCH_JOBS``, ``make reproduce JOBS=N``; default ``os.cpu_count()``;
1: one stage at a time in the preset's order): a stage starts when the
stages it needs have succeeded and its cores (``workers`` × ``num_threads``)
fit beside the running ones' (:mod:`cmtouch.pipeline.schedule`). Every
progress line names its stage; ``--dry-run`` also shows the waves.

One pipeline at a time writes a runs directory (``.pipeline.lock``; a second
is refused with the holder's pid). SIGINT and SIGTERM end a run with one
line, "interrupted; rerun to resume …", after killing the stage's kernel and
removing its socket and connection files (:mod:`cmtouch.pipeline.kernels`).

Every notebook that declares them receives ``preset``, ``artifacts_dir``
(``artifacts/<preset>``) and ``out_dir`` (``figures/<preset>``); a preset
may not set them.

This module holds the repository's locations (``PRESETS``, ``NOTEBOOKS``:
read at call time, so a test may point them elsewhere) and the entry points:
:func:`load_preset`, :func:`dry_run`, :func:`run`, :func:`main`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from cmtouch.files import atomic_write_json, os_error_hint, os_error_line, remove_stale_temps
from cmtouch.pipeline.kernels import (
    exit_status,
    interruptible,
    remove_kernel_sockets,
    socket_kernel_manager,
    stop_kernels,
)
from cmtouch.pipeline.keys import KEY_FORMAT, stage_components, stage_key
from cmtouch.pipeline.notebook import notebook_defaults, notebook_parameters
from cmtouch.pipeline.outputs import OUTPUTS_FORMAT, snapshot, stage_outputs
from cmtouch.pipeline.plan import StagePlan, plan
from cmtouch.pipeline.preset import INJECTED, preset_names, preset_path, read_preset
from cmtouch.pipeline.schedule import (
    JOBS_ENV,
    Windows,
    check_jobs,
    cpu_demand,
    default_jobs,
    run_schedule,
    say,
    waves,
)
from cmtouch.pipeline.stage import Context, PipelineError, Stage

__all__ = [
    "INJECTED", "KERNEL", "KEY_FORMAT", "NOTEBOOKS", "OUTPUTS_FORMAT", "PRESETS", "ROOT", "Context",
    "PipelineError", "Stage", "StagePlan", "available_presets", "dry_run", "execute_stage", "interruptible",
    "load_preset", "main", "make_context", "notebook_defaults", "notebook_parameters", "plan",
    "remove_kernel_sockets", "rerun_into", "run", "snapshot", "stage_components", "stage_key", "stage_outputs",
]

ROOT = Path(__file__).resolve().parent.parent.parent
PRESETS = ROOT / "presets"
NOTEBOOKS = ROOT / "notebooks"
KERNEL = "cmtouch"
_INTERRUPTED_LINE = "interrupted; rerun to resume at the first stage without a record"


def available_presets() -> list[str]:
    """Names of the presets in ``presets/``."""
    return preset_names(PRESETS)


def load_preset(name: str) -> list[Stage]:
    """Reads, expands and validates a preset.

    Raises:
      PipelineError: unknown or invalid preset name, malformed file, a key of
        the wrong type, unknown notebook or parameter, a value whose type
        differs from the notebook's default, a path outside the repository's
        ``presets/``, ``notebooks/``, ``runs/<preset>/``, or a ``needs``
        that matches no earlier stage. The message names file, stage, key.
    """
    return read_preset(preset_path(name, PRESETS), NOTEBOOKS)


def make_context(preset: str, runs_dir: Path | None = None, figures_dir: Path | None = None,
                 artifacts_dir: Path | None = None) -> Context:
    """Default directories of a preset (``runs/<preset>``, ``figures/<preset>``, ``artifacts/<preset>``)."""
    from cmtouch.paths import artifacts_dir as default_artifacts

    preset_path(preset, PRESETS)
    return Context(preset, Path(runs_dir or ROOT / "runs" / preset), Path(figures_dir or ROOT / "figures" / preset),
                   Path(artifacts_dir) if artifacts_dir else Path(default_artifacts(preset)), NOTEBOOKS)


def _writable(path: Path, what: str) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise PipelineError(f"cannot create {what} {path}: {err.strerror or err}") from err


def execute_stage(ctx: Context, p: StagePlan, label: str, windows: Windows | None = None) -> None:
    """Runs one planned stage with papermill and writes its record.

    ``windows``: the run's stage windows when stages run side by side (which of them may have written
    what changed meanwhile: :func:`cmtouch.pipeline.outputs.stage_outputs`).

    Raises:
      PipelineError: a failing cell (naming the executed notebook), or a
        write that failed (full disk, permissions), naming the path.
    """
    import papermill as pm

    stage = p.stage
    say(f"{label} {stage.name}: running {stage.notebook} ({'; '.join(p.reasons)})")
    start = time.time()
    since_ns = _invalidate(p)
    if windows is not None:
        windows.begin(stage.name)
    before = snapshot(ctx)
    try:
        # The kernel's working directory goes to nbclient (resources.metadata.path), not papermill's `cwd`,
        # which would chdir the whole process under stages that run beside in threads.
        pm.execute_notebook(str(ctx.notebooks / stage.notebook), str(p.out), parameters=stage.parameters,
                            kernel_name=KERNEL, progress_bar=False, resources={"metadata": {"path": str(ROOT)}},
                            kernel_manager_class=socket_kernel_manager())
    except pm.PapermillExecutionError as err:
        raise PipelineError(f"stage {stage.name} failed; executed notebook: {p.out}\n{err}") from err
    except OSError as err:
        err.filename = err.filename or str(p.out)
        raise PipelineError(f"stage {stage.name}: {os_error_line(err)} (executed notebook: {p.out})") from err
    finally:
        stop_kernels()
        if windows is not None:
            windows.end(stage.name)
    beside = windows.others(stage.name) if windows is not None else None
    outputs = stage_outputs(ctx, before, p.out, since_ns, p.claimed, frozenset(p.listed), beside)
    try:
        atomic_write_json(p.record, {"key": p.key, "components": p.components, "library_files": p.library_files,
                                     "seconds": round(time.time() - start, 1), "parameters": stage.parameters,
                                     "needs": list(stage.needs), "finished": time.time(),
                                     "outputs_format": OUTPUTS_FORMAT, "outputs": outputs})
    except OSError as err:
        err.filename = str(p.record)
        hint = os_error_hint(err) or "rerun to resume"
        raise PipelineError(f"stage {stage.name}: cannot write its record {p.record}: {err.strerror or err}; "
                            f"{hint}") from err
    p.marker.unlink(missing_ok=True)
    say(f"{label} {stage.name}: done in {time.time() - start:.0f} s")


def _invalidate(p: StagePlan) -> int | None:
    """Marks the stage as running and removes its record, before anything of it runs: an interrupted or
    failed rerun then leaves no record that could call it cached.

    Returns:
      When an earlier attempt that did not finish started (ns), or None (its files count as outputs too).
    """
    earlier = None
    try:
        earlier = int(json.loads(p.marker.read_text())["started_ns"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    try:
        atomic_write_json(p.marker, {"started_ns": earlier if earlier is not None else time.time_ns(),
                                     "pid": os.getpid()})
        p.record.unlink(missing_ok=True)
    except OSError as err:
        err.filename = err.filename or str(p.record)
        raise PipelineError(f"stage {p.stage.name}: {os_error_line(err)}") from err
    return earlier


def dry_run(preset: str, runs_dir: Path | None = None, figures_dir: Path | None = None, force: bool = False,
            artifacts_dir: Path | None = None, file=None) -> list[StagePlan]:
    """Prints every stage as ``cached`` or ``would run: <why>``; starts no kernel, writes nothing.

    Returns:
      The plans (``StagePlan.cached``, ``.reasons``).
    """
    ctx = make_context(preset, runs_dir, figures_dir, artifacts_dir)
    plans = plan(ctx, load_preset(preset), force)
    file = sys.stdout if file is None else file
    for number, p in enumerate(plans, 1):
        print(f"[{preset} {number}/{len(plans)}] {p.stage.name}: {p.status}", file=file)
    for i, wave in enumerate(waves(plans), 1):
        print(f"[{preset}] wave {i}: {', '.join(wave)}", file=file)
    n = sum(not p.cached for p in plans)
    print(f"[{preset}] dry run: {n} of {len(plans)} stage(s) would run", file=file)
    return plans


def run(preset: str, runs_dir: Path | None = None, figures_dir: Path | None = None, force: bool = False,
        artifacts_dir: Path | None = None, jobs: int | None = None) -> list[str]:
    """Runs (or skips) every stage of a preset.

    Args:
      preset: preset name.
      runs_dir: where executed notebooks go (default ``runs/<preset>``).
      figures_dir: where figures go (default ``figures/<preset>``).
      force: rerun cached stages too.
      artifacts_dir: datasets, checkpoints, results (default
        ``artifacts/<preset>``, or ``$CMTOUCH_HOME/<preset>``).
      jobs: the CPU budget (default ``$CMTOUCH_JOBS``, else ``os.cpu_count()``); 1 runs one stage at a
        time, in the preset's order.

    Returns:
      The names of the stages that were executed (not skipped), in the preset's order.

    Raises:
      PipelineError: a bad preset, a failing cell (with the executed
        notebook's path), or a failed write (naming the path).
    """
    from cmtouch.locks import DirectoryLock

    budget = default_jobs() if jobs is None else check_jobs(jobs)
    ctx = make_context(preset, runs_dir, figures_dir, artifacts_dir)
    stages = load_preset(preset)  # a bad preset is refused before anything is created
    _writable(ctx.records, "the stage records directory")
    # One pipeline at a time in a runs directory (a second `make reproduce` is told the holder's pid).
    with DirectoryLock(ctx.runs_dir, name=".pipeline.lock", what="pipeline run"):
        return _run_locked(ctx, stages, force, budget)


def _run_locked(ctx: Context, stages: list[Stage], force: bool, budget: int = 1) -> list[str]:
    preset = ctx.preset
    plans = plan(ctx, stages, force)
    _writable(ctx.figures_dir, "the figures directory")
    for d in (ctx.runs_dir, ctx.records):
        remove_stale_temps(d)  # left by a pipeline killed mid-write
    remove_kernel_sockets()  # left by a pipeline killed with SIGKILL

    def label(number: int) -> str:
        return f"[{preset} {number}/{len(plans)}]"

    executed = []
    if budget == 1:
        for number, p in enumerate(plans, 1):
            if p.cached:
                print(f"{label(number)} {p.stage.name}: cached, skipped")
                continue
            execute_stage(ctx, p, label(number))
            executed.append(p.stage.name)
    else:
        for number, p in enumerate(plans, 1):
            if p.cached:
                print(f"{label(number)} {p.stage.name}: cached, skipped")
        if not all(p.cached for p in plans):
            say(f"[{preset}] {budget} cores: stages run side by side where their needs and cores allow "
                "(--jobs 1: one at a time)")
        demands = {p.stage.name: cpu_demand(p.stage.parameters, notebook_defaults(ctx.notebooks / p.stage.notebook),
                                            budget) for p in plans}
        windows = Windows({p.stage.name: frozenset(p.listed) for p in plans})
        executed = run_schedule(plans, budget, demands,
                                lambda p, number: execute_stage(ctx, p, label(number), windows), label)
    if executed or not (ctx.figures_dir / "notebooks" / "index.md").is_file():
        # The readable record: the executed notebooks, cleaned, under figures/<preset>/notebooks/.
        from cmtouch.report.notebook_record import export_record

        export_record(preset, ctx.runs_dir, ctx.figures_dir / "notebooks")
        print(f"[{preset}] executed notebooks → {ctx.figures_dir / 'notebooks'}")
    return executed


def rerun_into(preset: str, work: Path) -> str | None:
    """Runs ``preset`` into ``work/runs``, ``work/figures`` and ``work/artifacts`` for ``make verify``
    (a :data:`cmtouch.report.verify.Rerun`); SIGINT and SIGTERM end it as they end :func:`main`.

    Returns:
      None when it finished, else why not, in one line: a bad preset, a failing stage, a failed record
      write, another pipeline writing ``work/runs``.
    """
    from cmtouch.locks import LockedError

    try:
        with interruptible():
            run(preset, runs_dir=work / "runs", figures_dir=work / "figures", artifacts_dir=work / "artifacts")
    except (PipelineError, LockedError) as err:
        return str(err)
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cmtouch.pipeline", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", help=f"one of: {', '.join(available_presets())}")
    parser.add_argument("--runs-dir", type=Path)
    parser.add_argument("--figures-dir", type=Path)
    parser.add_argument("--artifacts-dir", type=Path)
    parser.add_argument("--force", action="store_true", help="rerun cached stages")
    parser.add_argument("--jobs", metavar="N",
                        help=f"CPU cores for stages that run side by side (default ${JOBS_ENV}, else all: "
                             f"{os.cpu_count()}); 1: one stage at a time")
    parser.add_argument("--dry-run", action="store_true",
                        help="list each stage as cached or 'would run: <why>'; start no kernel, write nothing")
    args = parser.parse_args(argv)
    from cmtouch.locks import LockedError

    try:
        with interruptible():
            return _main(args)
    except LockedError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # a signal after the run's own handling (during the clean-up)
        print(_INTERRUPTED_LINE, file=sys.stderr)
        return exit_status()


def _main(args: argparse.Namespace) -> int:
    try:
        if args.dry_run:
            dry_run(args.preset, args.runs_dir, args.figures_dir, args.force, args.artifacts_dir)
        else:
            jobs = check_jobs(args.jobs) if args.jobs is not None else None
            run(args.preset, args.runs_dir, args.figures_dir, args.force, args.artifacts_dir, jobs)
    except PipelineError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except OSError as err:
        print(f"error: {os_error_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(_INTERRUPTED_LINE, file=sys.stderr)
        return exit_status()
    return 0
