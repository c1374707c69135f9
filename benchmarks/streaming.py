"""Pretraining from a dataset larger than memory: peak RSS, the loader's rate and the step rate, from disk.

Writes a synthetic dataset of ``--gb`` GB of decoded frames as TFRecord shards (manifest-less, the
file-name rules; 8 distinct episodes of 200 steps, repeated under new episode indices), then, in order:
builds its frame cache (``cmtouch.train.cached_train_episodes``, timed), pretrains ``--steps`` steps from
the directory through ``cmtouch.train.pretrain`` (the trainer's own path: frame cache, ``EpisodeBatches``,
the prefetch ring), and times the loader alone (``EpisodeBatches.fill`` from the cache) for
``--loader-steps`` steps. A thread samples ``/proc/self/status`` every 0.1 s for the resident set, split
into anonymous memory (what the process itself holds) and file-backed pages; ``VmHWM`` and
``getrusage`` give the process's peak. Needs about 2 × ``--gb`` of free disk under ``--work`` (shards +
cache); everything written there is removed at the end unless ``--keep``.

Usage (one command; writes the JSON record to the path given):
  python benchmarks/streaming.py --gb 30 --work /path/on/a/big/disk --json streaming-30gb.json
  python benchmarks/streaming.py --gb 0.2 --batch 4 --seq-len 50 --vision-steps 10 --json small.json
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

EPISODE_STEPS = 200
FRAME_BYTES = 64 * 64 * 3
PER_SHARD = 100  # episodes a shard (~250 MB)


def status() -> dict[str, int]:
    """``/proc/self/status``'s memory lines in bytes (VmRSS, RssAnon, RssFile, VmHWM)."""
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "RssAnon", "RssFile", "VmHWM"):
                out[key] = int(value.split()[0]) * 1024
    return out


