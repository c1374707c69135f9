"""The seven objectives: losses vs plain reference code, pair sampling rules, registry, learning."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cmtouch.data.schema import touch_input
from cmtouch.data.synthetic import synthetic_paired_episodes
from cmtouch.models.touch import Normalizer, TouchEncoder
from cmtouch.models.vision import VisionEncoder
from cmtouch.objectives import (
    LEARNING_RATES,
    LatentBatch,
    UnknownObjectiveError,
    canonical_name,
    get_objective,
    learning_rate,
)
from cmtouch.objectives.cmc import cmc_loss
from cmtouch.objectives.cmdc import INTERVALS, cmdc_loss, distance_class, sample_cmdc_pairs
from cmtouch.objectives.gen import gen_loss
from cmtouch.objectives.l3 import l3_loss, sample_l3_pairs
from cmtouch.objectives.tcn import tcn_loss

torch.set_num_threads(1)
D = 6


def _random_batch(B: int = 3, T: int = 9, K: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(B, K, D, generator=g, dtype=torch.float64)
    x = torch.randn(B, T, D, generator=g, dtype=torch.float64)
    steps = torch.stack([torch.randperm(T, generator=g)[:K].sort().values for _ in range(B)])
    return v, x, steps


def _ce(logits: list[float], target: int) -> float:
    m = max(logits)
    return -(logits[target] - m - math.log(sum(math.exp(l - m) for l in logits)))


def _dot(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float(sum(float(a[i]) * float(b[i]) for i in range(len(a))))


# ---------------------------------------------------------------- references


def test_tcn_matches_reference() -> None:
    v, x, steps = _random_batch()
    B, K = steps.shape
    total, n = 0.0, 0
    for b in range(B):
        for m in range(K):
            a = x[b, steps[b, m]]
            tv = _ce([_dot(a, v[b, j]) for j in range(K)], m)
            vt = _ce([_dot(v[b, m], x[b, steps[b, j]]) for j in range(K)], m)
            total += 0.5 * (tv + vt)
            n += 1
    assert float(tcn_loss(v, x, steps)) == pytest.approx(total / n, rel=1e-9)
    with pytest.raises(ValueError, match="K=1"):
        tcn_loss(v[:, :1], x, steps[:, :1])


def test_cmc_matches_reference() -> None:
    v, x, steps = _random_batch()
    B, K = steps.shape
    flat_v = [v[b, k] for b in range(B) for k in range(K)]
    flat_x = [x[b, steps[b, k]] for b in range(B) for k in range(K)]
    total = 0.0
    for m in range(B * K):
        tv = _ce([_dot(flat_x[m], q) for q in flat_v], m)
        vt = _ce([_dot(flat_v[m], q) for q in flat_x], m)
        total += 0.5 * (tv + vt)
    assert float(cmc_loss(v, x, steps)) == pytest.approx(total / (B * K), rel=1e-9)
    # negatives across sequences: CMC differs from TCN whenever B > 1
    assert float(cmc_loss(v, x, steps)) != pytest.approx(float(tcn_loss(v, x, steps)))


@pytest.mark.parametrize("name, n_pred", [("cpc", 20), ("cpc_h", 41)])
def test_cpc_predictor_count_and_reference(name: str, n_pred: int) -> None:
    obj = get_objective(name, latent_dim=D).double()
    assert len(obj.predictors) == n_pred
    assert obj.offsets == (tuple(range(1, 21)) if name == "cpc" else tuple(range(-20, 21)))
    assert all(p.in_features == D and p.out_features == D for p in obj.predictors)
    v, x, steps = _random_batch(B=2, T=25, K=5, seed=1)
    B, K = steps.shape
    T = x.shape[1]
    flat_v = [v[b, k] for b in range(B) for k in range(K)]
    per_k = []
    for k, pred in zip(obj.offsets, obj.predictors):
        terms = []
        for b in range(B):
            for m in range(K):
                src = int(steps[b, m]) - k
                if 0 <= src < T:
                    vh = pred(x[b, src])
                    terms.append(_ce([_dot(vh, q) for q in flat_v], b * K + m))
        if terms:
            per_k.append(sum(terms) / len(terms))
    want = sum(per_k) / len(per_k)
    got = obj(LatentBatch(x=x, v_steps=steps, v=v))
    assert float(got.detach()) == pytest.approx(want, rel=1e-9)


def test_cpc_every_predictor_gets_a_gradient_even_without_valid_pairs() -> None:
    obj = get_objective("cpc", latent_dim=D).double()
    v, x, steps = _random_batch(B=2, T=4, K=2)  # offsets > 3 never fit
    v.requires_grad_(True)
    obj(LatentBatch(x=x, v_steps=steps, v=v)).backward()
    assert all(p.weight.grad is not None for p in obj.predictors)
    assert float(obj.predictors[0].weight.grad.abs().sum()) > 0
    assert float(obj.predictors[10].weight.grad.abs().sum()) == 0


def test_l3_pairs_and_reference() -> None:
    B, T, K = 4, 10, 6
    _, _, steps = _random_batch(B=B, T=T, K=K, seed=2)
    pairs = sample_l3_pairs(steps, T, torch.Generator().manual_seed(0))
    n = B * K
    assert len(pairs.label) == 2 * n and float(pairs.label.sum()) == n  # 1 : 1
    pos, neg = pairs.label == 1, pairs.label == 0
    seq_of = pairs.v_index // K
    step_of = steps.reshape(-1)[pairs.v_index]
    assert torch.equal(pairs.x_seq[pos], seq_of[pos]) and torch.equal(pairs.x_step[pos], step_of[pos])
    within = neg & (pairs.x_seq == seq_of)
    across = neg & (pairs.x_seq != seq_of)
    assert int(within.sum()) == n // 2 and int(across.sum()) == n - n // 2
    assert bool((pairs.x_step[within] != step_of[within]).all())  # i ≠ j
    assert sorted(pairs.v_index[neg].tolist()) == list(range(n))  # every anchor once negative
    one = sample_l3_pairs(steps[:1], T, torch.Generator().manual_seed(0))
    assert bool((one.x_seq == 0).all())  # B = 1: all negatives within the episode
    with pytest.raises(ValueError, match="negatives"):
        sample_l3_pairs(torch.zeros(1, 1, dtype=torch.int64), 1)

    obj = get_objective("l3", latent_dim=D, head_hidden=5).double()
    v, x, steps = _random_batch(B=B, T=T, K=K, seed=3)
    pairs = sample_l3_pairs(steps, T, torch.Generator().manual_seed(1))
    total = 0.0
    for p in range(len(pairs.label)):
        b, k = divmod(int(pairs.v_index[p]), K)
        z = float(obj.head(torch.cat([v[b, k], x[pairs.x_seq[p], pairs.x_step[p]]])).detach())
        y = float(pairs.label[p])
        total += -(y * math.log(1 / (1 + math.exp(-z))) + (1 - y) * math.log(1 - 1 / (1 + math.exp(-z))))
    assert float(l3_loss(obj.head, v, x, pairs).detach()) == pytest.approx(total / len(pairs.label), rel=1e-9)


def test_cmdc_interval_edges() -> None:
    d = torch.tensor([0, 1, 2, 3, 4, 5, 6, 199, 200])
    assert distance_class(d).tolist() == [0, 1, 2, 2, 3, 3, 4, 4, 4]
    assert INTERVALS == ((0, 0), (1, 1), (2, 3), (4, 5), (6, 200))
    for bad in (-1, 201):
        with pytest.raises(ValueError, match="distances"):
            distance_class(bad)


def test_cmdc_pairs_balanced_and_reference() -> None:
    B, T, K = 3, 40, 10
    _, _, steps = _random_batch(B=B, T=T, K=K, seed=4)
    pairs = sample_cmdc_pairs(steps, T, torch.Generator().manual_seed(0))
    counts = torch.bincount(pairs.label, minlength=5)
    assert counts.sum() == B * K and int(counts.max() - counts.min()) <= 1
    assert torch.equal(pairs.x_seq, pairs.v_index // K)  # same sequence
    j = steps.reshape(-1)[pairs.v_index]
    assert torch.equal(distance_class((pairs.x_step - j).abs()), pairs.label)
    assert bool(((pairs.x_step >= 0) & (pairs.x_step < T)).all())
    # T = 5: distance >= 6 is impossible, so class 4 is left out of the balance
    short = torch.tensor([[0, 2, 4]])
    sp = sample_cmdc_pairs(short, 5, torch.Generator().manual_seed(0))
    assert 4 not in sp.label.tolist() and torch.equal(distance_class((sp.x_step - short[0][sp.v_index]).abs()), sp.label)

    obj = get_objective("cmdc", latent_dim=D, head_hidden=5).double()
    v, x, steps = _random_batch(B=B, T=T, K=K, seed=5)
    pairs = sample_cmdc_pairs(steps, T, torch.Generator().manual_seed(1))
    total = 0.0
    for p in range(len(pairs.label)):
        b, k = divmod(int(pairs.v_index[p]), K)
        logits = obj.head(v[b, k] * x[pairs.x_seq[p], pairs.x_step[p]]).detach().tolist()
        total += _ce(logits, int(pairs.label[p]))
    assert float(cmdc_loss(obj.head, v, x, pairs).detach()) == pytest.approx(total / len(pairs.label), rel=1e-9)


def test_gen_matches_reference() -> None:
    obj = get_objective("gen", latent_dim=D, decoder_channels=(4, 4), channels_last=False).double()
    assert obj.uses_vision is False and obj.uses_frames is True
    _, x, steps = _random_batch(B=2, T=6, K=3)
    frames = torch.randint(0, 256, (2, 3, 8, 8, 3), dtype=torch.uint8)
    total = 0.0
    for b in range(2):
        for k in range(3):
            rec = obj.decoder(x[b, steps[b, k]][None])[0]
            total += float(((rec - (frames[b, k].double() / 255 - 0.5)) ** 2).mean().detach())
    assert float(gen_loss(obj.decoder, x, steps, frames).detach()) == pytest.approx(total / 6, rel=1e-6)
    with pytest.raises(ValueError, match="frames"):
        obj(LatentBatch(x=x, v_steps=steps))


# ---------------------------------------------------------------- registry


def test_registry_names_and_learning_rates() -> None:
    spellings = {
        "l3": ["L3-net", "l3net", "L^3-NET", "l3"], "cmdc": ["CMDC"], "tcn": ["TCN"], "cmc": ["cmc"],
        "cpc": ["CM-CPC", "cm_cpc", "cpc"], "cpc_h": ["CM-CPC-H", "cpc_h", "cpc-h"], "gen": ["CM-GEN", "gen"],
    }
    for canon, names in spellings.items():
        for n in names:
            assert canonical_name(n) == canon
        assert get_objective(names[0], latent_dim=8, head_hidden=4, decoder_channels=(4,)).name == canon
    assert learning_rate("CM-GEN") == 1e-3 and learning_rate("tcn") == 1e-4
    assert set(LEARNING_RATES) == set(spellings)
    with pytest.raises(UnknownObjectiveError, match="valid: l3 .*cpc_h") as err:
        get_objective("simclr")
    assert isinstance(err.value, ValueError)
    heads = get_objective("l3").head
    assert [m.out_features for m in heads if isinstance(m, torch.nn.Linear)] == [256, 256, 1] and heads[0].in_features == 256
    assert [m.out_features for m in get_objective("cmdc").head if isinstance(m, torch.nn.Linear)] == [256, 256, 5]


def test_latent_batch_validation() -> None:
    x = torch.zeros(2, 5, 3)
    with pytest.raises(ValueError, match="v_steps"):
        LatentBatch(x=x, v_steps=torch.tensor([[0, 5], [1, 2]]))
    with pytest.raises(ValueError, match="v must be"):
        LatentBatch(x=x, v_steps=torch.tensor([[0, 1], [1, 2]]), v=torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match="needs vision"):
        get_objective("tcn")(LatentBatch(x=x, v_steps=torch.tensor([[0, 1], [1, 2]])))


# ---------------------------------------------------------------- learning on paired data


@pytest.fixture(scope="module")
def paired_data() -> tuple[torch.Tensor, torch.Tensor]:
    eps = synthetic_paired_episodes(6, 16, seed=0, image_size=16)
    touch = torch.from_numpy(np.stack([touch_input(e) for e in eps]))
    frames = torch.from_numpy(np.stack([e["camera"] for e in eps]))
    return touch, frames


# Steps to learn on the tiny paired data; the classification heads (L3, CMDC) need more.
_LEARN_STEPS = {"l3": 100, "cmdc": 200, "tcn": 40, "cmc": 40, "cpc": 40, "cpc_h": 40, "gen": 40}


@pytest.mark.parametrize("name", list(_LEARN_STEPS))
def test_objective_learns_and_trains_the_right_encoders(name: str, paired_data: tuple[torch.Tensor, torch.Tensor]) -> None:
    touch, frames = paired_data
    torch.manual_seed(0)
    norm = Normalizer.from_arrays(list(touch.numpy()))
    tenc = TouchEncoder(63, (32, 16))
    venc = VisionEncoder(16, (4, 8), image_size=16)
    obj = get_objective(name, latent_dim=16, head_hidden=32, decoder_channels=(8, 8, 4))
    params = list(tenc.parameters()) + list(venc.parameters()) + list(obj.parameters())
    opt = torch.optim.Adam(params, lr=3e-3)
    B, T, K = touch.shape[0], touch.shape[1], 8

    def loss_at(seed: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        steps = torch.stack([torch.randperm(T, generator=g)[:K].sort().values for _ in range(B)])
        fr = frames[torch.arange(B)[:, None], steps]
        x = tenc(norm(touch))
        v = venc(fr) if obj.uses_vision else None
        return obj(LatentBatch(x=x, v_steps=steps, v=v, frames=fr if obj.uses_frames else None), g)

    def held_out() -> float:  # same vision steps and pairs before and after training
        with torch.no_grad():
            return float(np.mean([float(loss_at(10_000 + i)) for i in range(4)]))

    before = held_out()
    for step in range(_LEARN_STEPS[name]):
        loss = loss_at(step)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            assert all(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in tenc.parameters())
            if obj.uses_vision:
                assert all(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in venc.parameters())
            else:
                assert all(p.grad is None for p in venc.parameters())
            assert all(p.grad is not None for p in obj.parameters())
            if name == "gen":
                assert float(obj.decoder.fc.weight.grad.abs().sum()) > 0
        opt.step()
    after = held_out()
    assert after < 0.9 * before, f"{name}: held-out loss {before:.4f} → {after:.4f}"


# ---------------------------------------------------------------- device paths (no host reads), checked on the CPU


@pytest.mark.parametrize("name", ["cpc", "cpc_h"])
def test_cpc_device_path_equals_host_path(name: str) -> None:
    """The all-on-device CPC (batched scores, counts as tensors) gives the host-planned loss and gradients."""
    from cmtouch.objectives.cpc import _device_planned_loss, cpc_loss

    obj = get_objective(name, latent_dim=D).double()
    for B, T, K, seed in [(2, 25, 5, 1), (3, 12, 12, 2), (2, 4, 2, 3)]:  # the last leaves most offsets without pairs
        v, x, steps = _random_batch(B=B, T=T, K=K, seed=seed)
        v.requires_grad_(True)
        host = cpc_loss(obj.predictors, obj.offsets, v, x, steps)
        (g_host,) = torch.autograd.grad(host, v)
        dev = _device_planned_loss(obj.predictors, obj.offsets, v, x, steps)
        (g_dev,) = torch.autograd.grad(dev, v)
        assert float(dev.detach()) == pytest.approx(float(host.detach()), rel=1e-12)
        torch.testing.assert_close(g_dev, g_host, rtol=1e-10, atol=1e-12)


def test_cmdc_device_sampler_follows_the_rules() -> None:
    """The device sampler: balanced classes, one sequence per pair, distances in the labelled interval."""
    from cmtouch.objectives.cmdc import _sample_on_device

    B, T, K = 3, 40, 10
    _, _, steps = _random_batch(B=B, T=T, K=K, seed=4)
    for seed in range(5):
        pairs = _sample_on_device(steps, T, torch.Generator().manual_seed(seed))
        counts = torch.bincount(pairs.label, minlength=5)
        assert counts.sum() == B * K and int(counts.max() - counts.min()) <= 1
        assert torch.equal(pairs.x_seq, pairs.v_index // K)
        j = steps.reshape(-1)[pairs.v_index]
        assert torch.equal(distance_class((pairs.x_step - j).abs()), pairs.label)
    short = torch.tensor([[0, 2, 4]])
    sp = _sample_on_device(short, 5, torch.Generator().manual_seed(0))
    assert 4 not in sp.label.tolist() and torch.equal(distance_class((sp.x_step - short[0][sp.v_index]).abs()), sp.label)
    # anchors and steps are drawn over all that fit: over many draws each feasible (anchor, step) shows up
    seen = set()
    for seed in range(200):
        p = _sample_on_device(short, 5, torch.Generator().manual_seed(seed))
        seen |= {(int(a), int(s)) for a, s in zip(p.v_index, p.x_step)}
    assert {(0, 0), (1, 2), (2, 4), (0, 4), (2, 0), (1, 1), (1, 3)} <= seen


def test_config_problems_live_beside_their_objective() -> None:
    from types import SimpleNamespace

    from cmtouch.objectives import config_problems

    ok = SimpleNamespace(k=10, image_size=64, decoder_channels=(256, 128, 64, 32, 16))
    assert all(config_problems(name, ok) == [] for name in ("l3", "cmdc", "tcn", "cmc", "cpc", "cpc_h", "gen"))
    assert config_problems("TCN", SimpleNamespace(k=1, image_size=64, decoder_channels=())) == [
        "tcn needs vision_steps >= 2 (negatives come from the sampled steps)"]
    assert config_problems("cmc", SimpleNamespace(k=1, image_size=64, decoder_channels=())) == []
    assert config_problems("CM-GEN", SimpleNamespace(k=10, image_size=32, decoder_channels=(4, 4))) == [
        "the gen decoder makes 8-pixel frames, image_size is 32"]


def test_registry_tables_derive_from_one_entry_each() -> None:
    from cmtouch.objectives.registry import OBJECTIVES, PAPER_NAMES, SPECS

    assert OBJECTIVES == tuple(s.name for s in SPECS) == ("l3", "cmdc", "tcn", "cmc", "cpc", "cpc_h", "gen")
    assert PAPER_NAMES == {"l3": "L3-net", "cmdc": "CMDC", "tcn": "TCN", "cmc": "CMC",
                           "cpc": "CM-CPC", "cpc_h": "CM-CPC-H", "gen": "CM-GEN"}
    for s in SPECS:
        built = get_objective(s.name, latent_dim=8, head_hidden=4, decoder_channels=(4,))
        assert isinstance(built, s.cls) and built.name == s.name
        assert canonical_name(s.paper_name) == s.name
