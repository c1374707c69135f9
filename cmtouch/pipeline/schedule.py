"""Running independent stages side by side: a scheduler over the stages' ``needs`` under a CPU budget.

A stage's CPU demand comes from its parameters (the preset's, else the notebook's defaults):
``workers`` processes (1 if absent) × ``num_threads`` torch threads each, where ``num_threads`` 0
is torch's default, every core; a notebook without a ``num_threads`` parameter runs one thread per
process (the environment, collection, scaling and report notebooks set one thread themselves or
run no torch work); a stage asks for at most the whole budget. The budget is ``--jobs`` /
``CMTOUCH_JOBS``, else ``os.cpu_count()``. A stage starts when every stage it needs has succeeded
(or is cached), no stage that writes one of its outputs differently is running or still due before
it, and its demand fits beside the running stages' (or nothing runs). With a budget of 1 the
pipeline runs the stages one by one in the preset's order, in the main thread, as without the
scheduler.

Stages run in threads of the pipeline's process: each stage's papermill client talks to its own
kernel (nbclient runs one event loop per thread; the kernel's working directory is passed to it,
not set with ``chdir``, which is the process's); a stage's kernel is stopped by its own thread
(:func:`cmtouch.pipeline.kernels.stop_kernels`), and an interrupt kills every kernel.

A failing stage stops new starts; the running ones finish and keep their records (their work is
not wasted: collection and pretraining take hours), then the failure is raised as without the
scheduler. An interrupt (SIGINT, SIGTERM) kills every running kernel, as it kills the one kernel of
a sequential run.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

from cmtouch.pipeline.kernels import stop_kernels
from cmtouch.pipeline.plan import StagePlan
from cmtouch.pipeline.stage import PipelineError

#: The environment variable of the CPU budget (``make reproduce JOBS=N`` sets it).
JOBS_ENV = "CMTOUCH_JOBS"


def say(line: str, file: Any = None) -> None:
    """Prints one progress line in one write: lines of stages that run side by side never mix."""
    file = sys.stdout if file is None else file
    file.write(line + "\n")
    file.flush()


def default_jobs() -> int:
    """The CPU budget: ``$CMTOUCH_JOBS``, else ``os.cpu_count()``.

    Raises:
      PipelineError: ``CMTOUCH_JOBS`` is not a whole number ≥ 1.
    """
    raw = os.environ.get(JOBS_ENV, "").strip()
    if not raw:
        return os.cpu_count() or 1
    return check_jobs(raw, JOBS_ENV)


def check_jobs(value: Any, what: str = "--jobs") -> int:
    """``value`` as a CPU budget (a whole number ≥ 1), or a one-line error naming ``what``."""
    try:
        jobs = int(value)
    except (TypeError, ValueError):
        jobs = 0
    if jobs < 1 or str(value).strip() != str(jobs):
        raise PipelineError(f"{what} must be a whole number of cores ≥ 1, got {value!r}")
    return jobs


def cpu_demand(parameters: dict[str, Any], defaults: dict[str, Any], budget: int) -> int:
    """The cores a stage keeps busy: ``workers`` × ``num_threads`` (0: all; no such parameter: 1), at most ``budget``."""
    def whole(name: str) -> int:
        value = parameters.get(name, defaults.get(name))
        return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else 0

    declares_threads = "num_threads" in parameters or "num_threads" in defaults
    threads = (whole("num_threads") or budget) if declares_threads else 1  # 0: torch's default, a thread per core
    return max(1, min(budget, max(whole("workers"), 1) * threads))


def write_conflicts(plans: list[StagePlan]) -> dict[str, set[str]]:
    """Stage → the other stages to run whose records list one of its outputs with other contents.

    Two such stages never run side by side, and the one earlier in the preset runs first, so the file
    ends as a sequential run leaves it. Outputs that two records list with the same contents (a shared
    cache of deterministic features, a figure both draw alike) are written atomically by both and do
    not keep them apart. A stage without a record (never run) lists nothing: its outputs are known
    after its first run.
    """
    out: dict[str, set[str]] = {p.stage.name: set() for p in plans}
    todo = [p for p in plans if not p.cached]
    for i, a in enumerate(todo):
        for b in todo[i + 1:]:
            if any(b.listed.get(key, digest) != digest for key, digest in a.listed.items()):
                out[a.stage.name].add(b.stage.name)
                out[b.stage.name].add(a.stage.name)
    return out


@dataclass
class Windows:
    """When each stage of this run started and finished (ns), and the outputs its last record listed: which
    stages may have written a file that changed while a stage ran (see :meth:`others`)."""

    listed: dict[str, frozenset[str]]
    spans: dict[str, tuple[int, int | None]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def begin(self, name: str) -> None:
        with self.lock:
            self.spans[name] = (time.time_ns(), None)

    def end(self, name: str) -> None:
        with self.lock:
            self.spans[name] = (self.spans[name][0], time.time_ns())

    def others(self, name: str) -> list[tuple[int, int | None, frozenset[str]]]:
        """(start, end or None while running, listed outputs) of every other stage that ran in this run."""
        with self.lock:
            return [(start, end, self.listed.get(other, frozenset()))
                    for other, (start, end) in self.spans.items() if other != name]


def run_schedule(plans: list[StagePlan], budget: int, demands: dict[str, int],
                 execute: Callable[[StagePlan, int], None], label: Callable[[int], str]) -> list[str]:
    """Runs the plans that are not cached under ``budget`` cores (see the module's docstring).

    Args:
      plans: every stage of the preset, in its order (cached ones count as finished).
      budget: cores.
      demands: stage → cores (:func:`cpu_demand`).
      execute: runs one plan (given its number in the preset, from 1) and writes its record.
      label: the progress prefix of a stage number (``[preset i/n]``).

    Returns:
      The names of the stages executed, in the preset's order.

    Raises:
      The first failing stage's exception, after the running stages finished; ``KeyboardInterrupt``
      after killing every kernel.
    """
    number = {p.stage.name: i for i, p in enumerate(plans, 1)}
    done = {p.stage.name for p in plans if p.cached}
    # The preset's order, not the longest first: the preset lists a stage after what it needs and the
    # long stages (collection, pretraining) first, it gives the same interleaving on every run, and a
    # record's earlier `seconds` is stale exactly when its stage reruns (parameters or library changed).
    pending = [p for p in plans if not p.cached]
    conflicts = write_conflicts(plans)
    running: dict[Future[None], StagePlan] = {}
    executed: list[str] = []
    failure: BaseException | None = None

    def ready(p: StagePlan, used: int) -> bool:
        name = p.stage.name
        if not all(n in done for n in p.stage.needs):
            return False
        if any(q.stage.name in conflicts[name] for q in running.values()):
            return False
        if any(q.stage.name in conflicts[name] and number[q.stage.name] < number[name] for q in pending):
            return False
        return not running or used + demands[name] <= budget

    pool = ThreadPoolExecutor(max_workers=max(1, len(pending)), thread_name_prefix="stage")
    try:
        while pending or running:
            if failure is None:
                for p in list(pending):
                    used = sum(demands[q.stage.name] for q in running.values())
                    if ready(p, used):
                        pending.remove(p)
                        running[pool.submit(execute, p, number[p.stage.name])] = p
            if not running:
                if failure is None:  # cannot happen: needs name earlier stages, conflicts order by the preset
                    raise PipelineError(f"no stage can start: {', '.join(p.stage.name for p in pending)}")
                break
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                p = running.pop(future)
                err = future.exception()
                if err is None:
                    done.add(p.stage.name)
                    executed.append(p.stage.name)
                elif failure is None:
                    failure = err
                    if running:
                        say(f"{label(number[p.stage.name])} {p.stage.name}: failed; starting nothing more, "
                            f"waiting for {', '.join(q.stage.name for q in running.values())} to finish "
                            "(Ctrl-C kills them)", sys.stderr)
    except BaseException:  # KeyboardInterrupt (SIGINT / SIGTERM): every stage's kernel dies
        # The stage threads' clients then find their kernels dead: the run ends in its one line, not in
        # papermill's "kernel died" messages.
        quiet = logging.getLogger("papermill")
        disabled, quiet.disabled = quiet.disabled, True
        try:
            while running:  # again each second: a kernel may have started as the signal came
                stop_kernels(every_thread=True)
                finished, _ = wait(running, timeout=1.0)
                for future in finished:
                    running.pop(future)
            pool.shutdown(wait=True, cancel_futures=True)
        finally:
            quiet.disabled = disabled
        raise
    pool.shutdown(wait=True)
    if failure is not None:
        raise failure
    return sorted(executed, key=number.__getitem__)


def waves(plans: list[StagePlan]) -> list[list[str]]:
    """The stages that would run, grouped by how many of them each waits for in a chain (budget aside):
    a wave's stages may run side by side once the waves before it finished."""
    depth: dict[str, int] = {}
    out: list[list[str]] = []
    for p in plans:
        if p.cached:
            continue
        d = 1 + max((depth[n] for n in p.stage.needs if n in depth), default=-1)
        depth[p.stage.name] = d
        while len(out) <= d:
            out.append([])
        out[d].append(p.stage.name)
    return out
