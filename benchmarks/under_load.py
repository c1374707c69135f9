"""Speed that survives a busy machine: each stage's work alone and beside synthetic load.

``python benchmarks/under_load.py [--quick] [--busy 2] [--out docs/under_load.md]``

Writes ``docs/under_load.md`` and ``docs/under_load.csv``. For each stage kind of the pipeline
(a pretraining step, frozen-feature few-shot fits, a feature-extraction pass, a collection episode
with frames) and each thread setting, a fresh process does a fixed amount of that stage's work, once
on the otherwise idle machine and once beside ``--busy`` processes that each spin one core
(``while True: pass``). A fresh process per measurement, because OpenMP reads its environment
(``OMP_NUM_THREADS``, ``OMP_WAIT_POLICY``) once, when torch loads.

The decision rule (written before the first run, docs/under_load.md repeats it):

* a setting's **slowdown** is its median seconds beside the load over its median seconds alone;
* its **fair slowdown** is what losing CPU share alone costs: a stage with ``t`` threads beside
  ``b`` busy processes on ``c`` cores gets ``min(t, c·t / (t + b))`` cores instead of ``min(t, c)``;
* a setting passes if its slowdown is ≤ 3× (the issue's limit, with two busy processes on 2 cores);
* each stage uses, among the settings that pass, the one with the lowest worse-of
  (alone seconds / best alone seconds, loaded seconds / best loaded seconds) — it loses least to
  the best choice in either situation; the pipeline's stages run alone under ``make reproduce``
  and beside other jobs on a shared CI machine.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 3.0  # the bound on a stage's slowdown beside two busy processes on 2 cores


@dataclasses.dataclass(frozen=True)
class Setting:
    """How a stage's process uses threads."""

    threads: int
    passive: bool  # OMP_WAIT_POLICY=PASSIVE: idle OpenMP threads sleep instead of spinning

    @property
    def name(self) -> str:
        return f"{self.threads} thread{'s' if self.threads > 1 else ''}" + (", passive wait" if self.passive else "")

    def env(self) -> dict[str, str]:
        env = {"OMP_NUM_THREADS": str(self.threads), "MKL_NUM_THREADS": str(self.threads),
               "LP_NUM_THREADS": str(self.threads), "MUJOCO_GL": "egl"}
        if self.passive:
            env["OMP_WAIT_POLICY"] = "PASSIVE"
        return env


SETTINGS = (Setting(1, False), Setting(2, False), Setting(2, True))


# ----------------------------------------------------------------------------
# The stages' work (run inside the measured process).


def _pretrain_work(quick: bool) -> Callable[[], None]:
    """One CM-GEN optimizer step at the small preset's shape (8 × 50, K = 10), precision auto."""
    import torch

    from cmtouch.data.synthetic import synthetic_paired_episodes
    from cmtouch.models.touch import Normalizer
    from cmtouch.train import CrossModalModel, EpisodeBatches, PretrainConfig, resolve_precision

    prec = resolve_precision("auto", torch.device("cpu"))
    cfg = PretrainConfig(objective="gen", batch_size=8, seq_len=50, vision_steps=4 if quick else 10,
                         precision=prec, device="cpu")
    source = EpisodeBatches(synthetic_paired_episodes(8, 50, seed=0), cfg)
    torch.manual_seed(0)
    model = CrossModalModel(cfg, Normalizer.from_arrays(source.touch))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    hb = source.batch(0)

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=prec == "bf16"):
            loss = model(hb.touch, hb.v_steps, hb.frames, torch.Generator().manual_seed(0))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return step


def _fewshot_work(quick: bool) -> Callable[[], None]:
    """Nine frozen-feature fits in one batched group (the small preset's recipe, 5 shots × 48 classes)."""
    import numpy as np

    from cmtouch.evaluate.fewshot import FewShotConfig, FrozenTask, fewshot_frozen_many

    rng = np.random.default_rng(0)
    classes, dim = 48, 256
    means = rng.normal(0.0, 1.0, (classes, dim)).astype(np.float32)

    def draw(k: int) -> tuple[Any, Any]:
        y = np.repeat(np.arange(classes), k)
        return (means[y] + rng.normal(0.0, 2.0, (y.size, dim))).astype(np.float32), y

    (xtr, ytr), (xte, yte) = draw(5), draw(10)
    config = FewShotConfig(steps=60 if quick else 300, lr=1e-3, batch_size=64, patience=3)
    tasks = [FrozenTask(xtr, ytr, xte, yte, classes, seed) for seed in range(9)]

    def fits() -> None:
        fewshot_frozen_many(tasks, config=config)
    return fits


