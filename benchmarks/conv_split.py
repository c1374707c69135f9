"""Pretraining step time vs how many frames go into one conv call (A/B in one process).

The vision encoder (and CM-GEN's decoder) can run their conv stacks on
``conv_chunk`` frames at a time instead of all B·K in one call
(``VisionEncoder.conv_chunk``, ``Decoder.conv_chunk``; 0 = one call). Smaller
calls keep a block's activations in cache; whether that pays depends on the
CPU's caches and the load, so it is measured here, not assumed.

For each objective every split trains its own copy of the same initial model
on the same batches and pair generators; steps are interleaved (the order
rotates every step) so background load hits every split alike. Reported:
median seconds per step, the ratio to one call, and the largest difference of
any split's loss from one call's over the run.

Usage:
  python benchmarks/conv_split.py                       # CMC and CM-GEN, 8 × 50, K = 10, one thread
  python benchmarks/conv_split.py --splits 0 40 20 --steps 30 --json out.json
  python benchmarks/conv_split.py --precision auto        # what the trainer runs on this CPU (bf16 where native)
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import time
from pathlib import Path


def _batches(objective: str, batch: int, seq_len: int, k: int, n: int) -> tuple:
    """The run's config, its batch source and ``n`` host batches (assembled before timing: only the step is timed)."""
    from cmtouch.data.synthetic import synthetic_paired_episodes
    from cmtouch.train import EpisodeBatches, PretrainConfig

    cfg = PretrainConfig(objective=objective, batch_size=batch, seq_len=seq_len, vision_steps=k, device="cpu", prefetch=0)
    source = EpisodeBatches(synthetic_paired_episodes(max(batch, 8), seq_len, seed=0), cfg)
    return cfg, source, [source.batch(step) for step in range(1, n + 1)]


def _conv_module(model: object, objective: str) -> object:
    """The module whose conv stack the split applies to: the decoder for CM-GEN, else the vision encoder."""
    return model.objective.decoder if objective == "gen" else model.vision  # type: ignore[attr-defined]


def measure(objective: str, splits: list[int], steps: int, warmup: int, shape: tuple[int, int, int],
            precision: str = "fp32") -> list[dict]:
    """Median step seconds per split, interleaved in this process.

    Args:
      shape: (batch, seq_len, k) of a pretraining step.
      precision: fp32, bf16 (the trainer's autocast) or auto (what the trainer picks on this CPU).
    """
    import contextlib

    import torch

    from cmtouch.models.touch import Normalizer
    from cmtouch.train import CrossModalModel
    from cmtouch.train.distributed import resolve_precision

    batch, seq_len, k = shape
    precision = resolve_precision(precision, torch.device("cpu"))

    cfg, source, batches = _batches(objective, batch, seq_len, k, warmup + steps)
    torch.manual_seed(0)
    base = CrossModalModel(cfg, Normalizer.from_arrays(source.touch))
    runs = []
    for split in splits:
        model = copy.deepcopy(base)
        _conv_module(model, objective).conv_chunk = split
        runs.append({"split": split, "model": model, "opt": torch.optim.Adam(model.parameters(), lr=cfg.learning_rate),
                     "times": [], "losses": []})
    for i, hb in enumerate(batches):
        order = runs[i % len(runs):] + runs[: i % len(runs)]
        for r in order:
            g = torch.Generator().manual_seed(1000 + i)
            t0 = time.perf_counter()
            with (torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16" else contextlib.nullcontext()):
                loss = r["model"](hb.touch, hb.v_steps, hb.frames, g)
            r["opt"].zero_grad(set_to_none=True)
            loss.backward()
            r["opt"].step()
            dt = time.perf_counter() - t0
            if i >= warmup:
                r["times"].append(dt)
            r["losses"].append(float(loss.detach()))
    ref = runs[0]
    out = []
    for r in runs:
        sec = statistics.median(r["times"])
        out.append({
            "objective": objective, "B": batch, "T": seq_len, "K": k, "frames_per_call": r["split"] or batch * k,
            "sec_per_step": sec, "speedup_vs_first": statistics.median(ref["times"]) / sec,
            "loss_step1_absdiff": abs(r["losses"][0] - ref["losses"][0]),
            "loss_max_absdiff": max(abs(a - b) for a, b in zip(r["losses"], ref["losses"])),
            "threads": torch.get_num_threads(), "steps": steps, "precision": precision,
        })
    return out


def main(argv: list[str] | None = None) -> int:
    """Runs the measurement and prints one row per (objective, split)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objectives", nargs="+", default=["cmc", "gen"])
    p.add_argument("--splits", type=int, nargs="+", default=[0, 40, 20], help="frames per conv call (0: all in one)")
    p.add_argument("--steps", type=int, default=20, help="timed steps per split")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--seq-len", type=int, default=50)
    p.add_argument("--k", type=int, default=10, help="vision frames per sequence")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "auto"),
                   help="the trainer's precision (auto: bf16 where this CPU has bf16 instructions)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    import torch

    from cmtouch.models.runtime import configure_cpu

    configure_cpu(args.threads)
    rows = []
    for objective in args.objectives:
        rows += measure(objective, args.splits, args.steps, args.warmup, (args.batch, args.seq_len, args.k),
                        args.precision)
    load = os.getloadavg()
    for r in rows:
        r["load_1min"] = load[0]
        print(f"{r['objective']:>4} {r['precision']} {r['B']}x{r['T']} K={r['K']} frames/call {r['frames_per_call']:>3}: "
              f"{1000 * r['sec_per_step']:7.1f} ms/step  ×{r['speedup_vs_first']:.3f}  "
              f"|Δloss| step 1 {r['loss_step1_absdiff']:.2e}, max {r['loss_max_absdiff']:.2e}")
    print(f"torch {torch.__version__}, {args.threads} thread(s), load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
