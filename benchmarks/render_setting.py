"""The render-setting study of docs/render_setting.md: 4× multisampling against none, same episodes.

Collects the same props classes twice (same seed, same policy), once with
``render_samples = 4`` (MuJoCo's default) and once with 0, then

1. checks every non-camera key of every episode is bit-identical;
2. compares the frames (mean |Δ|, share of pixels changed, per-channel mean / std);
3. pretrains CM-GEN with each pretraining seed on each setting's data (the
   small preset's recipe) and scores the final and step-0 encoders on props
   within (frozen mean-pooled features, 1 / 5 / 20 shots × few-shot seeds),
   paired cell by cell;
4. applies the decision rule of docs/render_setting.md and writes the
   numbers to ``--out`` (CSV + a markdown summary).

Usage (about an hour on 2 cores for 12 classes, 3 pretraining seeds)::

  python benchmarks/render_setting.py --work /tmp/render_study --out docs/render_setting
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import pandas as pd

from cmtouch.collect.config import CollectConfig
from cmtouch.collect.runner import collect
from cmtouch.data import tfrecord as tfr
from cmtouch.data.manifest import machine_info
from cmtouch.data.schema import CAMERA

SETTINGS = (4, 0)


def collect_both(work: Path, classes: tuple[int, ...], per_class: int, test_per_class: int, workers: int,
                 episode_steps: int = 200) -> dict:
    """Collects each setting's dataset under ``work/s<N>/data/props``; returns the wall seconds of each."""
    seconds = {}
    for samples in SETTINGS:
        out = work / f"s{samples}" / "data" / "props"
        start = time.perf_counter()
        collect(CollectConfig(dataset="props", per_class=per_class, test_per_class=test_per_class, classes=classes,
                              workers=workers, render_samples=samples, episode_steps=episode_steps), out)
        seconds[samples] = time.perf_counter() - start
        print(f"render_samples={samples}: collected in {seconds[samples]:.0f} s", flush=True)
    return seconds


def compare_episodes(work: Path) -> dict:
    """Non-camera keys bit-identical? Frame statistics of both settings."""
    dirs = {s: work / f"s{s}" / "data" / "props" for s in SETTINGS}
    names = sorted(p.name for p in dirs[4].glob("*.tfrecord"))
    identical, n_episodes, diffs, changed = True, 0, [], []
    pixels: dict[int, list[np.ndarray]] = {s: [] for s in SETTINGS}
    for name in names:
        a_eps, b_eps = (tfr.read_episodes(str(dirs[s] / name)) for s in SETTINGS)
        for a, b in zip(a_eps, b_eps, strict=True):
            n_episodes += 1
            for key in a:
                if key == CAMERA:
                    continue
                if not np.array_equal(np.asarray(a[key]), np.asarray(b[key])):
                    identical = False
                    print(f"{name}: key {key} differs between the settings", flush=True)
            fa, fb = np.asarray(a[CAMERA], dtype=np.int16), np.asarray(b[CAMERA], dtype=np.int16)
            diffs.append(np.abs(fa - fb).mean())
            changed.append((fa != fb).any(axis=-1).mean())
            for s, f in zip(SETTINGS, (fa, fb)):
                pixels[s].append(f[::10].reshape(-1, 3).astype(np.float32))
    out = {"episodes": n_episodes, "non_camera_identical": identical,
           "mean_abs_pixel_diff": float(np.mean(diffs)), "share_pixels_changed": float(np.mean(changed))}
    for s in SETTINGS:
        allpix = np.concatenate(pixels[s])
        out[f"channel_mean_s{s}"] = [round(float(v), 2) for v in allpix.mean(axis=0)]
        out[f"channel_std_s{s}"] = [round(float(v), 2) for v in allpix.std(axis=0)]
    return out


def pretrain_both(work: Path, seeds: tuple[int, ...], steps: int, workers: int, seq_len: int = 50) -> dict[str, float]:
    """CM-GEN runs of every seed on each setting's data, side by side; returns wall seconds per setting."""
    from cmtouch.pretrain_plan import train_side_by_side
    from cmtouch.pretrain_scaling import ScalingRun, run_config
    from cmtouch.train import PretrainConfig

    recipe = PretrainConfig(objective="gen", steps=steps, batch_size=8, seq_len=seq_len, vision_steps=10, ckpt_every=100,
                            precision="auto", num_threads=1, device="cpu")
    configs = [run_config(ScalingRun("gen", "props", seed, steps), recipe, work / f"s{s}", [0, steps])
               for seed in seeds for s in SETTINGS]
    start = time.perf_counter()
    train_side_by_side(configs, workers)
    return {"pretrain_seconds": time.perf_counter() - start}


