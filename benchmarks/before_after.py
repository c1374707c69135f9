"""Issue 19's before and after of the small preset on one machine, by stage rates (a lower bound on the before).

The issue asks for the small preset's wall time from a fresh clone before and after its changes on the
same machine. Two fresh-clone runs take 2 × 1.5–2.5 h of a 2-core machine, which one 180-min session
cannot hold, and nothing outlives a session (machines of one kind have differed 1.3–1.4× between
sessions, more than the effect). So this script measures the question in one session instead:

* **after**: a fresh-clone run of today's code (its stage records, ``runs/<preset>/.stages``, the
  executed notebooks' cell times, and each stage's CPU seconds from ``benchmarks/stage_cpu.py``, which
  samples the stage kernels' process trees while the run goes);
* **the levers**, before setting against after setting, interleaved in this process on this machine, on
  each stage's own work:

  - collection: 4× MSAA and 2 collection processes (``presets/small.yaml`` at c5e734c, the commit before
    the issue's first change) against no MSAA and 3 processes: the real collector on a few classes, at
    two sizes, so start-up cancels;
  - pretraining: one conv call against the CPU conv-call size (``PretrainConfig.conv_chunk``), at the
    precision the preset runs on this CPU (``benchmarks/conv_split.py``);
  - the few-shot schedule: c5e734c's (each few-shot stage one process, within alone) simulated with the
    pipeline's rule on the run's own stage times (a stage run in two processes takes its CPU seconds in
    one), against the same simulation of today's schedule, checked against the run's measured wall.

``before = after`` with each lever's part scaled by its ratio. Work the before also did and this leaves
out (features extracted once per pooling and again for identical weights, the compute curve's refits,
frozen fits one by one, host syncs in the objectives, the per-run loss plots) would only make it slower,
so the before is a lower bound and the speed-up it gives is one too.

Usage:
  python benchmarks/before_after.py --runs RUNS --cpu CPU_CSV --out docs/before_after   # .md and .csv
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

#: The collection settings before (c5e734c's preset: MuJoCo's default MSAA, 2 processes) and after.
COLLECT_BEFORE, COLLECT_AFTER = {"render_samples": 4, "workers": 2}, {"render_samples": 0, "workers": 3}
#: The few-shot phase: the stages from within on. At c5e734c each ran in one process (no ``workers``), in the
#: same order and with the same needs as today.
FEWSHOT_PHASE = ("03_", "04_", "05_", "06_")


# ----------------------------------------------------------------------------- the run


def stage_records(runs: Path) -> dict[str, dict[str, float]]:
    """Stage → {seconds, start, end} from the run's records."""
    out = {}
    for path in sorted((runs / ".stages").glob("*.json")):
        rec = json.loads(path.read_text())
        out[path.stem] = {"seconds": float(rec["seconds"]), "end": float(rec["finished"]),
                          "start": float(rec["finished"]) - float(rec["seconds"])}
    return out


def stage_cpu(records: dict[str, dict[str, float]], samples: Path) -> dict[str, float]:
    """Stage → CPU seconds of its kernel's process tree: the last sample of the kernel, seen within the stage's
    span, whose first and last samples are nearest the stage's start and end together (two stages that start
    together end apart, two that end together started apart)."""
    seen: dict[str, tuple[float, float, float]] = {}  # pid → (first seen, last seen, cpu at the last sample)
    with samples.open() as f:
        for row in csv.reader(f):
            t, pid, cpu = float(row[0]), row[1], float(row[3])
            seen[pid] = (seen.get(pid, (t, t, 0.0))[0], t, cpu)
    out = {}
    for name, rec in records.items():
        near = [(abs(first - rec["start"]) + abs(last - rec["end"]), cpu) for first, last, cpu in seen.values()
                if first >= rec["start"] - 10 and last <= rec["end"] + 10]
        if near:
            out[name] = min(near)[1]
    return out


