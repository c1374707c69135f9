"""Pretraining throughput per objective: the optimized loop vs a naive eager baseline, same run.

Variants (same model, same loss, same batches):
  baseline   straightforward eager PyTorch: NCHW convolutions, fp32, the batch
             assembled inline on the critical path, torch's default threads.
  optimized  channels_last convolutions (the frames arrive NHWC, and oneDNN's
             NHWC kernels are much faster for these narrow convs), batches
             assembled ahead in a background thread, fp32: same math.
  bf16       optimized + bf16 autocast (AMX / AVX512-BF16 CPUs, GPUs); not
             bit-identical to fp32, opt-in with ``--precision bf16``.

Settings: "small" = the small preset's 8 sequences × 50 steps with 10 vision
steps per sequence; "paper" = 16 × 200 with all 200 vision steps (K = T).
Vision subsampling is a separate row ("small-allK": 8 × 50 with K = 50;
"paper-K20": 16 × 200 with K = 20), because it changes the workload, not
the implementation.

The variants of one (objective, setting) run in one subprocess, interleaved
step by step, so background load hits them alike; the full mode adds one
subprocess per variant for a clean peak RSS (``resource.getrusage``).
Reported: median seconds per step (including any wait for the batch),
sequences/s, touch steps/s, vision frames/s (B·K/s), and peak RSS.

Usage:
  python benchmarks/train_throughput.py --quick        # < 2 min: small setting, every objective
  python benchmarks/train_throughput.py                # + paper setting (slow on CPU)
  python benchmarks/train_throughput.py --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

OBJECTIVES = ("l3", "cmdc", "tcn", "cmc", "cpc", "cpc_h", "gen")
SETTINGS: dict[str, tuple[int, int, int]] = {  # name → (B, T, K)
    "small": (8, 50, 10),
    "small-allK": (8, 50, 50),
    "paper": (16, 200, 200),
    "paper-K20": (16, 200, 20),
}
VARIANTS = ("baseline", "optimized", "bf16")


class _Runner:
    """One variant's model, optimizer and batch stream; ``step()`` trains one step and returns its seconds."""

    def __init__(self, objective: str, setting: str, variant: str, total_steps: int, device: str = "cpu") -> None:
        import torch

        from cmtouch.data.synthetic import synthetic_paired_episodes
        from cmtouch.models.touch import Normalizer
        from cmtouch.train import CrossModalModel, EpisodeBatches, PretrainConfig, pair_generator, prefetched

        self.torch, self.pair_generator = torch, pair_generator
        B, T, K = SETTINGS[setting]
        naive = variant == "baseline"
        self.cfg = PretrainConfig(objective=objective, batch_size=B, seq_len=T, vision_steps=0 if K == T else K,
                                  channels_last=not naive, precision="bf16" if variant == "bf16" else "fp32",
                                  prefetch=0 if naive else 2, device=device)
        self.info = {"objective": objective, "setting": setting, "variant": variant, "B": B, "T": T, "K": K}
        source = EpisodeBatches(synthetic_paired_episodes(max(B, 8), T, seed=0), self.cfg)
        torch.manual_seed(0)
        self.device = torch.device(device)
        self.model = CrossModalModel(self.cfg, Normalizer.from_arrays(source.touch)).to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=self.cfg.learning_rate)
        self.batches = prefetched(source, 1, total_steps, self.cfg.prefetch, pin=self.device.type == "cuda")
        self.autocast = torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=variant == "bf16")
        self.times: list[float] = []
        self.loss = float("nan")

    def step(self) -> float:
        t0 = time.perf_counter()
        step, hb = next(self.batches)  # waiting for the batch counts: data loading is part of the step
        touch = hb.touch.to(self.device, non_blocking=True)  # as the trainer places a batch (v_steps stay on the host)
        frames = hb.frames.to(self.device, non_blocking=True)
        with self.autocast:
            loss = self.model(touch, hb.v_steps, frames, self.pair_generator(0, 0, step))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.loss = float(loss)  # a sync: the step's time includes the device finishing it
        return time.perf_counter() - t0

    def result(self) -> dict:
        sec = statistics.median(self.times)
        B, T, K = self.info["B"], self.info["T"], self.info["K"]
        return {**self.info, "threads": self.torch.get_num_threads(), "sec_per_step": sec, "sequences_per_s": B / sec,
                "touch_steps_per_s": B * T / sec, "frames_per_s": B * K / sec, "final_loss": self.loss,
                "device": str(self.device), "gpu_peak_mb": (self.torch.cuda.max_memory_allocated(self.device) / 2**20
                                                            if self.device.type == "cuda" else None)}


