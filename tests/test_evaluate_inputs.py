"""Issue 18 and 19 on tiny data: one input rule, the paired step-0 random encoder, raw and scratch counted
once, per-episode outcomes beside the results, and feature extraction once per encoder (all poolings in one
pass, identical weights recognised, every random-encoder feature cached, broken caches recomputed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from cmtouch.data.synthetic import synthetic_paired_episodes
from cmtouch.data.tfrecord import write_episodes
from cmtouch.evaluate import experiments as ex
from cmtouch.evaluate import features as F
from cmtouch.evaluate import run
from cmtouch.evaluate.fewshot import FewShotConfig
from cmtouch.evaluate.tasks import Protocol
from cmtouch.models.touch import Normalizer
from cmtouch.pretrain_plan import run_dir
from cmtouch.train import PretrainConfig, list_checkpoints, load_checkpoint, pretrain

torch.set_num_threads(1)
TINY = dict(batch_size=2, seq_len=8, vision_steps=3, ckpt_every=0, latent_dim=16, vision_channels=(4,),
            touch_hidden=(16,), head_hidden=8, decoder_channels=(8, 8, 4), image_size=16, lr=1e-3)
FAST = FewShotConfig(hidden=(16,), lr=3e-3, steps=20, eval_every=10, patience=2, encoder_steps=2,
                     encoder_batch_size=64, pooling="mean")


class Counting(nn.Module):
    """Counts forward passes of the module it wraps."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner, self.calls = inner, 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.inner(x)


def _encoder(seed: int = 0) -> nn.Module:
    from cmtouch.models.touch import TouchEncoder

    torch.manual_seed(seed)
    return nn.Sequential(Normalizer.identity(63), TouchEncoder(63, (16,))).eval()


def test_every_pooling_comes_from_one_pass_and_equals_the_per_pooling_extraction(tmp_path: Path) -> None:
    x = np.random.default_rng(0).normal(size=(7, 6, 63)).astype(np.float32)
    enc = Counting(_encoder())
    feats = F.cached_feature_set(enc, x, F.FeatureCache(tmp_path, batch_size=4))
    assert enc.calls == 2  # two batches of ≤ 4 episodes, once for all three poolings
    for p in F.POOLINGS:
        np.testing.assert_allclose(feats[p], F.extract_features(_encoder(), x, pooling=p), rtol=0, atol=1e-6)
    enc.calls = 0
    again = F.cached_feature_set(enc, x, F.FeatureCache(tmp_path))
    assert enc.calls == 0 and all(np.array_equal(again[p], feats[p]) for p in F.POOLINGS)


def test_identical_weights_share_one_cache_entry(tmp_path: Path) -> None:
    x = np.random.default_rng(1).normal(size=(5, 4, 63)).astype(np.float32)
    a, b = _encoder(3), _encoder(3)
    assert F.weights_digest(a) == F.weights_digest(b) != F.weights_digest(_encoder(4))
    F.cached_feature_set(a, x, F.FeatureCache(tmp_path))
    # A second module with the same weights (another checkpoint file) is a hit: its forward never runs.
    calls: list[int] = []
    b.register_forward_hook(lambda *_: calls.append(1))
    F.cached_feature_set(b, x, F.FeatureCache(tmp_path), source="other.pt")
    assert not calls and len(list(tmp_path.glob("*.npz"))) == 1


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04truncated"])
def test_a_broken_cache_file_is_named_and_recomputed(tmp_path: Path, capsys, content: bytes) -> None:
    x = np.random.default_rng(2).normal(size=(3, 4, 63)).astype(np.float32)
    enc = _encoder()
    good = F.cached_feature_set(enc, x, F.FeatureCache(tmp_path))
    path = next(tmp_path.glob("*.npz"))
    path.write_bytes(content)
    again = F.cached_feature_set(enc, x, F.FeatureCache(tmp_path))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "recomputing" in err[0]
    assert all(np.array_equal(again[p], good[p]) for p in F.POOLINGS)
    assert F.cached_feature_set(enc, x, F.FeatureCache(tmp_path))["mean"].shape == (3, 16)  # rewritten: now a clean hit
    assert not capsys.readouterr().err


def test_non_finite_features_name_the_checkpoint(tmp_path: Path) -> None:
    x = np.full((2, 3, 63), np.nan, np.float32)
    with pytest.raises(ValueError, match="non-finite features.*runs/gen/ckpt-00000600.pt"):
        F.cached_features(_encoder(), "runs/gen/ckpt-00000600.pt", x, F.FeatureCache(tmp_path), pooling="last")


