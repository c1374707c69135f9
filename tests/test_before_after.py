"""benchmarks/before_after.py's pure parts: the schedule simulation, the stage CPU matching, the kernel sampler."""

from __future__ import annotations

import json
import os
from pathlib import Path

from benchmark_module import load_benchmark

BA = load_benchmark("before_after")
CPU = load_benchmark("stage_cpu")


def test_the_simulated_schedule_follows_needs_cores_and_order():
    Job = BA.Job
    # Two one-core stages side by side on two cores; a two-core stage waits until both cores are free.
    assert BA.simulate([Job("a", 10, 1, ()), Job("b", 4, 1, ()), Job("c", 3, 2, ())], 2) == 13
    # A stage waits for its needs; "x-*" needs every stage named x-…; later stages fill a free core in order.
    jobs = [Job("x-1", 5, 1, ()), Job("x-2", 7, 1, ()), Job("t", 1, 1, ("x-*",)), Job("u", 2, 1, ("x-1",))]
    assert BA.simulate(jobs, 2) == 8  # u runs 5–7 beside x-2, t 7–8
    # One core: everything in a row; a stage wider than the budget still runs (alone).
    assert BA.simulate([Job("a", 2, 1, ()), Job("b", 3, 4, ())], 1) == 5


def test_a_stage_gets_the_cpu_of_the_kernel_that_started_with_it(tmp_path: Path):
    runs = tmp_path / "runs"
    (runs / ".stages").mkdir(parents=True)
    for name, end, seconds in (("s1", 200.0, 100.0), ("s2", 400.0, 150.0)):
        (runs / ".stages" / f"{name}.json").write_text(json.dumps({"finished": end, "seconds": seconds}))
    samples = tmp_path / "cpu.csv"
    # kernel 7 lives 101–199 (s1), kernel 9 251–399 (s2); the last sample of each is its stage's CPU.
    samples.write_text("101,7,0,5\n150,7,0,120\n199,7,0,180\n251,9,0,1\n399,9,0,290\n")
    records = BA.stage_records(runs)
    assert records["s1"] == {"seconds": 100.0, "end": 200.0, "start": 100.0}
    assert BA.stage_cpu(records, samples) == {"s1": 180.0, "s2": 290.0}


def test_the_sampler_reads_this_machines_process_table():
    rows = CPU.sample()  # no kernel need be running; each row it finds is well formed
    assert all(isinstance(pid, int) and cpu >= 0 for pid, _, cpu in rows)
    assert CPU._stat(os.getpid())[1] > 0  # this process has used CPU


def test_the_few_shot_phase_of_the_small_preset_today_and_before():
    names = ["03_few_shot-within", "03_few_shot-cross", "03_few_shot-unseen", "03_few_shot-pose", "04_tables",
             "05_radar_plots", "06_compute_curve"]
    records = {n: {"seconds": 10.0 * (i + 1), "start": 0.0, "end": 0.0} for i, n in enumerate(names)}
    cpu = {n: 100.0 + i for i, n in enumerate(names)}
    after, before = BA.fewshot_jobs("small", records, cpu)
    assert [j.name for j in after] == names == [j.name for j in before]
    assert {j.name: j.cores for j in after} == {**dict.fromkeys(names, 1), names[0]: 2, names[1]: 2}
    assert all(j.cores == 1 for j in before)
    # Within and cross ran in two processes: in one they take their CPU seconds; the rest keep their wall.
    assert [j.seconds for j in before] == [100.0, 101.0, 30.0, 40.0, 50.0, 60.0, 70.0]
    assert "03_few_shot-within" in after[2].needs and "02_pretraining-gen" in after[2].needs