def _worker(objective: str, setting: str, variants: list[str], steps: int, warmup: int, threads: int,
            device: str = "cpu") -> list[dict]:
    """Measures variants of one (objective, setting) in this process, interleaved step by step.

    Interleaving makes background load (other processes on the machine) hit
    every variant alike. Peak RSS is the process's (shared by the variants
    when there are several).
    """
    import resource

    import torch

    if threads > 0:
        torch.set_num_threads(threads)
    runners = [_Runner(objective, setting, v, warmup + steps, device) for v in variants]
    for i in range(warmup + steps):
        for r in runners:
            dt = r.step()
            if i >= warmup:
                r.times.append(dt)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return [{**r.result(), "peak_rss_mb": peak, "peak_rss_shared": len(runners) > 1} for r in runners]


def _run(objective: str, setting: str, variants: list[str], steps: int, warmup: int, threads: int,
         device: str = "cpu") -> list[dict]:
    cmd = [sys.executable, __file__, "--worker", objective, setting, ",".join(variants), str(steps), str(warmup), str(threads),
           device]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"worker {objective}/{setting}/{variants} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    """Runs the benchmark and prints a table (and optionally JSON)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small setting only, 2 timed steps, one process per objective (< 2 min)")
    p.add_argument("--objectives", nargs="+", default=list(OBJECTIVES))
    p.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=None)
    p.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=None)
    p.add_argument("--steps", type=int, default=None, help="timed steps per measurement")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    p.add_argument("--json", type=Path, default=None, help="write all rows here")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (the step is timed to the device finishing it)")
    p.add_argument("--worker", nargs=7, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        o, s, v, n, w, th, dev = args.worker
        print(json.dumps(_worker(o, s, v.split(","), int(n), int(w), int(th), dev)))
        return 0
    settings = args.settings or (["small"] if args.quick else ["small", "small-allK", "paper", "paper-K20"])
    variants = args.variants or list(VARIANTS)
    rows = []
    t0 = time.perf_counter()
    for setting in settings:
        paperish = setting.startswith("paper")
        steps = args.steps or (2 if paperish else 3 if args.quick else 5)
        vs = [v for v in variants if not (setting.endswith(("allK", "K20")) and v == "baseline")]  # K rows compare K
        for objective in args.objectives:
            # timing: all variants in one process, interleaved; full mode adds one process per
            # variant for a clean peak RSS
            timed = _run(objective, setting, vs, steps, 1, args.threads, args.device)
            if not args.quick and len(vs) > 1:
                for r in timed:
                    mem = _run(objective, setting, [r["variant"]], 1, 1, args.threads, args.device)[0]
                    r["peak_rss_mb"], r["peak_rss_shared"] = mem["peak_rss_mb"], False
            for r in timed:
                rows.append(r)
                print(f"{setting:<11} {objective:<6} {r['variant']:<9} B={r['B']:<3} T={r['T']:<4} K={r['K']:<4} "
                      f"thr={r['threads']} {r['sec_per_step']:8.3f} s/step {r['sequences_per_s']:7.2f} seq/s "
                      f"{r['frames_per_s']:8.1f} frames/s peak {r['peak_rss_mb']:6.0f} MB"
                      f"{' (shared)' if r.get('peak_rss_shared') else ''}", flush=True)
    print(f"\nspeed-up over baseline (same setting, same run), total {time.perf_counter() - t0:.0f} s:")
    base = {(r["setting"], r["objective"]): r for r in rows if r["variant"] == "baseline"}
    for r in rows:
        b = base.get((r["setting"], r["objective"]))
        if b is not None and r["variant"] != "baseline":
            print(f"  {r['setting']:<11} {r['objective']:<6} {r['variant']:<9} ×{b['sec_per_step'] / r['sec_per_step']:.2f}")
    full = {(r["setting"], r["objective"], r["variant"]): r for r in rows}
    for sub, allk in (("small", "small-allK"), ("paper-K20", "paper")):
        for o in args.objectives:
            a, b = full.get((sub, o, "optimized")), full.get((allk, o, "optimized"))
            if a and b:
                print(f"  vision subsampling {allk}→{sub} {o:<6} ×{b['sec_per_step'] / a['sec_per_step']:.2f} per step")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
