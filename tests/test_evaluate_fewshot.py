"""Tests of cmtouch.evaluate.features / fewshot / probes on synthetic features and toy encoders."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from cmtouch.evaluate import features as F
from cmtouch.evaluate import fewshot as FS
from cmtouch.evaluate import fit_loop, probes, stacked
from cmtouch.models.touch import TouchEncoder

torch.set_num_threads(1)
FAST = FS.FewShotConfig(hidden=(32, 32), lr=3e-3, steps=150, eval_every=25, patience=3,
                        encoder_steps=60, encoder_batch_size=16)


class ToyEncoder(nn.Module):
    """[B, T, 63] → [B, T, 8]: per-step linear then an LSTM (causal, like the real encoder)."""

    def __init__(self, d: int = 63, h: int = 8) -> None:
        super().__init__()
        self.inp = nn.Linear(d, h)
        self.lstm = nn.LSTM(h, h, batch_first=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = torch.tanh(self.inp(x))
        return self.lstm(z)[0] + z


def blobs(n_per: int, c: int, d: int, sep: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centers = rng.normal(size=(c, d)) * sep
    y = np.repeat(np.arange(c), n_per)
    return (centers[y] + rng.normal(size=(y.size, d))).astype(np.float32), y


# ----------------------------------------------------------------------------- features

def test_pooling_last_and_mean():
    enc = ToyEncoder()
    x = np.random.default_rng(0).normal(size=(5, 7, 63)).astype(np.float32)
    with torch.no_grad():
        full = enc(torch.as_tensor(x)).numpy()
    np.testing.assert_allclose(F.extract_features(enc, x, pooling="last", batch_size=2), full[:, -1], atol=1e-6)
    np.testing.assert_allclose(F.extract_features(enc, x, pooling="mean"), full.mean(axis=1), atol=1e-6)
    with pytest.raises(ValueError, match="pooling"):
        F.extract_features(enc, x, pooling="max")
    with pytest.raises(ValueError, match=r"\[N, T, D\]"):
        F.extract_features(enc, x[0])


def test_extraction_batch_size_changes_no_feature_of_the_paper_encoder():
    # The cache key leaves the batch size out, so a cache written at one size must hold what any other
    # size computes: the paper's touch encoder (MLP + LSTM) at the default (64), at 256 (the old
    # default) and one episode at a time; 150 episodes leave a partial last batch at every size.
    torch.manual_seed(0)
    enc = TouchEncoder()
    x = np.random.default_rng(1).normal(size=(150, 40, 63)).astype(np.float32)
    ref = F.extract_poolings(enc, x, batch_size=1)
    assert F.EXTRACT_BATCH_SIZE == 64
    for size in (F.EXTRACT_BATCH_SIZE, 256):
        got = F.extract_poolings(enc, x, batch_size=size)
        for pooling in F.POOLINGS:
            np.testing.assert_allclose(got[pooling], ref[pooling], rtol=0, atol=1e-5, err_msg=f"{pooling} at {size}")


def test_raw_features_are_mean_and_max_over_time():
    x = np.random.default_rng(1).normal(size=(4, 6, 63)).astype(np.float32)
    r = F.raw_features(x)
    assert r.shape == (4, 126)
    np.testing.assert_allclose(r[:, :63], x.mean(axis=1), rtol=1e-6)
    np.testing.assert_allclose(r[:, 63:], x.max(axis=1))


def test_stack_touch_inputs_concatenates_official_keys():
    ep = {"shadowhand_motor/joints_pos": np.ones((3, 24)), "shadowhand_motor/joints_vel": np.zeros((3, 24)),
          "shadowhand_motor/spatial_touch": np.full((3, 15), 2.0)}
    t = F.stack_touch_inputs([ep])
    assert t.shape == (1, 3, 63) and t.dtype == np.float32 and t[0, 0, 0] == 1 and t[0, 0, -1] == 2
    with pytest.raises(ValueError, match="has no key"):
        F.stack_touch_inputs([{k: v for k, v in ep.items() if "vel" not in k}])
    with pytest.raises(ValueError, match="expected 63"):
        F.stack_touch_inputs([{**ep, "shadowhand_motor/spatial_touch": np.ones((3, 16))}])


def test_feature_cache_is_keyed_by_the_weights_and_the_data(tmp_path):
    torch.manual_seed(0)
    enc = ToyEncoder()
    ckpt = tmp_path / "ckpt.pt"
    x = np.random.default_rng(2).normal(size=(6, 5, 63)).astype(np.float32)
    cache = tmp_path / "cache"
    f1 = F.cached_features(enc, ckpt, x, F.FeatureCache(cache), pooling="last")
    assert len(list(cache.glob("*.npz"))) == 1
    # Every pooling sits in the one entry; another data set is another entry.
    np.testing.assert_array_equal(F.cached_features(enc, ckpt, x, F.FeatureCache(cache), pooling="mean"), F.extract_features(enc, x, pooling="mean"))
    F.cached_features(enc, ckpt, x + 1, F.FeatureCache(cache), pooling="last")
    assert len(list(cache.glob("*.npz"))) == 2
    with torch.no_grad():  # new weights → a new key (never the stale features)
        enc.inp.weight.add_(1.0)
    f4 = F.cached_features(enc, ckpt, x, F.FeatureCache(cache), pooling="last")
    assert len(list(cache.glob("*.npz"))) == 3
    assert not np.allclose(f4, f1)
    assert not list(cache.glob("*.tmp"))


# ----------------------------------------------------------------------------- few-shot MLP

def test_separable_features_reach_full_accuracy():
    x, y = blobs(30, 5, 12, sep=6.0, seed=3)
    test = np.arange(y.size) % 3 == 0
    r = FS.fewshot_frozen(FS.FrozenTask(x[~test], y[~test], x[test], y[test], 5, seed=0), config=FAST)
    assert r.accuracy >= 0.98
    assert r.used_validation and r.n_train == (~test).sum()  # refit on all shots after early stopping


def test_shuffled_labels_reach_chance():
    c = 4
    x, y = blobs(60, c, 12, sep=6.0, seed=4)
    rng = np.random.default_rng(0)
    y_shuffled = rng.permutation(y)
    test = np.arange(y.size) % 2 == 0
    r = FS.fewshot_frozen(FS.FrozenTask(x[~test], y_shuffled[~test], x[test], y_shuffled[test], c, seed=0), config=FAST)
    assert abs(r.accuracy - 1 / c) < 0.12


def test_same_seed_same_result_and_one_shot_has_no_validation():
    x, y = blobs(10, 3, 6, sep=2.0, seed=5)
    one = np.array([np.flatnonzero(y == k)[0] for k in range(3)])
    rest = np.setdiff1d(np.arange(y.size), one)
    r1 = FS.fewshot_frozen(FS.FrozenTask(x[one], y[one], x[rest], y[rest], 3, seed=11), config=FAST)
    r2 = FS.fewshot_frozen(FS.FrozenTask(x[one], y[one], x[rest], y[rest], 3, seed=11), config=FAST)
    assert r1.accuracy == r2.accuracy and np.array_equal(r1.predictions, r2.predictions)
    assert not r1.used_validation and r1.steps == FAST.steps


def test_minibatch_training_works():
    x, y = blobs(20, 4, 8, sep=6.0, seed=6)
    test = np.arange(y.size) % 4 == 0
    cfg = FS.FewShotConfig(hidden=(32, 32), lr=3e-3, steps=200, batch_size=8, val_fraction=0.0)
    r = FS.fewshot_frozen(FS.FrozenTask(x[~test], y[~test], x[test], y[test], 4, seed=0), config=cfg)
    assert r.accuracy >= 0.95 and not r.used_validation


def test_validation_split_is_stratified_and_inside_training():
    y = np.repeat(np.arange(4), 10)
    tr, va = FS.validation_split(y, 0.2, np.random.default_rng(0))
    assert np.intersect1d(tr, va).size == 0 and tr.size + va.size == y.size
    assert np.all(np.bincount(y[va]) == 2)
    assert FS.validation_split(np.repeat(np.arange(4), 3), 0.2, np.random.default_rng(0)) is None


def test_bad_labels_are_rejected():
    x, y = blobs(5, 2, 3, sep=1.0, seed=0)
    with pytest.raises(ValueError, match="labels"):
        FS.fewshot_frozen(FS.FrozenTask(x, y + 5, x, y, 2), config=FAST)
    with pytest.raises(ValueError, match="labels"):
        FS.fewshot_frozen(FS.FrozenTask(x, y[:-1], x, y, 2), config=FAST)


# ----------------------------------------------------------------------------- encoder paths

def sequences(n_per: int, c: int, t: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Class = which block of 5 input channels carries a constant offset (easy for an encoder to learn)."""
    rng = np.random.default_rng(seed)
    y = np.repeat(np.arange(c), n_per)
    x = rng.normal(0, 0.3, size=(y.size, t, 63)).astype(np.float32)
    for j in range(5):
        x[np.arange(y.size), :, y * 5 + j] += 2.0
    return x, y