def _extraction_work(quick: bool) -> Callable[[], None]:
    """One untrained touch-encoder pass over 96 episodes × 200 steps, every pooling (batch 64)."""
    import numpy as np
    import torch
    from torch import nn

    from cmtouch.evaluate.features import extract_poolings
    from cmtouch.models.touch import Normalizer, TouchEncoder

    inputs = np.random.default_rng(0).normal(size=(32 if quick else 96, 200, 64)).astype(np.float32)
    torch.manual_seed(0)
    encoder = nn.Sequential(Normalizer.identity(inputs.shape[-1]), TouchEncoder(inputs.shape[-1]))

    def run() -> None:
        extract_poolings(encoder, inputs, batch_size=64)
    return run


def _collection_work(quick: bool) -> Callable[[], None]:
    """A rigid-prop episode with 64 × 64 frames through the environment (``sim_throughput``'s loop)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import sim_throughput

    steps = 30 if quick else 100

    def episode() -> None:
        sim_throughput.env_loop(sim_throughput.CASES["rigid prop"], 1, steps, True)
    return episode


#: Stage key → the work of one repetition; the page names each by its work function's first docstring line.
STAGES: dict[str, Callable[[bool], Callable[[], None]]] = {
    "pretrain": _pretrain_work, "fewshot": _fewshot_work, "extraction": _extraction_work,
    "collection": _collection_work,
}


def worker(stage: str, threads: int, reps: int, quick: bool) -> list[float]:
    """Seconds of each of ``reps`` repetitions of a stage's work, after one warm-up (in this process)."""
    import torch

    from cmtouch.models.runtime import configure_cpu

    configure_cpu(threads)
    torch.set_num_interop_threads(1)
    work = STAGES[stage](quick)
    work()  # warm-up: first-call allocations and kernel selection
    seconds = []
    for _ in range(reps):
        start = time.perf_counter()
        work()
        seconds.append(time.perf_counter() - start)
    return seconds


# ----------------------------------------------------------------------------
# Measuring: a fresh process per (stage, setting, load).


