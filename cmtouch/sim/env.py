"""The touch-exploration environment: a ``dm_env.Environment``.

Built on dm_control: :class:`HandPhysics` is its ``Physics`` of a compiled
scene with named accessors (joint positions, touch, camera),
:class:`ExplorationTask` its ``Task`` (places the object, applies the
command, computes reward and observation), and :class:`TouchEnv` runs each
object's ``control.Environment`` behind one ``dm_env`` interface, drawing
the object per episode. (``Physics.from_model(spec.compile())`` fails on
MuJoCo 4.0.1 — it wants dm_control's model wrapper — so :class:`HandPhysics`
wraps the compiled model itself.)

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
from dm_control import mujoco as dm_mujoco
from dm_control.mujoco import wrapper
from dm_control.rl import control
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
      render_samples: multisamples of the offscreen buffer (MuJoCo's
        ``visual.quality.offsamples``; the model's default is 4). 0 renders
        2.5× faster on llvmpipe and changes only edge pixels
        (docs/render_setting.md); physics and touch do not depend on it.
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
    render_samples: int = 4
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
        if self.render_samples < 0:
            raise ValueError(f"render_samples must be >= 0, got {self.render_samples}")


class HandPhysics(dm_mujoco.Physics):
    """dm_control's ``Physics`` of one compiled scene, with the hand's named accessors.

    dm_control steps, resets and indexes the model (``physics.named``);
    this class adds what the task reads (joint positions, touch, camera,
    the object's pose) and the velocity servo: a command is integrated
    into the position targets of the hand's servos, clipped to their ranges.

    Two choices keep the trajectories of the environment this replaced bit
    for bit (benchmarks/dm_control_physics.py measures them): physics steps
    are plain ``mj_step`` (``legacy_step = False``; dm_control's legacy step
    runs ``mj_step2`` then ``mj_step1``), and :meth:`after_reset` runs
    ``mj_forward`` with the actuators on, so touch forces at a reset with
    contact are those of the servos holding the hand. Images come from
    MuJoCo's own ``Renderer`` (:meth:`render`), which is faster.

    Args:
      scene: the compiled :class:`~cmtouch.sim.scene.Scene`.
      render_samples: offscreen multisamples of its renderers (None: the model's own, 4).
    """

    legacy_step = False

    def __init__(self, scene: Scene, render_samples: int | None = None):
        self.scene = scene
        self.render_samples = render_samples
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.stable = True
        super().__init__(wrapper.MjData(wrapper.MjModel(scene.model)))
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
        self.touch = TouchSensor(scene.model, scene.object_geoms, scene.object_flexes)
        self._object_body = m.body(OBJECT_BODY).id
        self.target = np.zeros(m.nu)

    # -- dm_control hooks ---------------------------------------------------
    def after_reset(self) -> None:
        """``mj_forward`` with the actuators on (dm_control's turns them off), never raising.

        A warning here is not an instability of the episode: :meth:`step`
        counts only the warnings of its own physics steps.
        """
        mujoco.mj_forward(self.model.ptr, self.data.ptr)

    def step(self, nstep: int = 1) -> None:
        """Advances ``nstep`` physics steps; records in :attr:`stable` whether they stayed stable.

        Stable means no MuJoCo warning fired and the state is finite.
        dm_control raises ``PhysicsError`` on a warning; here the task decides
        (raise or flag, ``EnvConfig.on_instability``).
        """
        before = self._warning_count()
        try:
            super().step(nstep)
        except control.PhysicsError:
            pass  # the warning count below records it
        d = self.data
        finite = np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
        self.stable = bool(finite and self._warning_count() == before)

    def _warning_count(self) -> int:
        return int(self.data.warning.number.sum())

    # -- the object and the servos -----------------------------------------
    def set_object_frame(self, position: np.ndarray, quat: np.ndarray | None = None) -> None:
        """Moves (and turns) the object's frame in the model (inside ``reset_context``, or :meth:`forward` next)."""
        self.model.body_pos[self._object_body] = position
        if quat is not None:
            self.model.body_quat[self._object_body] = quat

    def place_object(self, position: np.ndarray) -> None:
        """Moves the object's frame (keeping its orientation) and recomputes the state."""
        self.set_object_frame(position)
        mujoco.mj_forward(self.model.ptr, self.data.ptr)

    def hold_servos(self) -> None:
        """Sets the servo targets to the current joint angles (clipped to their ranges)."""
        self.target = np.clip(self.data.qpos[self._act_qadr], *self.ctrl_range.T)

    def command_velocity(self, velocity: np.ndarray, substeps: int = SUBSTEPS) -> None:
        """Integrates a joint-velocity command over one control period into the servo targets.

        Args:
          velocity: [20] actuator-joint velocities (rad/s).
          substeps: physics steps per control step.
        """
        dt = self.model.opt.timestep * substeps
        self.target = np.clip(self.target + velocity * dt, *self.ctrl_range.T)
        self.set_control(self.target)

    def reset_with_object(self, object_pos: np.ndarray, object_quat: np.ndarray) -> None:
        """Resets the state with the object's frame placed, the servos holding the initial pose."""
        with self.reset_context():
            self.set_object_frame(object_pos, object_quat)
            self.hold_servos()

    def step_velocity(self, velocity: np.ndarray, substeps: int = SUBSTEPS) -> bool:
        """Runs one control period of a joint-velocity command (without a task).

        Args:
          velocity: [20] actuator-joint velocities (rad/s).
          substeps: physics steps per control step.

        Returns:
          True if the simulation stayed stable.
        """
        self.command_velocity(velocity, substeps)
        self.step(substeps)
        return self.stable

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
        return self.touch.read(self.data.ptr)

    def render(self, height: int = IMAGE_SIZE, width: int | None = None, camera: str = CAMERA) -> np.ndarray:
        """Renders a camera image (uint8 [H, W, 3]) with MuJoCo's ``Renderer`` (cached per size).

        Not dm_control's ``Physics.render``: the same pixels, but slower
        (benchmarks/dm_control_physics.py).
        """
        width = width or height
        key = (height, width)
        if key not in self._renderers:
            if self.render_samples is not None:  # read when the renderer's context is made
                self.model.ptr.vis.quality.offsamples = self.render_samples
            self._renderers[key] = mujoco.Renderer(self.model.ptr, height, width)
        renderer = self._renderers[key]
        renderer.update_scene(self.data.ptr, camera=camera)
        return renderer.render().copy()

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position and quaternion of the object's frame."""
        return self.data.xpos[self._object_body].copy(), self.data.xquat[self._object_body].copy()

    def close(self) -> None:
        """Releases the renderers."""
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


class ExplorationTask(control.Task):
    """dm_control's ``Task`` of the study: places the episode's object, applies velocity commands, scores touch.

    :meth:`sample` draws what an episode presents; :class:`TouchEnv` sets it
    as :attr:`episode` before dm_control resets the physics.

    Args:
      config: the environment configuration.
    """

    def __init__(self, config: EnvConfig):
        self.config = config
        self.episode: EpisodeSpec | None = None
        self.steps = 0  # control steps taken in the episode
        self._unstable = False
        self._reading: tuple[np.ndarray, np.ndarray] | None = None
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

    # -- control.Task ------------------------------------------------------
    def initialize_episode(self, physics: HandPhysics) -> None:
        """Places the object of :attr:`episode` (inside dm_control's ``reset_context``)."""
        if self.episode is None:
            raise RuntimeError("ExplorationTask: no episode drawn (TouchEnv.reset_to sets one)")
        physics.set_object_frame(self.episode.position, self.episode.quat)
        physics.hold_servos()
        self.steps, self._unstable, self._reading = 0, False, None

    def before_step(self, action: np.ndarray, physics: HandPhysics) -> None:
        """Checks the velocity command, clips it to ±``max_velocity`` and sets the servo targets."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (NUM_ACTUATORS,):
            raise ValueError(f"action must have shape ({NUM_ACTUATORS},), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError("action contains NaN or Inf")
        bound = self.config.max_velocity
        physics.command_velocity(np.clip(action, -bound, bound))

    def after_step(self, physics: HandPhysics) -> None:
        """Counts the step, handles an instability, reads the touch sensors."""
        self.steps += 1
        self._unstable = not physics.stable
        if self._unstable and self.config.on_instability == "raise":
            ep = self.episode
            raise SimulationUnstableError(
                f"simulation unstable at step {self.steps} (object {ep.object_id}, pose {ep.pose_id}): "
                "NaN/Inf state or MuJoCo warning"
            )
        self._reading = physics.touch_grid()

    def get_reward(self, physics: HandPhysics) -> float:
        return self.reward(self._touch(physics)[1])

    def get_termination(self, physics: HandPhysics) -> float | None:
        """0 (termination) on a flagged instability, 1 (truncation) after ``episode_steps``, else None."""
        if self._unstable:
            return 0.0
        return 1.0 if self.steps >= self.config.episode_steps else None

    def get_observation(self, physics: HandPhysics) -> dict[str, np.ndarray]:
        assert self.episode is not None
        grid, contacts = self._touch(physics)
        obs = {
            schema.JOINTS_POS: physics.joint_positions(),
            schema.JOINTS_VEL: physics.joint_velocities(),
            schema.SPATIAL_TOUCH: reduce_grid(grid),
            schema.SPATIAL_TOUCH_GRID: grid,
            schema.OBJECT_ID: np.int32(self.episode.object_id),
            schema.ORIENTATION_ID: np.int32(self.episode.pose_id),
            schema.CONTACTS: contacts,
            "unstable": np.bool_(self._unstable),
        }
        if self.config.render:
            obs[schema.CAMERA] = physics.render(self.config.image_size)
        return obs

    def observation_spec(self, physics: HandPhysics | None = None) -> dict[str, specs.Array]:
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

    def action_spec(self, physics: HandPhysics | None = None) -> specs.BoundedArray:
        v = self.config.max_velocity
        return specs.BoundedArray((NUM_ACTUATORS,), np.float64, -v, v, "joint_velocity")

    def _touch(self, physics: HandPhysics) -> tuple[np.ndarray, np.ndarray]:
        # after_step reads the sensors once for the reward and the observation; at a reset, read here.
        return self._reading if self._reading is not None else physics.touch_grid()


class TouchEnv(dm_env.Environment):
    """The blind-exploration environment of the study.

    Each object compiles to its own model, so each gets its own dm_control
    ``control.Environment`` (a :class:`HandPhysics` and the shared
    :class:`ExplorationTask`), built when first drawn; an episode runs in
    the one of its object.

    Args:
      config: an :class:`EnvConfig`.
      seed: root seed; :meth:`reset` draws episodes from it in sequence.
    """

    def __init__(self, config: EnvConfig = EnvConfig(), seed: int = 0):
        self.config = config
        self.task = ExplorationTask(config)
        self._rng = np.random.default_rng(seed)
        self._environments: dict[str, control.Environment] = {}
        self._environment: control.Environment | None = None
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
        self.task.episode = self.task.sample(rng, None if object_id is None else int(object_id), pose_id)
        self._environment = self._environment_for(self.task.episode.object_id)
        self._done = False
        return self._environment.reset()

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        """Applies one velocity command for 1/30 s (after the last step: starts a new episode)."""
        if self._done or self._environment is None:
            return self.reset()
        try:
            timestep = self._environment.step(action)
        except SimulationUnstableError:
            self._done = True
            raise
        self._done = timestep.last()
        return timestep

    def observation_spec(self) -> dict[str, specs.Array]:
        return self.task.observation_spec()

    def action_spec(self) -> specs.BoundedArray:
        return self.task.action_spec()

    def close(self) -> None:
        for environment in self._environments.values():
            environment.physics.close()
        self._environments.clear()
        self._environment = None

    # -- helpers -------------------------------------------------------------
    @property
    def physics(self) -> HandPhysics | None:
        """The current episode's physics (None before the first reset)."""
        return None if self._environment is None else self._environment.physics

    @property
    def episode(self) -> EpisodeSpec | None:
        """What the current episode presents."""
        return self.task.episode

    @property
    def step_count(self) -> int:
        """Control steps taken in the current episode."""
        return self.task.steps

    def _environment_for(self, object_id: int) -> control.Environment:
        key = object_key(self.config.dataset, object_id)
        if key not in self._environments:
            # The task ends episodes (get_termination), so no time limit here; plain mj_step (legacy_step=False).
            self._environments[key] = control.Environment(
                HandPhysics(build_scene(key), self.config.render_samples), self.task, n_sub_steps=SUBSTEPS, legacy_step=False)
        return self._environments[key]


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