class PeakSampler:
    """Samples :func:`status` every ``every`` seconds in a thread; ``phase(name)`` starts a new peak record."""

    def __init__(self, every: float = 0.1) -> None:
        self.every, self.name = every, "start"
        self.peaks: dict[str, dict[str, int]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def phase(self, name: str) -> None:
        self.name = name

    def _run(self) -> None:
        while not self._stop.is_set():
            now, peak = status(), self.peaks.setdefault(self.name, {})
            for k in ("VmRSS", "RssAnon", "RssFile"):
                peak[k] = max(peak.get(k, 0), now[k])
            self._stop.wait(self.every)

    def stop(self) -> dict[str, dict[str, int]]:
        self._stop.set()
        self._thread.join()
        return self.peaks


def write_dataset(data: Path, gb: float, seed: int) -> int:
    """Writes shards holding ``gb`` GB of frames; returns the number of episodes."""
    from cmtouch.data.synthetic import synthetic_paired_episodes
    from cmtouch.data.tfrecord import write_episodes

    n = max(2, round(gb * 1e9 / (EPISODE_STEPS * FRAME_BYTES)))
    pool = synthetic_paired_episodes(8, EPISODE_STEPS, seed)

    def episodes(first: int, last: int) -> Iterator[dict[str, Any]]:
        for i in range(first, last):
            yield {**pool[i % len(pool)], "episode_index": i}

    data.mkdir(parents=True)
    for shard, first in enumerate(range(0, n, PER_SHARD)):
        write_episodes(data / f"shard-{shard:05d}.tfrecord", episodes(first, min(n, first + PER_SHARD)))
    return n


def step_seconds(run_dir: Path) -> list[float]:
    """Seconds of each step after the first, from the run's loss.csv (cumulative seconds per step)."""
    from cmtouch.train import read_loss_csv

    seconds = [sec for _, _, sec in read_loss_csv(run_dir / "loss.csv")]
    return [b - a for a, b in zip(seconds, seconds[1:])]


def measure(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    """The benchmark in ``work``: write, cache, pretrain, loader; times and memory peaks."""
    from cmtouch.train import EpisodeBatches, PretrainConfig, cached_train_episodes, pretrain
    from cmtouch.train.batches import BatchBuffers

    sampler, record = PeakSampler(), dict[str, Any]()
    t0 = time.perf_counter()
    sampler.phase("write")
    record["episodes"] = write_dataset(work / "data", args.gb, args.seed)
    record["write_s"] = time.perf_counter() - t0
    config = PretrainConfig(objective=args.objective, out_dir=str(work / "run"), steps=args.steps,
                            data_dir=str(work / "data"), batch_size=args.batch, seq_len=args.seq_len,
                            vision_steps=args.vision_steps, ckpt_every=0, device=args.device, seed=args.seed)
    sampler.phase("cache build")
    t0 = time.perf_counter()
    episodes = cached_train_episodes(config.data_dir, work / "data" / ".frame-cache", verify=not args.no_verify)
    record["cache_build_s"] = time.perf_counter() - t0
    sampler.phase("pretrain")
    t0 = time.perf_counter()
    pretrain(config, progress=False, verify=not args.no_verify)
    record["pretrain_s"] = time.perf_counter() - t0
    steps = step_seconds(work / "run")
    record["step_ms_median"] = 1000 * statistics.median(steps) if steps else None
    sampler.phase("loader")
    source = EpisodeBatches(episodes, config)
    buffers, times = BatchBuffers(source, pin=False), []
    for s in range(args.loader_steps):
        t = time.perf_counter()
        source.fill(10_000 + s, buffers)  # steps the run did not draw: pages not read yet unless by chance
        times.append(time.perf_counter() - t)
    record["loader_ms_median"] = 1000 * statistics.median(times)
    record["loader_over_step"] = (record["loader_ms_median"] / record["step_ms_median"]
                                  if record["step_ms_median"] else None)
    record["memory_peaks_bytes"] = sampler.stop()
    record["VmHWM_bytes"] = status()["VmHWM"]
    record["ru_maxrss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return record


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gb", type=float, required=True, help="GB of decoded frames in the synthetic dataset")
    p.add_argument("--json", type=Path, required=True, help="where the JSON record goes")
    p.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()),
                   help="a directory with 2 × --gb free; a subdirectory is written there and removed")
    p.add_argument("--steps", type=int, default=5, help="pretraining steps")
    p.add_argument("--loader-steps", type=int, default=20, help="batches the loader alone assembles")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--seq-len", type=int, default=200)
    p.add_argument("--vision-steps", type=int, default=0, help="K (0: all T, the paper)")
    p.add_argument("--objective", default="cmc")
    p.add_argument("--device", default="auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-verify", action="store_true", help="skip hashing the shards (the trainer's --no-verify)")
    p.add_argument("--keep", action="store_true", help="keep the dataset, cache and run")
    args = p.parse_args()

    from cmtouch.data.manifest import machine_info
    from cmtouch.files import atomic_write_json

    args.work.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(args.work).free
    if free < 2.1 * args.gb * 1e9:
        raise SystemExit(f"streaming: {args.work} has {free / 1e9:.1f} GB free; --gb {args.gb} needs "
                         f"{2.1 * args.gb:.1f} GB (shards + frame cache); pass --work on a larger disk")
    work = Path(tempfile.mkdtemp(prefix="cmtouch-streaming-", dir=args.work))
    record: dict[str, Any] = {"gb": args.gb, "args": {k: str(v) for k, v in vars(args).items()},
                              "machine": machine_info(), "cpu_count": os.cpu_count(), "load_before": os.getloadavg(),
                              "mem_total_bytes": os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")}
    try:
        record.update(measure(args, work))
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    record["load_after"] = os.getloadavg()
    atomic_write_json(args.json, record)
    peaks = record["memory_peaks_bytes"]
    print(f"{args.gb} GB of frames ({record['episodes']} episodes): cache built in {record['cache_build_s']:.1f} s; "
          f"step {record['step_ms_median']:.0f} ms, loader {record['loader_ms_median']:.1f} ms "
          f"({record['loader_over_step']:.3f} of a step); peak RSS {record['VmHWM_bytes'] / 1e9:.2f} GB (VmHWM), "
          f"anonymous {max(v['RssAnon'] for v in peaks.values()) / 1e9:.2f} GB; load {record['load_before']} → "
          f"{record['load_after']}; {args.json}")


if __name__ == "__main__":
    main()