def test_scratch_encoder_learns_and_is_seeded():
    x, y = sequences(15, 3, 6, seed=7)
    test = np.arange(y.size) % 3 == 0
    cfg = FS.FewShotConfig(hidden=(32, 32), lr=3e-3, encoder_steps=60, encoder_batch_size=16, val_fraction=0.0)
    r1 = FS.fewshot_encoder(ToyEncoder, FS.FrozenTask(x[~test], y[~test], x[test], y[test], 3, seed=1), config=cfg)
    r2 = FS.fewshot_encoder(ToyEncoder, FS.FrozenTask(x[~test], y[~test], x[test], y[test], 3, seed=1), config=cfg)
    assert r1.accuracy >= 0.9
    assert np.array_equal(r1.predictions, r2.predictions)


def test_finetune_does_not_modify_the_pretrained_encoder():
    torch.manual_seed(0)
    pretrained = ToyEncoder()
    before = {k: v.clone() for k, v in pretrained.state_dict().items()}
    x, y = sequences(8, 2, 5, seed=8)
    test = np.arange(y.size) % 2 == 0
    import copy

    task = FS.FrozenTask(x[~test], y[~test], x[test], y[test], 2, seed=0)
    r = FS.fewshot_encoder(lambda: copy.deepcopy(pretrained), task, config=FAST)
    assert 0.0 <= r.accuracy <= 1.0
    for k, v in pretrained.state_dict().items():
        assert torch.equal(v, before[k])


