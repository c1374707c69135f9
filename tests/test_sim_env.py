"""The dm_env environment: specs, determinism, control, camera, instability."""

import dm_env
import numpy as np
import pytest

from cmtouch.data import schema
from cmtouch.sim.env import (
    EnvConfig,
    HandPhysics,
    SimulationUnstableError,
    TouchEnv,
    random_velocity_policy,
    rollout,
    run_episode,
)
from cmtouch.sim.scene import build_scene


def _grasp(ts):
    a = np.zeros(20)
    a[[3, 4, 6, 7, 9, 10, 13, 14, 16]] = 1.2
    return a


def test_specs_shapes_and_dtypes():
    env = TouchEnv(EnvConfig(objects=(0, 13), episode_steps=5), seed=0)
    spec = env.observation_spec()
    ts = env.reset()
    assert ts.first()
    for key, s in spec.items():
        value = np.asarray(ts.observation[key])
        assert value.shape == s.shape, key
        assert value.dtype == s.dtype, key
    assert ts.observation[schema.JOINTS_POS].shape == (24,) and ts.observation[schema.JOINTS_VEL].shape == (24,)
    assert ts.observation[schema.SPATIAL_TOUCH].shape == (15,) and ts.observation[schema.SPATIAL_TOUCH_GRID].shape == (5, 4, 4, 3)
    assert ts.observation[schema.CAMERA].shape == (64, 64, 3) and ts.observation[schema.CAMERA].dtype == np.uint8
    assert env.action_spec().shape == (20,)
    steps = [ts]
    while not steps[-1].last():
        steps.append(env.step(np.zeros(20)))
    assert len(steps) == 6  # FIRST + 5 transitions
    assert steps[-1].step_type == dm_env.StepType.LAST


def test_same_seed_same_episode():
    def rollout():
        env = TouchEnv(EnvConfig(objects=(13, 20), episode_steps=20), seed=0)
        steps = run_episode(env, random_velocity_policy(np.random.default_rng(3), 1.5), seed=42)
        return steps

    a, b = rollout(), rollout()
    for sa, sb in zip(a, b):
        for key in sa.observation:
            np.testing.assert_array_equal(sa.observation[key], sb.observation[key])
    # Another seed places the object elsewhere (and so, in general, touches differently).
    env = TouchEnv(EnvConfig(objects=(13, 20), episode_steps=1))
    env.reset_to(42)
    first = (env.episode.object_id, env.episode.position.copy())
    env.reset_to(43)
    assert first[0] != env.episode.object_id or not np.allclose(first[1], env.episode.position)


def test_rollout_yields_each_step_with_the_action_as_applied():
    env = TouchEnv(EnvConfig(objects=(22,), episode_steps=6, render=False, max_velocity=1.0), seed=0)
    transitions = list(rollout(env, lambda ts: np.full(20, 3.0), seed=5))
    assert len(transitions) == 6
    assert transitions[0][0].first() and transitions[-1][2].last()
    for (_, _, next_ts), (ts, _, _) in zip(transitions, transitions[1:]):
        assert ts is next_ts  # o_{t+1} is the observation the next action is chosen from
    assert all(np.array_equal(action, np.full(20, 1.0)) and action.dtype == np.float64 for _, action, _ in transitions)
    steps = run_episode(env, lambda ts: np.full(20, 3.0), seed=5)
    assert len(steps) == 7
    for key in steps[-1].observation:
        np.testing.assert_array_equal(steps[-1].observation[key], transitions[-1][2].observation[key])


def test_the_environment_runs_on_dm_control():
    from dm_control import mujoco as dm_mujoco
    from dm_control.rl import control

    env = TouchEnv(EnvConfig(objects=(15,), episode_steps=3, render=False), seed=0)
    assert isinstance(env.task, control.Task)
    ts = env.reset_to(0)
    assert isinstance(env.physics, dm_mujoco.Physics) and env.physics.model.nflex == 1  # a soft prop's flexcomp
    np.testing.assert_array_equal(env.physics.named.data.qpos["robot0:FFJ3"], env.physics.data.qpos[2])
    assert env.physics.legacy_step is False  # plain mj_step, as the collected data were stepped
    steps = [ts] + [env.step(np.full(20, 0.5)) for _ in range(3)]
    assert [s.step_type for s in steps] == [dm_env.StepType.FIRST, dm_env.StepType.MID, dm_env.StepType.MID,
                                            dm_env.StepType.LAST]
    assert steps[-1].discount == 1.0 and env.step_count == 3