# ----------------------------------------------------------------------------- a tiny study

def _data(root: Path, dataset: str, classes: int, seed: int) -> None:
    episodes = synthetic_paired_episodes(6 * classes, 8, seed=seed, num_classes=classes)
    (root / dataset).mkdir(parents=True)
    write_episodes(root / dataset / f"{dataset}_train.tfrecord", episodes[: 4 * classes])
    write_episodes(root / dataset / f"{dataset}_val.tfrecord", episodes[4 * classes:])  # the held-out episodes


def _pretrain(root: Path, objective: str, dataset: str, seed: int) -> None:
    cfg = PretrainConfig(objective=objective, out_dir=str(run_dir(root, objective, dataset, "all", seed)), steps=2,
                         seed=seed, keep_steps=(0,), **TINY)
    pretrain(cfg, synthetic_paired_episodes(6, 8, seed=10 + seed, image_size=16), progress=False)


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("study")
    _data(root / "data", "props", 4, 0)
    _data(root / "data", "ycb", 4, 1)
    for dataset in ("props", "ycb"):
        for seed in (0, 1):
            _pretrain(root / "pretrain", "cmc", dataset, seed)
    return root


def test_the_random_encoder_is_the_paired_step_0_and_its_seed_init(study: Path) -> None:
    step0 = run.find_checkpoint(study / "pretrain", "cmc", "props", "all", 0, 1)
    enc = run.random_encoder_of(study / "pretrain", ["cmc"], "props", "all", 1, lambda: np.zeros((1, 2, 63)))
    assert enc.label == str(step0) and enc.touch_steps == 0
    rebuilt = run.untrained_encoder(1, enc.source_stats, hidden=(16,))
    for (k, a), (_, b) in zip(enc.encoder.state_dict().items(), rebuilt.encoder.state_dict().items()):
        assert torch.equal(a, b), k
    # A run that kept no step 0 is refused, never replaced by an unpaired init.
    (run_dir(study / "pretrain", "cmc", "ycb", "all", 1) / "ckpt-00000000.pt").rename(study / "aside.pt")
    try:
        with pytest.raises(FileNotFoundError, match="no step-0 checkpoint"):
            run.random_encoder_of(study / "pretrain", ["cmc"], "ycb", "all", 1, lambda: np.zeros((1, 2, 63)))
    finally:
        (study / "aside.pt").rename(run_dir(study / "pretrain", "cmc", "ycb", "all", 1) / "ckpt-00000000.pt")
    # No checkpoint of the run at all: the same init, rebuilt from the seed.
    fresh = run.random_encoder_of(None, [], "props", "set1", 1, lambda: np.ones((2, 3, 63)))
    assert "pretraining seed 1" in fresh.label


def test_cross_uses_the_target_statistics_and_reports_the_source_rule(study: Path) -> None:
    out = study / "out"
    res, _ = run.run_experiment("cross", ["cmc", "raw", "scratch", "random"], run.RunOptions(
        data=study / "data", checkpoints=study / "pretrain", out=out, datasets=["props"], shots=[1, 2], seeds=2,
        config=FAST, pretrain_seeds=[0, 1]))
    methods = set(res["method"])
    assert methods == {"cmc", "cmc~src", "raw", "scratch", "random-frozen", "random-frozen~src"}
    # Raw and scratch once (no pretraining seed); the encoders once per pretraining seed.
    assert res.loc[res.method.isin(["raw", "scratch"]), "pretrain_seed"].isna().all()
    assert len(res[res.method == "raw"]) == 2 * 2 and len(res[res.method == "cmc"]) == 2 * 2 * 2
    # The budget: the final checkpoint's steps × batch × sequence length; step 0 has none.
    cfg = load_checkpoint(run.find_checkpoint(study / "pretrain", "cmc", "props", "all"))["config"]
    assert (res.loc[res.method == "cmc", "pretrain_touch_steps"] == 2 * cfg["batch_size"] * cfg["seq_len"]).all()
    assert (res.loc[res.method == "random-frozen", "pretrain_touch_steps"] == 0).all()
    # The input rule: the encoder behind the YCB pool's training statistics, not the props checkpoint's.
    pool = run.load_pool(study / "data", "ycb")
    enc = run.load_source_encoder(run.find_checkpoint(study / "pretrain", "cmc", "props", "all"))
    target = F.extract_features(enc.frozen(run.target_statistics(pool.inputs[~pool.is_test])), pool.inputs, pooling="mean")
    source = F.extract_features(enc.frozen(enc.source_stats), pool.inputs, pooling="mean")
    cached = {F.cached_features(enc.frozen(s), "x", pool.inputs, F.FeatureCache(out / "features"), pooling="mean").tobytes()
              for s in (run.target_statistics(pool.inputs[~pool.is_test]), enc.source_stats)}
    assert cached == {target.tobytes(), source.tobytes()} and not np.allclose(target, source)
    # Every result row's test episodes are stored beside the CSV, and agree with its accuracy.
    episodes = ex.read_episodes(ex.episodes_path(out / "cross.csv"))
    back = ex.read_results(out / "cross.csv")
    assert len(episodes) == len(back) and back["pretrain_seed"].isna().sum() == 2 * 2 * 2
    for r in back.itertuples():
        ps = ex.NO_PRETRAIN if np.isnan(r.pretrain_seed) else int(r.pretrain_seed)
        rows, correct = episodes.get((r.experiment, r.source, r.target, r.object, r.method, r.shot, r.seed, ps))
        assert correct.mean() == pytest.approx(r.accuracy) and pool.is_test[rows].all()