def score_both(work: Path, seeds: tuple[int, ...], steps: int, fewshot_seeds: int, workers: int,
               shots: tuple[int, ...] = (1, 5, 20)) -> pd.DataFrame:
    """Props-within results of every run's step 0 and final checkpoint, per setting (one table, ``setting`` column)."""
    from cmtouch.evaluate import scaling
    from cmtouch.evaluate.fewshot import FewShotConfig
    from cmtouch.evaluate.run import load_pool
    from cmtouch.evaluate.tasks import Protocol
    from cmtouch.pretrain_scaling import ScalingRun

    config = FewShotConfig(steps=300, lr=1e-3, batch_size=64, patience=3, pooling="mean", num_threads=1)
    protocol = Protocol(shots=list(shots), seeds=fewshot_seeds, config=config)
    frames = []
    for s in SETTINGS:
        root = work / f"s{s}"
        pool = load_pool(root / "data", "props")
        runs = [ScalingRun("gen", "props", seed, steps) for seed in seeds]
        checkpoints = scaling.KeptCheckpoints(runs, root, [0, steps])
        feats = scaling.checkpoint_features(pool, checkpoints, root / "features", pooling="mean")
        res = scaling.score(pool, feats, protocol, workers=workers)
        frames.append(res.assign(setting=s))
    return pd.concat(frames, ignore_index=True)


def decide(results: pd.DataFrame, steps: int) -> dict:
    """The rule of docs/render_setting.md on the paired final-checkpoint accuracies."""
    from cmtouch.evaluate import stats

    final = results[results["pretrain_step"] == steps]
    cell = final.groupby(["setting", "pretrain_seed", "seed"])["accuracy"].mean().mul(100).unstack("setting")
    d = (cell[0] - cell[4]).unstack("seed")  # [pretraining seed, few-shot seed]
    est = stats.crossed_interval(d.to_numpy(), ["P", "S"])
    seed_sd = float(np.mean([cell[s].groupby(level="pretrain_seed").mean().std(ddof=1) for s in SETTINGS]))
    step0 = results[results["pretrain_step"] == 0].groupby(["setting", "shot"])["accuracy"].mean().unstack("shot")
    by_shot = final.groupby(["setting", "shot"])["accuracy"].mean().unstack("shot")
    return {"D_mean": est.mean, "D_low": est.ci_low, "D_high": est.ci_high, "D_verdict": est.verdict,
            "pretraining_seed_sd": seed_sd,
            "accuracy_final": {int(s): {int(k): round(100 * v, 2) for k, v in by_shot.loc[s].items()} for s in SETTINGS},
            "accuracy_step0": {int(s): {int(k): round(100 * v, 2) for k, v in step0.loc[s].items()} for s in SETTINGS}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, required=True, help="scratch directory (datasets, checkpoints)")
    p.add_argument("--out", type=Path, required=True, help="output stem: <out>.csv, <out>.json")
    p.add_argument("--classes", default="0,4,8,12,16,20,24,28,32,36,40,44")
    p.add_argument("--per-class", type=int, default=30)
    p.add_argument("--test-per-class", type=int, default=10)
    p.add_argument("--seeds", default="0,1,2", help="pretraining seeds")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--fewshot-seeds", type=int, default=5)
    p.add_argument("--workers", type=int, default=3, help="collection processes (pretraining and scoring use 2)")
    p.add_argument("--episode-steps", type=int, default=200, help="(a quick check of the script: fewer)")
    p.add_argument("--seq-len", type=int, default=50)
    p.add_argument("--shots", default="1,5,20")
    args = p.parse_args()
    classes = tuple(int(c) for c in args.classes.split(","))
    seeds = tuple(int(s) for s in args.seeds.split(","))
    record: dict = {"cpu": machine_info()["cpu_model"] or platform.machine(), "load_before": os.getloadavg(),
                    "classes": list(classes), "per_class": args.per_class, "seeds": list(seeds), "steps": args.steps}
    record["collect_seconds"] = collect_both(args.work, classes, args.per_class, args.test_per_class, args.workers,
                                             args.episode_steps)
    record["frames"] = compare_episodes(args.work)
    print(json.dumps(record["frames"]), flush=True)
    record.update(pretrain_both(args.work, seeds, args.steps, 2, args.seq_len))
    results = score_both(args.work, seeds, args.steps, args.fewshot_seeds, 2,
                         tuple(int(k) for k in args.shots.split(",")))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    results.to_csv(args.out.with_suffix(".csv"), index=False)
    record["decision"] = decide(results, args.steps)
    d = record["decision"]
    record["adopt"] = bool(record["frames"]["non_camera_identical"] and d["D_low"] <= 0 <= d["D_high"]
                           and abs(d["D_mean"]) <= d["pretraining_seed_sd"])
    record["load_after"] = os.getloadavg()
    args.out.with_suffix(".json").write_text(json.dumps(record, indent=1, default=float) + "\n")
    print(json.dumps(record, indent=1, default=float))


if __name__ == "__main__":
    main()