def test_reward_counts_fingertips_in_contact():
    env = TouchEnv(EnvConfig(objects=(22,), episode_steps=40, render=False), seed=0)
    steps = run_episode(env, _grasp, seed=1)
    rewards = [s.reward for s in steps[1:]]
    flags = [int(s.observation["contacts"].sum()) for s in steps[1:]]
    assert rewards == flags
    assert max(rewards) >= 2  # a closing grasp touches the prop with several fingertips


def test_velocity_commands_are_tracked_in_free_space():
    phys = HandPhysics(build_scene(None))
    phys.reset_with_object(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    lo, hi = phys.ctrl_range.T
    mid = (lo + hi) / 2
    for _ in range(60):  # move to mid-range, away from joint limits
        phys.step_velocity(np.clip((mid - phys.target) * 1.5, -2, 2))
    for _ in range(30):
        phys.step_velocity(np.zeros(20))
    m = phys.model
    qadr = m.jnt_qposadr[m.actuator_trnid[:, 0]]
    dt = m.opt.timestep * 16
    errors, commands = [], []
    for t in range(90):
        v = 0.5 * np.sin(2 * np.pi * t / 45 + np.arange(20))
        q0 = phys.data.qpos[qadr].copy()
        phys.step_velocity(v)
        if t > 15:
            errors.append((phys.data.qpos[qadr] - q0) / dt - v)
            commands.append(v)
    rel = np.sqrt(np.mean(np.square(errors))) / np.sqrt(np.mean(np.square(commands)))
    # Measured 0.40 (docs/deviations.md): the package's kp=5 servos lag the target.
    assert rel < 0.5, rel
    # The sign of motion always follows the command on average.
    assert np.mean(np.sign(np.array(errors) + np.array(commands)) == np.sign(commands)) > 0.8


def test_camera_sees_the_object():
    env = TouchEnv(EnvConfig(objects=(10,), episode_steps=1), seed=0)
    with_obj = env.reset_to(0).observation[schema.CAMERA].astype(int)
    env.physics.reset_with_object(np.array([0.0, 0.0, -5.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    without = env.physics.render(64).astype(int)
    assert np.abs(with_obj - without).mean() > 1.0
    assert (np.abs(with_obj - without).max(-1) > 30).sum() > 20  # pixels of the object


def _pixel(physics, point):
    """(column, row) of a world point in the 64×64 camera image, or None behind the camera."""
    from cmtouch.sim.scene import CAMERA

    cam = physics.model.camera(CAMERA).id
    rel = physics.data.cam_xmat[cam].reshape(3, 3).T @ (np.asarray(point) - physics.data.cam_xpos[cam])
    if rel[2] >= 0:  # MuJoCo cameras look along their −z
        return None
    f = 32 / np.tan(np.deg2rad(physics.model.cam_fovy[cam]) / 2)
    return 32 + f * rel[0] / -rel[2], 32 - f * rel[1] / -rel[2]


@pytest.mark.slow  # a sweep: every YCB object at four poses (~1.5 s each)
@pytest.mark.parametrize("object_id", range(10))
def test_camera_sees_the_fingertips_and_the_touched_top_of_every_ycb_object(object_id):
    """The touched region — every fingertip and the object's top — is inside the image.

    Aiming at the object frame's origin (the base) put the hand above the image for the tall
    objects (bleach, cracker box, mustard, pitcher, sugar box).
    """
    from cmtouch.sim.hand import FINGERS, distal_geom
    from cmtouch.sim.scene import OBJECT_BODY

    env = TouchEnv(EnvConfig(dataset="ycb", objects=(object_id,), episode_steps=1, render=False), seed=0)
    for pose in (0, 7, 30, 59):
        env.reset_to(pose, object_id=object_id, pose_id=pose)
        m, d = env.physics.model, env.physics.data
        points = [d.geom_xpos[m.geom(distal_geom(f)).id] for f in FINGERS]
        top = d.xpos[m.body(OBJECT_BODY).id].copy()
        top[2] = 0.0  # the environment puts every object's top at z ≈ 0
        for p in [*points, top]:
            px = _pixel(env.physics, p)
            assert px is not None and 0 <= px[0] <= 64 and 0 <= px[1] <= 64, (pose, p, px)


def test_instability_is_raised_or_flagged():
    env = TouchEnv(EnvConfig(objects=(0,), episode_steps=10, render=False), seed=0)
    env.reset()
    env.physics.data.qvel[0] = np.nan
    with pytest.raises(SimulationUnstableError, match="unstable"):
        env.step(np.zeros(20))
    env = TouchEnv(EnvConfig(objects=(0,), episode_steps=10, render=False, on_instability="flag"), seed=0)
    env.reset()
    env.physics.data.qvel[0] = np.nan
    ts = env.step(np.zeros(20))
    assert ts.last() and bool(ts.observation["unstable"])


def test_the_render_setting_changes_edge_pixels_only_never_the_physics():
    def rollout(samples):
        env = TouchEnv(EnvConfig(objects=(13,), episode_steps=12, render_samples=samples), seed=0)
        return run_episode(env, random_velocity_policy(np.random.default_rng(3), 1.5), seed=42)

    default, none = rollout(4), rollout(0)
    for a, b in zip(default, none, strict=True):
        for key in a.observation:
            if key != "camera":
                np.testing.assert_array_equal(a.observation[key], b.observation[key])
    fa = np.stack([s.observation["camera"] for s in default]).astype(int)
    fb = np.stack([s.observation["camera"] for s in none]).astype(int)
    changed = (fa != fb).any(axis=-1).mean()
    assert 0 < changed < 0.5 and np.abs(fa - fb).mean() < 8  # antialiased edges, not another picture
    # 4 is MuJoCo's own default: the configured default renders exactly what the model alone renders.
    from cmtouch.sim.env import HandPhysics
    from cmtouch.sim.scene import build_scene

    plain, four = HandPhysics(build_scene("prop:13")), HandPhysics(build_scene("prop:13"), 4)
    plain.forward()
    four.forward()
    np.testing.assert_array_equal(plain.render(), four.render())
    with pytest.raises(ValueError, match="render_samples"):
        EnvConfig(render_samples=-1)


def test_bad_actions_and_config_are_clear_errors():
    env = TouchEnv(EnvConfig(objects=(0,), render=False), seed=0)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(19))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(20, np.nan))
    with pytest.raises(ValueError, match="unknown dataset"):
        EnvConfig(dataset="cups")
    with pytest.raises(ValueError, match="out of range"):
        TouchEnv(EnvConfig(objects=(99,)))


@pytest.mark.slow
@pytest.mark.parametrize("object_id", range(10))
def test_every_ycb_pose_steps_without_warning(object_id):
    """Every (object, pose) cell: 1 s of random velocity commands, no warning, no NaN."""
    env = TouchEnv(EnvConfig(dataset="ycb", objects=(object_id,), episode_steps=30, render=False), seed=0)
    for pose in range(60):
        steps = run_episode(env, random_velocity_policy(np.random.default_rng(pose), 2.0), seed=pose,
                            object_id=object_id, pose_id=pose)
        assert len(steps) == 31
        assert steps[-1].observation["orientation_id"] == pose
        assert sum(w.number for w in env.physics.data.warning) == 0
        assert np.isfinite(env.physics.data.qpos).all()


def test_ycb_episode_reports_object_and_pose():
    env = TouchEnv(EnvConfig(dataset="ycb", objects=("mug",), episode_steps=3), seed=0)
    ts = env.reset_to(5, "mug", 27)
    assert int(ts.observation["object_id"]) == 4 and int(ts.observation["orientation_id"]) == 27
    # The pose sets the frame's orientation exactly.
    from cmtouch.sim import ycb

    np.testing.assert_allclose(env.physics.object_pose()[1], ycb.pose_quat(27), atol=1e-9)