def cell_seconds(notebook: Path, needle: str) -> float:
    """Papermill's duration of the code cells whose source contains ``needle``."""
    nb = json.loads(notebook.read_text())
    return sum(float(c.get("metadata", {}).get("papermill", {}).get("duration") or 0.0)
               for c in nb["cells"] if c["cell_type"] == "code" and needle in "".join(c["source"]))


# ----------------------------------------------------------------------------- the levers


def collection_seconds(dataset: str, settings: dict[str, int], classes: Sequence[int], per_class: int,
                       steps: int) -> float:
    """Wall seconds of a fresh collection with the real collector (the default policy, frames on)."""
    from cmtouch.collect.config import CollectConfig
    from cmtouch.collect.runner import collect

    config = CollectConfig(dataset=dataset, per_class=per_class, classes=tuple(classes), episode_steps=steps,
                           test_per_class=max(1, per_class // 3), **settings)
    with tempfile.TemporaryDirectory(prefix="cmtouch-before-after-") as d:
        t0 = time.perf_counter()
        collect(config, d, progress=False)
        return time.perf_counter() - t0


def collection_ratio(dataset: str, sizes: tuple[int, int], per_class: int, steps: int, repeats: int) -> dict[str, Any]:
    """Before / after seconds per episode at steady rate: (t(n) − t(n0)) / (n − n0) episodes, A/B interleaved.

    One untimed collection first builds what the first collection of a session builds (YCB collision parts
    under ``$CMTOUCH_CACHE``, compiled scenes), so no timed one pays for it."""
    n0, n = sizes
    collection_seconds(dataset, COLLECT_AFTER, range(1), 2, 2)
    best: dict[tuple[str, int], float] = {}
    for _ in range(repeats):
        for label, settings in (("before", COLLECT_BEFORE), ("after", COLLECT_AFTER)):
            for classes in (n0, n):
                sec = collection_seconds(dataset, settings, range(classes), per_class, steps)
                best[label, classes] = min(best.get((label, classes), float("inf")), sec)
    per_episode = {label: (best[label, n] - best[label, n0]) / ((n - n0) * per_class) for label in ("before", "after")}
    return {"key": f"collection, {dataset}", "lever": f"collection, {dataset}", "before": per_episode["before"], "after": per_episode["after"],
            "unit": "s an episode (steady rate)", "ratio": per_episode["before"] / per_episode["after"]}


def pretraining_ratios(steps: int) -> list[dict[str, Any]]:
    """One conv call against the CPU conv-call size, CMC (the vision encoder) and CM-GEN (the decoder)."""
    import conv_split

    out = []
    for objective in ("cmc", "gen"):
        rows = conv_split.measure(objective, [0, -1], steps, 3, (8, 50, 10), "auto")
        one, auto = rows[0]["sec_per_step"], rows[1]["sec_per_step"]
        out.append({"key": f"pretraining step, {objective}", "lever": f"pretraining step, {objective} ({rows[0]['precision']})",
                    "before": one, "after": auto,
                    "unit": "s a step", "ratio": one / auto})
    return out


# ----------------------------------------------------------------------------- the schedule


@dataclasses.dataclass(frozen=True)
class Job:
    name: str
    seconds: float
    cores: int
    needs: tuple[str, ...]


def simulate(jobs: Sequence[Job], budget: int) -> float:
    """Wall seconds of ``jobs`` under the pipeline's rule: in order, a stage starts when its needs are done
    and its cores fit beside the running ones (``cmtouch.pipeline.schedule``); ``*`` in a need is a prefix."""
    def done_with(need: str, done: set[str]) -> bool:
        names = [j.name for j in jobs if (j.name.startswith(need[:-1]) if need.endswith("*") else j.name == need)]
        return all(n in done for n in names)

    t, running, done, waiting = 0.0, [], set(), list(jobs)
    while waiting or running:
        started = True
        while started:
            started = False
            for j in waiting:
                free = budget - sum(r.cores for _, r in running)
                if all(done_with(n, done) for n in j.needs) and (j.cores <= free or not running):
                    running.append((t + j.seconds, j))
                    waiting.remove(j)
                    started = True
                    break
        end, job = min(running, key=lambda r: r[0])
        running.remove((end, job))
        t = end
        done.add(job.name)
    return t


def fewshot_jobs(preset: str, records: dict[str, dict[str, float]], cpu: dict[str, float]) -> tuple[list[Job], list[Job]]:
    """The few-shot phase's stages as today's preset runs them (its order, needs and cores, the run's wall
    times) and as c5e734c's ran them: one process each, a stage that ran in several taking its CPU seconds."""
    from cmtouch.pipeline import NOTEBOOKS, PRESETS
    from cmtouch.pipeline.notebook import notebook_defaults
    from cmtouch.pipeline.preset import preset_path, read_preset
    from cmtouch.pipeline.schedule import cpu_demand

    stages = [s for s in read_preset(preset_path(preset, PRESETS), NOTEBOOKS) if s.name.startswith(FEWSHOT_PHASE)]
    after = [Job(s.name, records[s.name]["seconds"],
                 cpu_demand(s.parameters, notebook_defaults(NOTEBOOKS / s.notebook), 2), tuple(s.needs)) for s in stages]
    before = [dataclasses.replace(j, cores=1, seconds=cpu[j.name] if j.cores > 1 else j.seconds) for j in after]
    return after, before


# ----------------------------------------------------------------------------- main


def _repo_relative(path: Path) -> str:
    """``path`` relative to the git checkout holding it (the page names no path of the writing machine)."""
    path = path.resolve()
    for parent in path.parents:
        if (parent / ".git").exists():
            return str(path.relative_to(parent))
    return path.name


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--runs", type=Path, required=True, help="runs/<preset> of a finished fresh-clone run")
    p.add_argument("--cpu", type=Path, required=True, help="benchmarks/stage_cpu.py's samples of that run")
    p.add_argument("--after-wall", type=float, required=True, help="the run's measured make reproduce seconds")
    p.add_argument("--out", type=Path, required=True, help="writes OUT.md and OUT.csv")
    p.add_argument("--note", default="", help="what else ran on the machine")
    p.add_argument("--quick", action="store_true", help="tiny sizes (a test of the script, not a measurement)")
    args = p.parse_args(argv)

    from cmtouch.data.manifest import machine_info
    from cmtouch.models.runtime import configure_cpu

    configure_cpu(1)
    t0, load0 = time.time(), os.getloadavg()
    records = stage_records(args.runs)
    cpu = stage_cpu(records, args.cpu)
    sizes, per_class, repeats = ((1, 2), 2, 1) if args.quick else ((3, 9), 6, 1)
    levers = [collection_ratio("props", sizes, per_class, 20 if args.quick else 200, repeats),
              collection_ratio("ycb", sizes, per_class, 20 if args.quick else 100, repeats),
              *pretraining_ratios(2 if args.quick else 20)]
    ratio = {row["key"]: row["ratio"] for row in levers}

    rows = []
    for name, rec in records.items():
        after = rec["seconds"]
        if name.startswith("01_collection-"):
            dataset = name.split("-", 1)[1]
            collect = cell_seconds(args.runs / f"{name}.ipynb", "collect(config")
            before = after + collect * (ratio[f"collection, {dataset}"] - 1)
            how = f"collect cell {collect:.0f} s × {ratio[f'collection, {dataset}']:.2f}"
        elif name.startswith("02_pretraining-"):
            key = "pretraining step, gen" if name.endswith("-gen") else "pretraining step, cmc"
            before, how = after * ratio[key], f"× {ratio[key]:.3f} ({key.split(', ')[1]} step)"
        else:
            before, how = after, "same work (few-shot: its schedule below)"
        rows.append({"stage": name, "after_s": round(after), "cpu_s": round(cpu[name]) if name in cpu else "",
                     "before_s": round(before), "how": how})

    after_jobs, before_jobs = fewshot_jobs(args.preset, records, cpu)
    first_fs = min(records[j.name]["start"] for j in after_jobs)
    fs_measured = max(records[j.name]["end"] for j in after_jobs) - first_fs
    fs_after, fs_before = simulate(after_jobs, 2), simulate(before_jobs, 2)
    upstream_after = first_fs - min(r["start"] for r in records.values())
    # Environment, collection and pretraining each take the whole budget, so they run one at a time, then and now.
    upstream_before = upstream_after + sum(r["before_s"] - r["after_s"] for r in rows
                                           if r["stage"].startswith(("00_", "01_", "02_")))
    before_total = upstream_before + fs_before
    after_total = upstream_after + fs_measured
    speedup = 1 - after_total / before_total

    info = machine_info()
    lines = [
        "# Issue 19: the small preset before and after, on one machine, by stage rates",
        "",
        "Written by `python benchmarks/before_after.py` (do not edit by hand); the method and what it leaves out:",
        "the script's docstring. **The before is a lower bound**: work the before also did and this leaves out",
        "would only add to it.",
        "",
        f"- **date**: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC",
        f"- **CPU**: {info.get('cpu_model') or '?'} ({os.cpu_count()} logical CPUs); flags: "
        f"{', '.join(f for f in ('avx2', 'avx512f', 'avx512_bf16', 'amx_bf16') if f in (info.get('cpu_flags') or '').split())}",
        f"- **the after run**: `{_repo_relative(args.runs)}` of its clone, `make reproduce` {args.after_wall:.0f} s wall; "
        f"{args.note}",
        f"- **load** before the lever measurements: {load0[0]:.2f}, after: {os.getloadavg()[0]:.2f}; they took "
        f"{time.time() - t0:.0f} s{' (--quick: not a measurement)' if args.quick else ''}",
        "",
        "## The levers, measured here (before setting / after setting)",
        "",
        "| lever | before | after | unit | before / after |",
        "| --- | ---: | ---: | --- | ---: |",
        *[f"| {r['lever']} | {r['before']:.4f} | {r['after']:.4f} | {r['unit']} | ×{r['ratio']:.3f} |" for r in levers],
        "",
        f"Collection: before = {COLLECT_BEFORE}, after = {COLLECT_AFTER}, the default policy, "
        f"{per_class} episodes a class, {sizes[0]} and {sizes[1]} classes (steady rate from the difference).",
        "",
        "## Stages (seconds)",
        "",
        "| stage | after (wall) | after (CPU) | before | how |",
        "| --- | ---: | ---: | ---: | --- |",
        *[f"| {r['stage']} | {r['after_s']} | {r['cpu_s']} | {r['before_s']} | {r['how']} |" for r in rows],
        "",
        "## The few-shot phase's schedule",
        "",
        f"- measured wall (within's start to the last stage's end): **{fs_measured:.0f} s**",
        f"- today's schedule simulated on the stage times: {fs_after:.0f} s (the check of the simulation)",
        f"- c5e734c's schedule (every stage one process; within and cross take their CPU seconds): **{fs_before:.0f} s**",
        "",
        "## Result",
        "",
        f"- after: {after_total:.0f} s = {after_total / 60:.1f} min (the stages' span in this run)",
        f"- before, at least: {before_total:.0f} s = {before_total / 60:.1f} min",
        f"- **the after is at least {100 * speedup:.0f} % faster** (before / after ≥ ×{before_total / after_total:.2f})",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text("\n".join(lines))
    with args.out.with_suffix(".csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["stage", "after_s", "cpu_s", "before_s", "how"])
        w.writeheader()
        w.writerows(rows)
        w.writerow({"stage": "few-shot phase (wall)", "after_s": round(fs_measured), "before_s": round(fs_before),
                    "how": f"simulated schedules; today's simulated {fs_after:.0f}"})
        w.writerow({"stage": "total (wall)", "after_s": round(after_total), "before_s": round(before_total),
                    "how": f"at least {100 * speedup:.1f} % faster"})
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
