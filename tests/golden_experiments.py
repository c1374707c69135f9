"""The four experiments' public entry point on a tiny study: writes every output file, for equality checks.

``python tests/golden_experiments.py OUT`` builds the study under ``OUT/study`` (two datasets, classes of both
object sets, YCB poses, one objective pretrained on every set for two seeds) and runs within (pooling auto,
feature variants, probes, fine-tuning), unseen, cross and pose through ``run_experiment``, writing
``OUT/results/*``. Two such directories compare with ``compare(a, b)``.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

from cmtouch.data.objects import PROPS_SET1, PROPS_SET2, YCB_SET1, YCB_SET2
from cmtouch.data.synthetic import synthetic_paired_episodes
from cmtouch.data.tfrecord import write_episodes
from cmtouch.evaluate.fewshot import FewShotConfig
from cmtouch.evaluate.run import RunOptions, run_experiment
from cmtouch.pretrain_plan import run_dir
from cmtouch.train import PretrainConfig, pretrain

TINY = dict(batch_size=2, seq_len=8, vision_steps=3, ckpt_every=0, latent_dim=16, vision_channels=(4,),
            touch_hidden=(16,), head_hidden=8, decoder_channels=(8, 8, 4), image_size=16, lr=1e-3)
FAST = FewShotConfig(hidden=(16,), lr=3e-3, steps=20, eval_every=10, patience=2, encoder_steps=2,
                     encoder_batch_size=64, pooling="auto")
CLASSES = {"props": (*PROPS_SET1[:2], *PROPS_SET2[:2]), "ycb": (*YCB_SET1[:2], *YCB_SET2[:2])}
TRAIN, TEST = 6, 3  # episodes per class; YCB episode k of a class has pose k mod 3 (2 training, 1 test per pose)


def _data(root: Path, dataset: str, seed: int) -> None:
    classes = CLASSES[dataset]
    per = TRAIN + TEST
    episodes = synthetic_paired_episodes(per * len(classes), 8, seed=seed, num_classes=1)
    train, test = [], []
    for i, ep in enumerate(episodes):
        c, k = divmod(i, per)
        ep["object_id"] = classes[c]
        ep["orientation_id"] = k % 3 if dataset == "ycb" else -1
        (train if k < TRAIN else test).append(ep)
    (root / dataset).mkdir(parents=True)
    write_episodes(root / dataset / f"{dataset}_train.tfrecord", train)
    write_episodes(root / dataset / f"{dataset}_val.tfrecord", test)


def build(root: Path) -> None:
    """The tiny study: data and the cmc runs of every (dataset, set, seed)."""
    torch.set_num_threads(1)
    _data(root / "data", "props", 0)
    _data(root / "data", "ycb", 1)
    for dataset in ("props", "ycb"):
        for subset in ("all", "set1", "set2"):
            for seed in (0, 1):
                cfg = PretrainConfig(objective="cmc", out_dir=str(run_dir(root / "pretrain", "cmc", dataset, subset, seed)),
                                     steps=2, seed=seed, keep_steps=(0,), **TINY)
                pretrain(cfg, synthetic_paired_episodes(6, 8, seed=10 + seed, image_size=16), progress=False)


def run_all(root: Path) -> None:
    """The four experiments (within first: it chooses the headline pooling the others read)."""
    torch.set_num_threads(1)
    common = RunOptions(data=root / "data", checkpoints=root / "pretrain", out=root / "results", shots=[1, 2], seeds=2,
                        config=FAST, pretrain_seeds=[0, 1])
    run_experiment("within", ["cmc", "raw", "scratch", "random"],
                   dataclasses.replace(common, feature_variants=True, probes=True, finetune=True))
    run_experiment("unseen", ["cmc", "raw", "scratch", "random"], common)
    run_experiment("cross", ["cmc", "raw", "scratch", "random"],
                   dataclasses.replace(common, datasets=["props"], scratch_variants=True, feature_variants=True))
    run_experiment("pose", ["cmc", "raw", "random"], common)


def compare(a: Path, b: Path) -> list[str]:
    """Every difference between two results directories (empty: equal files, equal arrays)."""
    diffs = []
    names = sorted({str(p.relative_to(d)) for d in (a, b) for p in d.rglob("*") if p.is_file()})
    for name in names:
        pa, pb = a / name, b / name
        if not (pa.is_file() and pb.is_file()):
            diffs.append(f"{name}: only in {'a' if pa.is_file() else 'b'}")
        elif name.endswith(".npz"):
            with np.load(pa) as za, np.load(pb) as zb:
                if sorted(za.files) != sorted(zb.files):
                    diffs.append(f"{name}: keys differ")
                diffs += [f"{name}[{k}] differs" for k in za.files if k in zb.files
                          and not np.array_equal(za[k], zb[k])]
        elif pa.read_bytes() != pb.read_bytes():
            diffs.append(f"{name}: bytes differ")
    return diffs


if __name__ == "__main__":
    if sys.argv[1] == "compare":
        found = compare(Path(sys.argv[2]), Path(sys.argv[3]))
        print("\n".join(found) or "equal")
        sys.exit(1 if found else 0)
    out = Path(sys.argv[1])
    if not (out / "pretrain").is_dir():
        build(out)
    run_all(out)
