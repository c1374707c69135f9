"""The touch-exploration environment: a ``dm_env.Environment``.

Structure follows dm_control: :class:`HandPhysics` wraps a compiled scene
with named accessors (joint positions, touch, camera), :class:`ExplorationTask`
places the object and computes the reward, and :class:`TouchEnv` ties them
into the ``dm_env`` interface. (dm_control's own ``Physics`` does not run on
MuJoCo 4.0.1 — it fails reading ``MjData.warning`` — so this module
re-implements the small part of it we need.)

Control is the paper's: a 20-d action of joint velocities (rad/s) at 30 Hz.
Each step integrates the action into the position targets of the hand's
servos (clipped to their ranges) and runs :data:`SUBSTEPS` physics steps.

Observation keys follow the official release:
``shadowhand_motor/joints_pos`` (24), ``shadowhand_motor/joints_vel`` (24),
``shadowhand_motor/spatial_touch`` (15 = 5 fingertips × 3, abs-summed over
the 4×4 grid), ``camera`` (64×64×3 uint8), plus ``spatial_touch_grid``
(5×4×4×3 raw taxels), ``object_id``, ``orientation_id`` (−1 for props),
``contacts`` (5 bools) and ``unstable``. Reward = number of fingertips in
contact with the object.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import dm_env
import mujoco
import numpy as np
from dm_env import specs

from cmtouch.data import schema
from cmtouch.data.objects import NUM_POSES, NUM_YCB_CLASSES, ycb_object_id
from cmtouch.sim import props as props_lib
from cmtouch.sim.hand import NUM_ACTUATORS, NUM_FINGERS, NUM_JOINTS
from cmtouch.sim.scene import (
    CAMERA,
    IMAGE_SIZE,
    OBJECT_BODY,
    SUBSTEPS,
    Scene,
    build_scene,
    object_key,
    object_top,
)
from cmtouch.sim.touch import CHANNELS, GRID, TouchSensor, reduce_grid


class SimulationUnstableError(RuntimeError):
    """The physics diverged (NaN/Inf state or a MuJoCo warning)."""


@dataclass(frozen=True)
class EnvConfig:
    """Configuration of :class:`TouchEnv`.

    Attributes:
      dataset: ``"props"`` (48 classes) or ``"ycb"`` (10 objects × 60 poses).
      objects: class ids (or YCB names) to draw from; ``None`` = all.
      poses: YCB pose ids to draw from; ``None`` = all 60 (ignored for props).
      episode_steps: control steps per episode (paper: 200).
      render: whether observations include the camera image.
      image_size: camera image side in pixels (paper: 64).
      max_velocity: bound of each action component (rad/s).
      position_jitter: half-width (m) of the uniform x/y jitter of the object.
        Default 2 mm; the MPO agent trained under 8 mm (``train_policy``).
      height_jitter: half-width (m) of the uniform jitter of the object's top.
        Default 1 mm (trained under 4 mm). Measured (docs/informativeness.md,
        48 props, 30 episodes a class): 8/4 mm → 60.8 %, 2/1 mm → 84.6 % —
        a 4 mm shift of the top is most of a size step (5 mm), so wide jitter
        made neighbouring sizes indistinguishable.
      yaw_range: half-width (rad) of the uniform yaw of props about the
        vertical (YCB objects keep their pose's orientation exactly).
      on_instability: ``"raise"`` (:class:`SimulationUnstableError`) or
        ``"flag"`` (observation ``unstable`` = True and the episode ends).
    """

    dataset: str = "props"
    objects: tuple[int | str, ...] | None = None
    poses: tuple[int, ...] | None = None
    episode_steps: int = 200
    render: bool = True
    image_size: int = IMAGE_SIZE
    max_velocity: float = 2.0
    position_jitter: float = 0.002
    height_jitter: float = 0.001
    yaw_range: float = np.pi
    on_instability: str = "raise"

    def __post_init__(self) -> None:
        if self.dataset not in ("props", "ycb"):
            raise ValueError(f"unknown dataset {self.dataset!r}; valid: props, ycb")
        if self.on_instability not in ("raise", "flag"):
            raise ValueError(f"on_instability must be 'raise' or 'flag', not {self.on_instability!r}")
        if self.episode_steps < 1:
            raise ValueError(f"episode_steps must be ≥ 1, got {self.episode_steps}")
        if self.max_velocity <= 0:
            raise ValueError(f"max_velocity must be > 0, got {self.max_velocity}")


class HandPhysics:
    """A compiled scene plus its state, with named accessors.

    Args:
      scene: the compiled :class:`~cmtouch.sim.scene.Scene`.
    """

    def __init__(self, scene: Scene):
        self.scene = scene
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        m = self.model
        hand_joints = [j for j in range(m.njnt) if m.joint(j).name.startswith("robot0:")]
        if len(hand_joints) != NUM_JOINTS or m.nu != NUM_ACTUATORS:
            raise RuntimeError(f"expected {NUM_JOINTS} hand joints and {NUM_ACTUATORS} actuators")
        self.joint_names = [m.joint(j).name for j in hand_joints]
        self._qadr = m.jnt_qposadr[hand_joints]
        self._vadr = m.jnt_dofadr[hand_joints]
        self.actuator_names = [m.actuator(a).name for a in range(m.nu)]
        self._act_qadr = m.jnt_qposadr[m.actuator_trnid[:, 0]]
        self.ctrl_range = m.actuator_ctrlrange.copy()
        self.touch = TouchSensor(m, scene.object_geoms, scene.object_flexes)
        self._object_body = m.body(OBJECT_BODY).id
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.target = np.zeros(m.nu)

    # -- state -------------------------------------------------------------
    def reset(self, object_pos: np.ndarray, object_quat: np.ndarray) -> None:
        """Resets the state and places the object's frame."""
        mujoco.mj_resetData(self.model, self.data)
        self.model.body_pos[self._object_body] = object_pos
        self.model.body_quat[self._object_body] = object_quat
        mujoco.mj_forward(self.model, self.data)
        self.target = np.clip(self.data.qpos[self._act_qadr], *self.ctrl_range.T)

    def step(self, velocity: np.ndarray, substeps: int = SUBSTEPS) -> bool:
        """Integrates a joint-velocity command for one control period.

        Args:
          velocity: [20] actuator-joint velocities (rad/s).
          substeps: physics steps per control step.

        Returns:
          True if the simulation stayed stable.
        """
        dt = self.model.opt.timestep * substeps
        self.target = np.clip(self.target + velocity * dt, *self.ctrl_range.T)
        self.data.ctrl[:] = self.target
        before = self._warning_count()
        for _ in range(substeps):
            mujoco.mj_step(self.model, self.data)
        finite = np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all()
        return bool(finite and self._warning_count() == before)

    def _warning_count(self) -> int:
        return int(self.data.warning.number.sum())

    # -- named accessors ---------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """[24] hand joint angles (rad), in :attr:`joint_names` order."""
        return self.data.qpos[self._qadr].astype(np.float32)

    def joint_velocities(self) -> np.ndarray:
        """[24] hand joint velocities (rad/s)."""
        return self.data.qvel[self._vadr].astype(np.float32)

    def actuator_joint_velocities(self) -> np.ndarray:
        """[20] velocities of the joints the actuators drive (rad/s)."""
        m = self.model
        return self.data.qvel[m.jnt_dofadr[m.actuator_trnid[:, 0]]].copy()

    def touch_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(float32 [5,4,4,3] taxel forces, bool [5] object contact flags)."""
        return self.touch.read(self.data)

    def render(self, height: int = IMAGE_SIZE, width: int | None = None, camera: str = CAMERA) -> np.ndarray:
        """Renders a camera image (uint8 [H, W, 3]); renderers are cached per size."""
        width = width or height
        key = (height, width)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, height, width)
        renderer = self._renderers[key]
        renderer.update_scene(self.data, camera=camera)
        return renderer.render().copy()

    def place_object(self, position: np.ndarray) -> None:
        """Moves the object's frame (keeping its orientation) and recomputes the state."""
        self.model.body_pos[self._object_body] = position
        mujoco.mj_forward(self.model, self.data)

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position and quaternion of the object's frame."""
        return self.data.xpos[self._object_body].copy(), self.data.xquat[self._object_body].copy()

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


@dataclass
class EpisodeSpec:
    """What one episode presents: object, pose and placement.

    Attributes:
      object_id: class id in its dataset.
      pose_id: YCB pose id 0..59, −1 for props.
      position: world position of the object's frame.
      quat: world orientation of the object's frame (w, x, y, z).
    """

    object_id: int
    pose_id: int
    position: np.ndarray = field(repr=False)
    quat: np.ndarray = field(repr=False)


class ExplorationTask:
    """Places the object for an episode and scores touch.

    Args:
      config: the environment configuration.
    """

    def __init__(self, config: EnvConfig):
        self.config = config
        if config.dataset == "props":
            ids = config.objects if config.objects is not None else range(props_lib.NUM_PROPS)
            self.object_ids = [props_lib.prop(int(i)).class_id for i in ids]
            self.pose_ids = [-1]
        else:
            ids = config.objects if config.objects is not None else range(NUM_YCB_CLASSES)
            self.object_ids = [ycb_object_id(i) for i in ids]
            self.pose_ids = list(config.poses) if config.poses is not None else list(range(NUM_POSES))
            for p in self.pose_ids:
                if not 0 <= int(p) < NUM_POSES:
                    raise ValueError(f"YCB pose id {p} out of range 0..{NUM_POSES - 1}")

    def sample(self, rng: np.random.Generator, object_id: int | None = None,
               pose_id: int | None = None) -> EpisodeSpec:
        """Draws an episode's object, pose and placement.

        Args:
          rng: the episode's random generator.
          object_id: fixed object (else drawn uniformly from the task's set).
          pose_id: fixed YCB pose (else drawn uniformly).

        Returns:
          The :class:`EpisodeSpec`.
        """
        cfg = self.config
        obj = int(rng.choice(self.object_ids)) if object_id is None else int(object_id)
        jitter = rng.uniform(-1, 1, size=3) * (cfg.position_jitter, cfg.position_jitter, cfg.height_jitter)
        if cfg.dataset == "props":
            yaw = rng.uniform(-cfg.yaw_range, cfg.yaw_range)
            quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            top = object_top("props", obj)
            pose = -1
        else:
            from cmtouch.sim import ycb

            pose = int(rng.choice(self.pose_ids)) if pose_id is None else int(pose_id)
            quat = ycb.pose_quat(pose)
            top = object_top("ycb", obj, pose)
        # The frame is lowered so the object's top lies at z ≈ 0, in reach.
        position = np.array([jitter[0], jitter[1], -top + jitter[2]])
        return EpisodeSpec(obj, pose, position, quat)

    @staticmethod
    def reward(contacts: np.ndarray) -> float:
        """The paper's reward: the number of fingertips touching the object."""
        return float(np.count_nonzero(contacts))


class TouchEnv(dm_env.Environment):
    """The blind-exploration environment of the study.

    Args:
      config: an :class:`EnvConfig`.
      seed: root seed; :meth:`reset` draws episodes from it in sequence.
    """

    def __init__(self, config: EnvConfig = EnvConfig(), seed: int = 0):
        self.config = config
        self.task = ExplorationTask(config)
        self._rng = np.random.default_rng(seed)
        self._physics_cache: dict[str, HandPhysics] = {}
        self.physics: HandPhysics | None = None
        self.episode: EpisodeSpec | None = None
        self._t = 0
        self._done = True

    # -- dm_env interface --------------------------------------------------
    def reset(self) -> dm_env.TimeStep:
        """Starts an episode drawn from the environment's own generator."""
        return self.reset_to(seed=int(self._rng.integers(2**63)))

    def reset_to(self, seed: int, object_id: int | str | None = None, pose_id: int | None = None) -> dm_env.TimeStep:
        """Starts an episode that is a pure function of its arguments.

        Args:
          seed: the episode's seed (placement jitter, drawn object/pose).
          object_id: the object (class id, or YCB name); drawn if None.
          pose_id: the YCB pose; drawn if None.

        Returns:
          The FIRST :class:`dm_env.TimeStep`.
        """
        rng = np.random.default_rng(seed)
        if object_id is not None and self.config.dataset == "ycb":
            object_id = ycb_object_id(object_id)
        self.episode = self.task.sample(rng, None if object_id is None else int(object_id), pose_id)
        self.physics = self._physics_for(self.episode.object_id)
        self.physics.reset(self.episode.position, self.episode.quat)
        self._t, self._done = 0, False
        return dm_env.restart(self._observation(unstable=False))

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        """Applies one velocity command for 1/30 s."""
        if self._done or self.physics is None:
            return self.reset()
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (NUM_ACTUATORS,):
            raise ValueError(f"action must have shape ({NUM_ACTUATORS},), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError("action contains NaN or Inf")
        action = np.clip(action, -self.config.max_velocity, self.config.max_velocity)
        stable = self.physics.step(action)
        self._t += 1
        if not stable and self.config.on_instability == "raise":
            ep = self.episode
            self._done = True
            raise SimulationUnstableError(
                f"simulation unstable at step {self._t} (object {ep.object_id}, pose {ep.pose_id}): "
                "NaN/Inf state or MuJoCo warning"
            )
        obs = self._observation(unstable=not stable)
        reward = self.task.reward(obs[schema.CONTACTS])
        if not stable or self._t >= self.config.episode_steps:
            self._done = True
            return dm_env.termination(reward, obs) if not stable else dm_env.truncation(reward, obs)
        return dm_env.transition(reward, obs)

    def observation_spec(self) -> dict[str, specs.Array]:
        cfg = self.config
        out = {
            schema.JOINTS_POS: specs.Array((NUM_JOINTS,), np.float32, schema.JOINTS_POS),
            schema.JOINTS_VEL: specs.Array((NUM_JOINTS,), np.float32, schema.JOINTS_VEL),
            schema.SPATIAL_TOUCH: specs.Array((NUM_FINGERS * CHANNELS,), np.float32, schema.SPATIAL_TOUCH),
            schema.SPATIAL_TOUCH_GRID: specs.Array((NUM_FINGERS, GRID, GRID, CHANNELS), np.float32,
                                                   schema.SPATIAL_TOUCH_GRID),
            schema.OBJECT_ID: specs.Array((), np.int32, schema.OBJECT_ID),
            schema.ORIENTATION_ID: specs.Array((), np.int32, schema.ORIENTATION_ID),
            schema.CONTACTS: specs.Array((NUM_FINGERS,), bool, schema.CONTACTS),
            "unstable": specs.Array((), bool, "unstable"),
        }
        if cfg.render:
            out[schema.CAMERA] = specs.Array((cfg.image_size, cfg.image_size, 3), np.uint8, schema.CAMERA)
        return out

    def action_spec(self) -> specs.BoundedArray:
        v = self.config.max_velocity
        return specs.BoundedArray((NUM_ACTUATORS,), np.float64, -v, v, "joint_velocity")

    def close(self) -> None:
        for p in self._physics_cache.values():
            p.close()
        self._physics_cache.clear()

    # -- helpers -------------------------------------------------------------
    @property
    def step_count(self) -> int:
        """Control steps taken in the current episode."""
        return self._t

    def _physics_for(self, object_id: int) -> HandPhysics:
        key = object_key(self.config.dataset, object_id)
        if key not in self._physics_cache:
            self._physics_cache[key] = HandPhysics(build_scene(key))
        return self._physics_cache[key]

    def _observation(self, unstable: bool) -> dict[str, np.ndarray]:
        p = self.physics
        assert p is not None and self.episode is not None
        grid, contacts = p.touch_grid()
        obs = {
            schema.JOINTS_POS: p.joint_positions(),
            schema.JOINTS_VEL: p.joint_velocities(),
            schema.SPATIAL_TOUCH: reduce_grid(grid),
            schema.SPATIAL_TOUCH_GRID: grid,
            schema.OBJECT_ID: np.int32(self.episode.object_id),
            schema.ORIENTATION_ID: np.int32(self.episode.pose_id),
            schema.CONTACTS: contacts,
            "unstable": np.bool_(unstable),
        }
        if self.config.render:
            obs[schema.CAMERA] = p.render(self.config.image_size)
        return obs


def rollout(env: TouchEnv, policy: Callable[[dm_env.TimeStep], np.ndarray], seed: int,
            object_id: int | str | None = None,
            pose_id: int | None = None) -> Iterator[tuple[dm_env.TimeStep, np.ndarray, dm_env.TimeStep]]:
    """Runs one episode, yielding each control step as it is taken.

    The one rollout loop of the package: the collector, the policy
    comparison and :func:`run_episode` all step episodes through it. A
    policy with per-episode state is reset by the caller first.

    Args:
      env: the environment.
      policy: ``policy(timestep) -> action``.
      seed: the episode's seed (see :meth:`TouchEnv.reset_to`).
      object_id: the object; drawn if None.
      pose_id: the YCB pose; drawn if None.

    Yields:
      ``(timestep, action, next_timestep)`` for t = 0 … T−1: the timestep
      whose observation o_t the action was chosen from, the action a_t as
      the environment applies it (float64, clipped to ±``max_velocity``), and
      the timestep it led to. Between two items the environment holds the
      state after a_t (``env.physics`` may be read).
    """
    timestep = env.reset_to(seed, object_id, pose_id)
    bound = env.config.max_velocity
    while not timestep.last():
        action = np.clip(np.asarray(policy(timestep), dtype=np.float64), -bound, bound)
        next_timestep = env.step(action)
        yield timestep, action, next_timestep
        timestep = next_timestep


def run_episode(env: TouchEnv, policy: Callable[[dm_env.TimeStep], np.ndarray], seed: int,
                object_id: int | str | None = None, pose_id: int | None = None) -> list[dm_env.TimeStep]:
    """Runs one episode (:func:`rollout`); returns all T + 1 timesteps, FIRST to LAST."""
    transitions = list(rollout(env, policy, seed, object_id, pose_id))  # ≥ 1: episode_steps ≥ 1
    return [transitions[0][0]] + [next_timestep for _, _, next_timestep in transitions]


def random_velocity_policy(rng: np.random.Generator, scale: float) -> Callable[[dm_env.TimeStep], np.ndarray]:
    """A policy of uniform random joint velocities in ±scale (tests, sweeps)."""

    def act(_ts: dm_env.TimeStep) -> np.ndarray:
        return rng.uniform(-scale, scale, size=NUM_ACTUATORS)

    return act


__all__: Sequence[str] = [
    "EnvConfig",
    "HandPhysics",
    "ExplorationTask",
    "TouchEnv",
    "SimulationUnstableError",
    "rollout",
    "run_episode",
    "random_velocity_policy",
]