def test_random_encoder_features_depend_only_on_seed():
    x = np.random.default_rng(9).normal(size=(4, 5, 63)).astype(np.float32)
    a = FS.random_encoder_features(ToyEncoder, x, seed=3)
    b = FS.random_encoder_features(ToyEncoder, x, seed=3)
    c = FS.random_encoder_features(ToyEncoder, x, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


# ----------------------------------------------------------------------------- probes

def test_linear_probe_and_knn_on_separable_and_shuffled():
    x, y = blobs(30, 4, 10, sep=5.0, seed=10)
    test = np.arange(y.size) % 3 == 0
    task = FS.FrozenTask(x[~test], y[~test], x[test], y[test], 4)
    assert probes.linear_probe(task, backend="torch").accuracy >= 0.98
    assert probes.knn(task, k=3).accuracy >= 0.98
    ys = np.random.default_rng(1).permutation(y)
    assert abs(probes.knn(FS.FrozenTask(x[~test], ys[~test], x[test], ys[test], 4), k=5).accuracy - 0.25) < 0.15


def test_torch_logistic_regression_matches_sklearn_objective():
    """The torch solver minimises C·ΣCE + ½‖W‖²: its gradient there must vanish."""
    x, y = blobs(15, 3, 5, sep=1.0, seed=11)
    xs = (x - x.mean(0)) / x.std(0)
    w, b = probes._torch_logreg(xs.astype(np.float64), y, 3, c=0.5, max_iter=500)
    wt = torch.tensor(w, requires_grad=True)
    bt = torch.tensor(b, requires_grad=True)
    loss = 0.5 * torch.nn.functional.cross_entropy(torch.tensor(xs, dtype=torch.float64) @ wt + bt,
                                                   torch.tensor(y), reduction="sum") + 0.5 * (wt * wt).sum()
    loss.backward()
    assert wt.grad.abs().max() < 1e-4 and bt.grad.abs().max() < 1e-4


def test_knn_votes_by_cosine():
    train = np.array([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0]])
    ytr = np.array([0, 0, 1])
    test = np.array([[10.0, 0.5], [0.1, 3.0]])  # scale must not matter
    task = FS.FrozenTask(train, ytr, test, np.array([0, 1]), 2)
    assert probes.knn(task, k=1).accuracy == 1.0
    with pytest.raises(ValueError, match="k must"):
        probes.knn(task, k=0)


@pytest.mark.skipif(not probes.sklearn_available(), reason="scikit-learn not installed")
def test_sklearn_and_torch_probe_agree():
    x, y = blobs(20, 3, 6, sep=1.5, seed=12)
    test = np.arange(y.size) % 2 == 0
    task = FS.FrozenTask(x[~test], y[~test], x[test], y[test], 3)
    a, b = probes.linear_probe(task, backend="sklearn"), probes.linear_probe(task, backend="torch")
    assert np.mean(a.predictions == b.predictions) >= 0.97


def test_fewshot_config_rejects_negative_threads():
    with pytest.raises(ValueError, match="num_threads"):
        FS.FewShotConfig(num_threads=-1)


# ----------------------------------------------------------------------------- batched fits, device-side indices

BATCHED = FS.FewShotConfig(hidden=(16, 16), lr=3e-2, steps=60, batch_size=8, eval_every=5, patience=2)


