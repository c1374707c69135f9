"""Loader milliseconds a step: the old batch path against the reused-buffer path, in memory and from the frame cache.

Paths (the same batches, bit for bit; ``tests/test_train_streaming.py``):
  old        ``EpisodeBatches.batch``: fancy indexing and ``np.stack`` into new arrays (and, where CUDA is
             available, the second copy into pinned memory that the prefetch thread used to make).
  new-ram    ``EpisodeBatches.fill``: each window copied straight into reused (pinned where CUDA is) buffers.
  new-cache  the same from the frame cache on disk (``cmtouch.data.framecache``; ``pread`` into the buffers).
             The cache was just written, so its pages are in the page cache: a warm read, as every step after
             the first pass over a dataset that fits the page cache; a colder one is the disk's speed.

The paths run interleaved step by step, so background load hits them alike. Settings: "paper" = 16 × 200
with all 200 vision steps, "small" = the small preset's 8 × 50 with 10. Then the prefetch depth: the
consumer's wait for a batch per step at depths 0, 1, 2 and 4, with the model step stood in for by a sleep
of ``--step-ms`` (default: twice the new-cache fill time).

Usage:
  python benchmarks/loader.py [--steps 30] [--episodes 32] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

SETTINGS: dict[str, tuple[int, int, int]] = {"paper": (16, 200, 200), "small": (8, 50, 10)}  # name → (B, T, K)
DEPTHS = (0, 1, 2, 4)


def sources(episodes: list[dict[str, Any]], cache_dir: Path, setting: tuple[int, int, int]) -> dict[str, Any]:
    """The setting's batch sources: in memory and from a frame cache of the same episodes."""
    from cmtouch.data.framecache import FrameCache, build_frame_cache
    from cmtouch.train import EpisodeBatches, PretrainConfig

    B, T, K = setting
    final = cache_dir / "frames-bench"
    if not final.exists():
        build_frame_cache(episodes, final)
    cached = FrameCache(final).episodes()
    config = PretrainConfig(batch_size=B, seq_len=T, vision_steps=K)
    return {"ram": EpisodeBatches(episodes, config), "cache": EpisodeBatches(cached, config)}


def time_paths(src: dict[str, Any], steps: int, pin: bool) -> dict[str, float]:
    """Median ms a step of each path, interleaved step by step (3 warm-up steps first)."""
    from cmtouch.train.batches import BatchBuffers

    buffers = {name: BatchBuffers(s, pin) for name, s in src.items()}

    def old(s: int) -> None:
        b = src["ram"].batch(s)
        if pin:
            b.touch.pin_memory(), b.frames.pin_memory()

    paths = {"old": old, "new-ram": lambda s: src["ram"].fill(s, buffers["ram"]),
             "new-cache": lambda s: src["cache"].fill(s, buffers["cache"])}
    times: dict[str, list[float]] = {name: [] for name in paths}
    for step in range(steps + 3):
        for name, run in paths.items():
            t0 = time.perf_counter()
            run(step)
            if step >= 3:
                times[name].append(time.perf_counter() - t0)
    return {name: 1000 * statistics.median(t) for name, t in times.items()}


def time_depths(source: Any, steps: int, step_ms: float, pin: bool) -> dict[int, float]:
    """Median ms the consumer waits for a batch per step at each prefetch depth, with a sleep as its step."""
    from cmtouch.train import prefetched

    out = {}
    for depth in DEPTHS:
        waits, t0 = [], time.perf_counter()
        for step, _ in prefetched(source, 0, steps + 2, depth, pin):
            if step >= 3:
                waits.append(time.perf_counter() - t0)
            time.sleep(step_ms / 1000)
            t0 = time.perf_counter()
        out[depth] = 1000 * statistics.median(waits)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=30, help="timed steps per path (after 3 warm-up steps)")
    p.add_argument("--episodes", type=int, default=32, help="synthetic episodes of 200 steps in the pool")
    p.add_argument("--step-ms", type=float, default=None, help="the model step the depth test stands in for")
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args()

    import torch

    from cmtouch.data.manifest import machine_info
    from cmtouch.data.synthetic import synthetic_paired_episodes

    pin = torch.cuda.is_available()
    record: dict[str, Any] = {"machine": machine_info(), "cpu_count": os.cpu_count(), "load_before": os.getloadavg(),
                              "torch_threads": torch.get_num_threads(), "pinned": pin, "steps": args.steps,
                              "episodes": args.episodes, "settings": {}}
    print(f"{record['machine']['cpu_model']}, {os.cpu_count()} CPUs, load {record['load_before']}, pinned={pin}")
    episodes = synthetic_paired_episodes(args.episodes, 200, seed=0)
    with tempfile.TemporaryDirectory(prefix="cmtouch-loader-") as tmp:
        for name, setting in SETTINGS.items():
            src = sources(episodes, Path(tmp), setting)
            ms = time_paths(src, args.steps, pin)
            step_ms = args.step_ms if args.step_ms is not None else 2 * ms["new-cache"]
            waits = time_depths(src["cache"], args.steps, step_ms, pin)
            row = {"B_T_K": setting, "ms_per_step": ms, "old_over_new_ram": ms["old"] / ms["new-ram"],
                   "old_over_new_cache": ms["old"] / ms["new-cache"], "depth_step_ms": step_ms,
                   "wait_ms_by_depth": waits}
            record["settings"][name] = row
            print(f"{name} {setting}: " + ", ".join(f"{k} {v:.2f} ms" for k, v in ms.items())
                  + f"; old/new-ram {row['old_over_new_ram']:.2f}×, old/new-cache {row['old_over_new_cache']:.2f}×; "
                  f"wait a step at depth 0/1/2/4 with a {step_ms:.1f} ms step: "
                  + "/".join(f"{w:.2f}" for w in waits.values()) + " ms", flush=True)
    record["load_after"] = os.getloadavg()
    print(f"load after: {record['load_after']}")
    if args.json:
        from cmtouch.files import atomic_write_json

        atomic_write_json(args.json, record)


if __name__ == "__main__":
    main()