def test_within_step_0_is_extracted_once_for_every_objective(study: Path, tmp_path: Path) -> None:
    from cmtouch.evaluate import compute_curve as cc

    _pretrain(study / "pretrain", "tcn", "props", 0)  # the same seed: the same touch init as cmc's step 0
    a = run.load_source_encoder(run.find_checkpoint(study / "pretrain", "cmc", "props", "all", 0))
    b = run.load_source_encoder(run.find_checkpoint(study / "pretrain", "tcn", "props", "all", 0))
    stats = run.target_statistics(np.ones((2, 3, 63)))
    assert F.weights_digest(a.frozen(stats)) == F.weights_digest(b.frozen(stats))
    curve = cc.curve_results(cc.CurveInputs(study / "data", study / "pretrain", tmp_path), ["cmc", "tcn"],
                             protocol=Protocol(shots=[1], seeds=1, config=FAST), datasets=["props"])
    assert len(list(tmp_path.glob("*.npz"))) == 3  # step 0 (shared), cmc's and tcn's final checkpoints
    zero = curve[curve.pretrain_step == 0]
    assert zero.groupby("method")["accuracy"].first().nunique() == 1
    assert (curve.loc[curve.pretrain_step == 2, "paper_compute_share"] > 0).all()
    assert [s for s, _ in list_checkpoints(run_dir(study / "pretrain", "tcn", "props", "all"))] == [0, 2]


def test_within_the_target_statistics_are_the_checkpoints_own(study: Path) -> None:
    """Where the target pool is the pretraining set (within, pose) the rule changes nothing but float rounding."""
    from cmtouch.evaluate.features import stack_touch_inputs

    enc = run.load_source_encoder(run.find_checkpoint(study / "pretrain", "cmc", "props", "all", None, 0))
    mine = run.target_statistics(stack_touch_inputs(synthetic_paired_episodes(6, 8, seed=10, image_size=16)))
    torch.testing.assert_close(mine.mean, enc.source_stats.mean, rtol=0, atol=1e-6)
    torch.testing.assert_close(mine.std, enc.source_stats.std, rtol=1e-6, atol=1e-6)


def test_curve_bands_treat_the_seeds_as_crossed() -> None:
    import pandas as pd

    from cmtouch.evaluate import compute_curve as cc

    rng = np.random.default_rng(0)
    rows = [dict(target="props:all", method="cmc", pretrain_step=600, shot=1, pretrain_seed=p, seed=s,
                 accuracy=0.5 + 0.05 * p + 0.01 * rng.normal(), paper_compute_share=1 / 4000)
            for p in (0, 1) for s in range(3)]
    both = cc.summarize(pd.DataFrame(rows))
    assert both["design"].iloc[0] == "P2 × S3" and both["ci_low"].iloc[0] < 0.5 < 0.55 < both["ci_high"].iloc[0]
    one = cc.summarize(pd.DataFrame(rows[:3]))
    assert np.isnan(one["ci_low"].iloc[0]) and one["mean"].iloc[0] == pytest.approx(np.mean([r["accuracy"] for r in rows[:3]]))
    from cmtouch.report import compute_curve as figure

    assert figure._share(both, "props:all", 600) == "1/4,000"
    assert figure._spaced([0, 9, 38, 150, 400, 500, 600]) == [0, 9, 38, 150, 600]  # 400 / 500 would overprint 600
    assert figure._spaced([0, 100, 200, 400, 800, 1600, 3200]) == [0, 100, 200, 400, 800, 1600, 3200]