def spin_processes(n: int) -> list[subprocess.Popen[bytes]]:
    """``n`` processes that each keep one core busy."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def measure_once(stage: str, setting: Setting, busy: int, reps: int, quick: bool) -> list[float]:
    """Seconds of each repetition in a fresh process, beside ``busy`` spinning processes."""
    env = {**os.environ, **setting.env(), "PYTHONPATH": str(ROOT)}
    if not setting.passive:
        env.pop("OMP_WAIT_POLICY", None)  # OpenMP's own default (`import cmtouch` in this process set PASSIVE)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", stage, "--threads", str(setting.threads),
           "--reps", str(reps)] + (["--quick"] if quick else [])
    spinners = spin_processes(busy)
    try:
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    finally:
        for p in spinners:
            p.kill()
            p.wait()
    if out.returncode != 0:
        raise RuntimeError(f"{stage} with {setting.name} failed:\n{out.stderr[-2000:]}")
    return [float(x) for x in json.loads(out.stdout.strip().splitlines()[-1])]


def fair_slowdown(threads: int, busy: int, cores: int) -> float:
    """How much slower a ``threads``-thread stage runs from losing CPU share alone, beside ``busy`` spinners."""
    alone = min(threads, cores)
    shared = min(threads, cores * threads / (threads + busy))
    return alone / shared


@dataclasses.dataclass(frozen=True)
class Row:
    """One stage under one setting, alone and beside the load."""

    stage: str
    setting: str
    threads: int
    passive: bool
    alone: float   # median seconds of one repetition
    loaded: float
    fair: float
    chosen: bool = False

    @property
    def slowdown(self) -> float:
        return self.loaded / self.alone


def choose(rows: Sequence[Row]) -> list[Row]:
    """The rule of the module docstring: per stage, the passing setting with the lowest worse-of regret."""
    out: list[Row] = []
    for stage in dict.fromkeys(r.stage for r in rows):
        group = [r for r in rows if r.stage == stage]
        best_alone, best_loaded = min(r.alone for r in group), min(r.loaded for r in group)
        passing = [r for r in group if r.slowdown <= LIMIT] or group
        pick = min(passing, key=lambda r: max(r.alone / best_alone, r.loaded / best_loaded))
        out += [dataclasses.replace(r, chosen=r is pick) for r in group]
    return out


def measure(stages: Sequence[str], busy: int, reps: int, quick: bool,
            progress: Callable[[str], None] = print) -> list[Row]:
    """Every stage × setting, alone then beside the load (interleaved per setting, so a drift hits both)."""
    cores = os.cpu_count() or 1
    rows = []
    for stage in stages:
        for setting in SETTINGS:
            alone = statistics.median(measure_once(stage, setting, 0, reps, quick))
            loaded = statistics.median(measure_once(stage, setting, busy, reps, quick))
            row = Row(stage, setting.name, setting.threads, setting.passive, alone, loaded,
                      fair_slowdown(setting.threads, busy, cores))
            progress(f"{stage:11s} {setting.name:24s} alone {alone:7.3f} s  loaded {loaded:7.3f} s  "
                     f"slowdown {row.slowdown:5.2f}x (fair {row.fair:.2f}x)")
            rows.append(row)
    return choose(rows)


# ----------------------------------------------------------------------------
# The page.


def page(rows: Sequence[Row], header: dict[str, str]) -> str:
    lines = ["# Speed beside a busy machine", "",
             "Written by `python benchmarks/under_load.py` (do not edit by hand). Each stage's work in a fresh "
             "process, alone and beside busy processes that each spin one core; the median of the repetitions. "
             "**Slowdown** = beside the load / alone, same setting; **fair** = what the lost CPU share alone "
             f"costs. A setting passes at ≤ {LIMIT:g}×; each stage's chosen setting (**bold**) is, among those "
             "that pass, the one that loses least to the best setting alone or loaded "
             "(the decision rule in the module's docstring, fixed before the first run).", ""]
    lines += [f"- {k}: {v}" for k, v in header.items()] + [""]
    lines += ["| stage | setting | alone (s) | beside the load (s) | slowdown | fair | passes |",
              "| --- | --- | ---: | ---: | ---: | ---: | --- |"]
    for r in rows:
        name = f"**{r.setting}**" if r.chosen else r.setting
        what = (STAGES[r.stage].__doc__ or r.stage).split("(")[0].strip().rstrip(".")
        lines.append(f"| {r.stage}: {what} | {name} | {r.alone:.3f} | {r.loaded:.3f} | {r.slowdown:.2f}× | {r.fair:.2f}× | "
                     f"{'yes' if r.slowdown <= LIMIT else 'no'} |")
    return "\n".join(lines) + "\n"


def write(rows: Sequence[Row], header: dict[str, str], md: Path, csv_path: Path) -> None:
    """Writes the page and its CSV atomically."""
    md.parent.mkdir(parents=True, exist_ok=True)
    tmp = md.with_suffix(".md.tmp")
    tmp.write_text(page(rows, header), encoding="utf-8")
    tmp.replace(md)
    tmp = csv_path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["stage", "setting", "threads", "passive", "alone_s", "loaded_s", "slowdown", "fair", "chosen"])
        for r in rows:
            w.writerow([r.stage, r.setting, r.threads, r.passive, f"{r.alone:.4f}", f"{r.loaded:.4f}",
                        f"{r.slowdown:.3f}", f"{r.fair:.3f}", r.chosen])
    tmp.replace(csv_path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller work per repetition (a check, not a measurement)")
    p.add_argument("--busy", type=int, default=2, help="spinning processes beside each loaded measurement")
    p.add_argument("--reps", type=int, default=3, help="timed repetitions per measurement (median)")
    p.add_argument("--stages", default=",".join(STAGES), help="comma-separated stage names")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "under_load.md")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker, args.threads, args.reps, args.quick)))
        return 0
    from cmtouch.data.manifest import machine_info

    stages = [s for s in args.stages.split(",") if s]
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        p.error(f"unknown stage(s) {unknown}; known: {list(STAGES)}")
    info = machine_info()
    header = {"CPU": f"{info['cpu_model']} ({os.cpu_count()} cores; flags {info['cpu_flags']})",
              "load before": " ".join(f"{x:.2f}" for x in os.getloadavg()),
              "busy processes beside the loaded runs": str(args.busy),
              "repetitions": f"{args.reps} (median), one warm-up each" + (", --quick sizes" if args.quick else "")}
    start = time.perf_counter()
    rows = measure(stages, args.busy, args.reps, args.quick)
    header["load after"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    header["took"] = f"{time.perf_counter() - start:.0f} s"
    write(rows, header, args.out, args.out.with_suffix(".csv"))
    print(f"wrote {args.out} and {args.out.with_suffix('.csv')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
