"""Samples the CPU seconds of every Jupyter kernel's process tree while a pipeline runs (for before_after.py).

Every ``--every`` seconds, for each ``ipykernel_launcher`` process, appends one CSV row
``time, pid, start (clock ticks since boot), cpu seconds`` where the CPU seconds are the sum over the
kernel's live process tree of user + system time of each process and of its reaped children: a stage's
worker processes are counted while they live and, once reaped, in their parent's children's times, so
nothing is counted twice. A stage's CPU seconds are its kernel's last row (``before_after.stage_cpu``
matches kernels to stage records by their first and last sample times; the start tick is kept for a reader).
Start it before the stage you want, stop it with a signal.

  python benchmarks/stage_cpu.py OUT.csv &
"""

from __future__ import annotations

import argparse
import os
import time

HZ = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> tuple[int, float, int] | None:
    """(parent pid, own + reaped children's CPU seconds, start tick) of ``pid``; None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            s = f.read()
    except OSError:
        return None
    rest = s[s.rindex(")") + 2:].split()  # the command name may hold spaces and parentheses
    user, system, child_user, child_system = (int(x) for x in rest[11:15])
    return int(rest[1]), (user + system + child_user + child_system) / HZ, int(rest[19])


def sample() -> list[tuple[int, int, float]]:
    """(kernel pid, its start tick, its process tree's CPU seconds) of every kernel now."""
    procs = {int(d): st for d in os.listdir("/proc") if d.isdigit() and (st := _stat(int(d))) is not None}
    children: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in procs.items():
        children.setdefault(ppid, []).append(pid)
    out = []
    for pid in procs:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if b"ipykernel_launcher" not in f.read():
                    continue
        except OSError:
            continue
        total, stack = 0.0, [pid]
        while stack:
            p = stack.pop()
            if p in procs:
                total += procs[p][1]
                stack += children.get(p, [])
        out.append((pid, procs[pid][2], total))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", help="the CSV to append to")
    p.add_argument("--every", type=float, default=5.0, help="seconds between samples")
    args = p.parse_args(argv)
    while True:
        now = time.time()
        with open(args.out, "a") as f:
            f.writelines(f"{now:.1f},{pid},{start},{cpu:.2f}\n" for pid, start, cpu in sample())
        time.sleep(args.every)


if __name__ == "__main__":
    raise SystemExit(main())
