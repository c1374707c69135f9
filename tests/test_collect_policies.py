"""Blind exploration policies: registry, blindness, seeding, and that the scripted one touches."""

from __future__ import annotations

import dm_env
import numpy as np
import pytest
import torch

from cmtouch.collect import exploration
from cmtouch.collect.policies import (
    BLIND_KEYS,
    FlexExtendCyclePolicy,
    Policy,
    RandomPolicy,
    ScriptedGraspPolicy,
    blind_observation,
    make_policy,
    policy_names,
    register_policy,
)
from cmtouch.sim.env import EnvConfig, TouchEnv

torch.set_num_threads(1)


def _fake_obs(rng: np.random.Generator, camera: bool) -> dict:
    obs = {
        "shadowhand_motor/joints_pos": rng.uniform(0, 1, 24).astype(np.float32),
        "shadowhand_motor/joints_vel": rng.normal(size=24).astype(np.float32),
        "shadowhand_motor/spatial_touch": rng.random(15).astype(np.float32),
        "contacts": rng.random(5) > 0.5,
    }
    if camera:
        obs["camera"] = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    return obs


def test_registry_names_and_unknown_name_error():
    names = policy_names()
    assert {"random", "scripted", "mpo"} <= set(names)
    with pytest.raises(ValueError, match="unknown policy 'nope'.*random.*scripted"):
        make_policy("nope")
    assert isinstance(make_policy("scripted", noise=0.1), ScriptedGraspPolicy)


def test_flex_extend_cycle_alternates_and_matches_notebook_00s_former_inline_policy():
    policy = FlexExtendCyclePolicy(half_period=45, noise=0.3)
    policy.reset(7)
    ts = dm_env.restart(_fake_obs(np.random.default_rng(0), True))
    actions = np.stack([policy(ts) for _ in range(100)])
    # The policy notebook 00 defined inline, by its joint indices, as the env applied it (clipped to ±2).
    rng = np.random.default_rng(7)
    flex = np.zeros(20)
    flex[[3, 4, 6, 7, 9, 10, 13, 14, 16]] = 1.0
    inline = [(1.0 if (t // 45) % 2 == 0 else -1.0) * flex + rng.normal(0, 0.3, 20) for t in range(100)]
    assert np.array_equal(actions, np.clip(inline, -2.0, 2.0))
    noiseless = FlexExtendCyclePolicy(half_period=3, noise=0.0)
    noiseless.reset(0)
    signs = [noiseless(ts)[3] for _ in range(7)]
    assert signs == [1.0, 1.0, 1.0, -1.0, -1.0, -1.0, 1.0]
    with pytest.raises(ValueError):
        FlexExtendCyclePolicy(half_period=0)


def test_register_policy_adds_a_name():
    class Still(Policy):
        def act(self, observation):
            return np.zeros(20)

    register_policy("still_for_test", Still)
    assert "still_for_test" in policy_names()
    p = make_policy("still_for_test")
    p.reset(0)
    assert np.array_equal(p(dm_env.restart(_fake_obs(np.random.default_rng(0), False))), np.zeros(20))


@pytest.mark.parametrize("name", ["random", "scripted"])
def test_policies_are_blind(name):
    """A camera image in the observation never changes the action."""
    policy = make_policy(name)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        obs = _fake_obs(rng, camera=False)
        policy.reset(seed)
        a = [policy(dm_env.restart(obs)) for _ in range(5)]
        policy.reset(seed)
        cam = {**obs, "camera": np.random.default_rng(99).integers(0, 256, (64, 64, 3), dtype=np.uint8)}
        b = [policy(dm_env.restart(cam)) for _ in range(5)]
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert "camera" not in blind_observation(cam)
    assert set(blind_observation(cam)) <= set(BLIND_KEYS)


def test_actions_respect_the_bound():
    p = ScriptedGraspPolicy(noise=5.0)
    p.reset(0)
    a = np.stack([p(dm_env.restart(_fake_obs(np.random.default_rng(i), False))) for i in range(20)])
    assert a.shape == (20, 20) and np.abs(a).max() <= 2.0


def test_scripted_rejects_bad_arguments():
    with pytest.raises(ValueError, match="randomize"):
        ScriptedGraspPolicy(randomize=2.0)


@pytest.fixture(scope="module")
def env():
    e = TouchEnv(EnvConfig(dataset="props", objects=(0, 22), episode_steps=60, render=False), seed=0)
    yield e
    e.close()


def test_same_seed_same_actions_and_episode(env):
    def rollout(seed):
        out = exploration.run_policy_episode(env, ScriptedGraspPolicy(), 0, 3, seed)
        return out["inputs"], out["contacts"]

    a, ca = rollout(1)
    b, cb = rollout(1)
    c, _ = rollout(2)
    assert np.array_equal(a, b) and np.array_equal(ca, cb)
    assert not np.array_equal(a, c)


def test_scripted_touches_more_than_random(env):
    counts = {}
    for name, factory in (("random", RandomPolicy), ("scripted", ScriptedGraspPolicy)):
        policy = factory()
        counts[name] = sum(int(exploration.run_policy_episode(env, policy, c, 0, 0)["contacts"].sum()) for c in (0, 22))
    assert counts["scripted"] > 3 * max(1, counts["random"])


def test_compare_policies_table(env):
    df = exploration.compare_policies({"random": RandomPolicy, "scripted": ScriptedGraspPolicy}, objects=(22,),
                              episodes_per_object=1, episode_steps=40, progress=False)
    assert list(df.index) == ["random", "scripted"]
    assert {"frac_ge1", "frac_ge3", "rate_th", "coverage"} <= set(df.columns)
    assert ((df[["frac_ge1", "frac_ge3", "coverage"]] >= 0) & (df[["frac_ge1", "frac_ge3", "coverage"]] <= 1)).all().all()
    assert df.loc["scripted", "frac_ge1"] >= df.loc["scripted", "frac_ge3"]
    assert df.loc["scripted", "coverage"] > df.loc["random", "coverage"]


def test_coverage_definition():
    pts = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0]])
    assert exploration.coverage(pts, np.zeros((0, 3))) == 0.0
    assert exploration.coverage(pts, np.array([[0.0, 0, 0.002]])) == 0.25
    assert exploration.coverage(pts, np.array([[0.0, 0, 0.004]])) == 0.0  # beyond 3 mm
    cube = exploration.surface_points("props", 0, n=500)  # 3 cm cube, bottom centre at 0
    assert cube.shape == (500, 3)
    assert np.allclose(cube.min(0), [-0.015, -0.015, 0.0], atol=1e-3)
    assert np.allclose(cube.max(0), [0.015, 0.015, 0.03], atol=1e-3)


def test_generate_episodes_cache_extends(tmp_path):
    cfg = exploration.GenerationConfig(policy="scripted", episode_steps=8)
    a = exploration.generate_episodes(cfg, [0], 2, cache_dir=tmp_path, progress=False)
    b = exploration.generate_episodes(cfg, [0], 3, cache_dir=tmp_path, progress=False)
    assert a["inputs"].shape == (2, 8, 63) and b["inputs"].shape == (3, 8, 63)
    assert np.array_equal(a["inputs"], b["inputs"][:2])
    c = exploration.generate_episodes(cfg, [0], 3, progress=False)  # no cache: same numbers
    assert np.array_equal(b["inputs"], c["inputs"])
    with pytest.raises(ValueError, match="per_class"):
        exploration.generate_episodes(cfg, [0], 0)