def _hard_tasks(shots: tuple[int, ...], seeds: int, c: int = 3, d: int = 6) -> list[FS.FrozenTask]:
    """Overlapping classes at a high learning rate, so validation losses turn and early stopping varies by seed."""
    out = []
    for k in shots:
        for s in range(seeds):
            x, y = blobs(k + 6, c, d, sep=0.6, seed=100 * k + s)
            train = np.concatenate([np.flatnonzero(y == j)[:k] for j in range(c)])
            test = np.setdiff1d(np.arange(y.size), train)
            out.append(FS.FrozenTask(x[train], y[train], x[test], y[test], c, seed=7 * s + k))
    return out


def _jobs(tasks: list[FS.FrozenTask], config: FS.FewShotConfig, with_val: bool) -> list[fit_loop.FitJob]:
    jobs = []
    for t in tasks:
        p = FS._prepare(t, config, torch.device("cpu"))
        val = (p.x[p.va], p.y[p.va]) if with_val and p.va is not None else None
        x, y = (p.x[p.tr], p.y[p.tr]) if val is not None else (p.x, p.y)
        jobs.append(fit_loop.FitJob(p.fresh(), x, y, config.steps, fit_loop.generator(p.seed, p.x.device), val))
    return jobs


def test_a_batched_group_ends_with_each_separate_fits_weights():
    tasks = _hard_tasks((5, 10), 3)  # 15 and 30 episodes: minibatches of 8 from either
    recipe = fit_loop.FitRecipe(BATCHED.batch_size, BATCHED.lr, BATCHED.eval_every, BATCHED.patience,
                                BATCHED.eval_batch_size)
    for with_val in (True, False):
        separate, grouped = _jobs(tasks, BATCHED, with_val), _jobs(tasks, BATCHED, with_val)
        for j in separate:
            fit_loop.fit(j, recipe)
        stacked.fit_group(grouped, recipe)
        assert [j.used for j in grouped] == [j.used for j in separate]
        if with_val:  # members stopped early at different steps: each left the group with its own best state
            assert len({j.used for j in separate}) > 1 and min(j.used for j in separate) < BATCHED.steps
        for a, b in zip(separate, grouped):
            dw = max(float((p - q).abs().max()) for p, q in zip(a.model.state_dict().values(), b.model.state_dict().values()))
            # bmm and mm sum in different orders: ≤ 1e-6 on AVX-512 (Xeon), 4.1e-6 on AVX2 (AMD EPYC).
            assert dw <= 1e-5


def test_fewshot_frozen_many_equals_fewshot_frozen_task_by_task():
    tasks = _hard_tasks((1, 5, 10), 3)  # 1-shot: full batch, no validation; 5 and 10: carve, early stop, refit
    for config in (BATCHED, dataclasses.replace(BATCHED, refit=False), dataclasses.replace(BATCHED, batch_size=None)):
        alone = [FS.fewshot_frozen(t, config=config) for t in tasks]
        together = FS.fewshot_frozen_many(tasks, config=dataclasses.replace(config, fit_group=4))
        for a, b in zip(alone, together):
            assert np.array_equal(a.predictions, b.predictions) and a.accuracy == b.accuracy
            assert (a.steps, a.used_validation, a.n_train) == (b.steps, b.used_validation, b.n_train)
    with pytest.raises(ValueError, match="fit_group"):
        FS.FewShotConfig(fit_group=0)


def test_minibatch_indices_are_todays_cpu_stream_and_full_batches_skip_the_gather():
    def reference(n, b, steps, gen):  # the draws before indices moved to the generator's device
        perm, pos = torch.randperm(n, generator=gen), 0
        for _ in range(steps):
            if pos + b > n:
                perm, pos = torch.randperm(n, generator=gen), 0
            yield perm[pos: pos + b]
            pos += b

    got = list(fit_loop.batches(23, 5, 12, fit_loop.generator(3, torch.device("cpu"))))
    want = list(reference(23, 5, 12, torch.Generator().manual_seed(3)))
    assert all(torch.equal(a, b) and a.device.type == "cpu" for a, b in zip(got, want)) and len(got) == 12
    assert list(fit_loop.batches(4, 8, 3, torch.Generator())) == [None] * 3
    assert list(fit_loop.batches(4, None, 2, torch.Generator())) == [None] * 2


def test_the_fit_key_names_what_the_fit_depends_on():
    t = _hard_tasks((5,), 1)[0]
    key = FS.frozen_fit_key(t, BATCHED)
    assert key == FS.frozen_fit_key(dataclasses.replace(t), dataclasses.replace(BATCHED, pooling="mean", encoder_steps=3))
    changed = [dataclasses.replace(t, seed=t.seed + 1), dataclasses.replace(t, train_x=t.train_x + 1e-3),
               dataclasses.replace(t, test_y=t.test_y[::-1].copy())]
    assert all(FS.frozen_fit_key(u, BATCHED) != key for u in changed)
    assert FS.frozen_fit_key(t, dataclasses.replace(BATCHED, lr=1e-3)) != key
