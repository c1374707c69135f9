"""What each CPU-pretraining lever buys: validation few-shot accuracy per CPU-minute.

For one objective, trains one run per lever setting on a dataset's *training* episodes and scores
the frozen encoder on the validation carve of the training split (``feature_choice.validation_pool``:
a quarter of each class's training episodes as the test set; the held-out test episodes are never
read), against the frozen untrained encoder and raw features in the same run. Levers: the learning
rate, bf16, the vision frames K, the batch and window size. Each row: pretraining seconds (one
thread), validation accuracy at each shot, and the gain over the untrained encoder per CPU-minute.

Usage:
  python benchmarks/pretrain_levers.py --data artifacts/small/data --dataset props --objective cmc \\
      --steps 600 --out docs/pretrain_levers_cmc.csv
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

BASE = dict(batch_size=8, seq_len=50, vision_steps=10, lr=None, precision="fp32")
LEVERS: dict[str, dict] = {
    "base (fp32, lr paper, 8x50, K=10)": {},
    "bf16": {"precision": "bf16"},
    "bf16, lr x10": {"precision": "bf16", "lr": "x10"},
    "bf16, K=5": {"precision": "bf16", "vision_steps": 5},
    "bf16, 16x50": {"precision": "bf16", "batch_size": 16},
    "bf16, 8x100": {"precision": "bf16", "seq_len": 100},
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="dataset root (holds <dataset>/)")
    p.add_argument("--dataset", default="props")
    p.add_argument("--objective", default="cmc")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--shots", type=int, nargs="+", default=[1, 5])
    p.add_argument("--seeds", type=int, default=2, help="few-shot seeds")
    p.add_argument("--pooling", default="mean")
    p.add_argument("--levers", nargs="+", default=list(LEVERS))
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)

    import torch

    from cmtouch.evaluate import experiments as ex
    from cmtouch.evaluate.feature_choice import validation_pool
    from cmtouch.evaluate.features import extract_features, raw_features
    from cmtouch.evaluate.fewshot import FewShotConfig
    from cmtouch.evaluate.run import load_frozen_encoder, load_pool
    from cmtouch.objectives.registry import learning_rate
    from cmtouch.train import PretrainConfig, checkpoint_path, load_train_episodes, pretrain

    torch.set_num_threads(1)
    pool = load_pool(args.data, args.dataset)
    vpool, rows = validation_pool(pool)
    assert vpool.inputs is not None
    config = FewShotConfig(steps=300, lr=1e-3, batch_size=64, patience=3, num_threads=1)

    def score(feats: np.ndarray) -> dict[str, float]:
        r = ex.run_within(vpool, {"m": ex.FrozenFeatures(feats)}, shots=args.shots, seeds=args.seeds, config=config)
        return {f"acc@{k}": float(r[r.shot == k].accuracy.mean()) for k in args.shots}

    episodes = load_train_episodes(args.data / args.dataset)
    out_rows = [dict(lever="raw (mean+max)", seconds=0.0, **score(raw_features(vpool.inputs)))]
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.levers:
            setting = {**BASE, **LEVERS[name]}
            if setting["lr"] == "x10":
                setting["lr"] = 10 * learning_rate(args.objective)
            cfg = PretrainConfig(objective=args.objective, out_dir=str(Path(tmp) / str(len(out_rows))), steps=args.steps,
                                 ckpt_every=0, keep_steps=(0,), num_threads=1, **setting)
            t0 = time.perf_counter()
            pretrain(cfg, episodes, progress=False)
            seconds = time.perf_counter() - t0
            if len(out_rows) == 1:  # the untrained encoder (same init for every lever: same seed)
                enc0 = load_frozen_encoder(checkpoint_path(cfg.out_dir, 0))
                out_rows.append(dict(lever="untrained (step 0)", seconds=0.0,
                                     **score(extract_features(enc0, vpool.inputs, pooling=args.pooling))))
            enc = load_frozen_encoder(checkpoint_path(cfg.out_dir, args.steps))
            row = dict(lever=name, seconds=seconds, **score(extract_features(enc, vpool.inputs, pooling=args.pooling)))
            out_rows.append(row)
            print(row, flush=True)
    df = pd.DataFrame(out_rows)
    base = df[df.lever == "untrained (step 0)"].iloc[0]
    for k in args.shots:
        df[f"gain@{k} per CPU-min"] = np.where(df.seconds > 0, (df[f"acc@{k}"] - base[f"acc@{k}"]) / (df.seconds / 60), np.nan)
    df.insert(0, "objective", args.objective)
    df.insert(1, "steps", args.steps)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(args.out, index=False)
    print(df.round(4).to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
