"""dm_control's Physics / Task / Environment against the environment it replaced, same run.

:class:`cmtouch.sim.env.TouchEnv` runs on dm_control (``HandPhysics`` is a
``dm_control.mujoco.Physics``, ``ExplorationTask`` a ``control.Task``, each
object's episodes a ``control.Environment``). Before, it carried its own
Physics on raw ``mujoco.MjData``; :class:`LegacyHandPhysics` below is that
class, verbatim but for its name, with the old observation code, so both run
here on the same machine. For a rigid prop, a soft prop (a flexcomp) and a
YCB object this measures

  * speed: control steps per second of random-command episodes, with and
    without 64×64 frames, legacy vs dm_control, and the ratio;
  * determinism: the same seed twice gives identical observations, and
    dm_control's observations equal the legacy ones bit for bit (every key,
    camera included), so collected shards keep their bytes;
  * flex: the soft prop's flex vertices move under the fingers identically;
  * rendering: dm_control's own ``Physics.render`` against MuJoCo's
    ``Renderer`` (which ``HandPhysics.render`` uses) on the same state:
    largest pixel difference and frames per second.

Run: ``python benchmarks/dm_control_physics.py [--episodes N] [--steps T] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")  # llvmpipe: one core, like one worker

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from cmtouch.data import schema  # noqa: E402
from cmtouch.sim.env import EnvConfig, TouchEnv  # noqa: E402
from cmtouch.sim.hand import NUM_ACTUATORS, NUM_JOINTS  # noqa: E402
from cmtouch.sim.scene import CAMERA, IMAGE_SIZE, OBJECT_BODY, SUBSTEPS, Scene, build_scene, object_key  # noqa: E402
from cmtouch.sim.touch import TouchSensor, reduce_grid  # noqa: E402

CASES = {"rigid prop": ("props", 14), "soft prop": ("props", 15), "YCB mug": ("ycb", 4)}


class LegacyHandPhysics:
    """The environment's Physics before dm_control (cmtouch.sim.env.HandPhysics until issue #14)."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        m = self.model
        hand_joints = [j for j in range(m.njnt) if m.joint(j).name.startswith("robot0:")]
        assert len(hand_joints) == NUM_JOINTS and m.nu == NUM_ACTUATORS
        self._qadr = m.jnt_qposadr[hand_joints]
        self._vadr = m.jnt_dofadr[hand_joints]
        self._act_qadr = m.jnt_qposadr[m.actuator_trnid[:, 0]]
        self.ctrl_range = m.actuator_ctrlrange.copy()
        self.touch = TouchSensor(m, scene.object_geoms, scene.object_flexes)
        self._object_body = m.body(OBJECT_BODY).id
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.target = np.zeros(m.nu)

    def reset(self, object_pos: np.ndarray, object_quat: np.ndarray) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.model.body_pos[self._object_body] = object_pos
        self.model.body_quat[self._object_body] = object_quat
        mujoco.mj_forward(self.model, self.data)
        self.target = np.clip(self.data.qpos[self._act_qadr], *self.ctrl_range.T)

    def step(self, velocity: np.ndarray, substeps: int = SUBSTEPS) -> bool:
        dt = self.model.opt.timestep * substeps
        self.target = np.clip(self.target + velocity * dt, *self.ctrl_range.T)
        self.data.ctrl[:] = self.target
        before = int(self.data.warning.number.sum())
        for _ in range(substeps):
            mujoco.mj_step(self.model, self.data)
        finite = np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all()
        return bool(finite and int(self.data.warning.number.sum()) == before)

    def render(self, height: int = IMAGE_SIZE) -> np.ndarray:
        key = (height, height)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, height, height)
        self._renderers[key].update_scene(self.data, camera=CAMERA)
        return self._renderers[key].render().copy()

    def observation(self, object_id: int, pose_id: int, unstable: bool, render: bool) -> dict[str, np.ndarray]:
        grid, contacts = self.touch.read(self.data)
        obs = {
            schema.JOINTS_POS: self.data.qpos[self._qadr].astype(np.float32),
            schema.JOINTS_VEL: self.data.qvel[self._vadr].astype(np.float32),
            schema.SPATIAL_TOUCH: reduce_grid(grid),
            schema.SPATIAL_TOUCH_GRID: grid,
            schema.OBJECT_ID: np.int32(object_id),
            schema.ORIENTATION_ID: np.int32(pose_id),
            schema.CONTACTS: contacts,
            "unstable": np.bool_(unstable),
        }
        if render:
            obs[schema.CAMERA] = self.render()
        return obs


def _commands(seed: int, steps: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.5, 1.5, size=(steps, NUM_ACTUATORS))


def legacy_episode(physics: LegacyHandPhysics, env: TouchEnv, seed: int, object_id: int, commands: np.ndarray,
                   render: bool) -> list[dict[str, np.ndarray]]:
    """One episode the old way: the same episode draw (ExplorationTask.sample), the old stepping."""
    spec = env.task.sample(np.random.default_rng(seed), object_id)
    physics.reset(spec.position, spec.quat)
    out = [physics.observation(spec.object_id, spec.pose_id, False, render)]
    bound = env.config.max_velocity
    for action in commands:
        stable = physics.step(np.clip(action, -bound, bound))
        out.append(physics.observation(spec.object_id, spec.pose_id, not stable, render))
    return out


def dm_control_episode(env: TouchEnv, seed: int, object_id: int, commands: np.ndarray) -> list[dict[str, np.ndarray]]:
    out = [env.reset_to(seed, object_id).observation]
    out += [env.step(action).observation for action in commands]
    return out


def _same(a: list[dict[str, np.ndarray]], b: list[dict[str, np.ndarray]]) -> bool:
    return len(a) == len(b) and all(
        x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x) for x, y in zip(a, b))


def run_case(dataset: str, object_id: int, episodes: int, steps: int, render: bool) -> dict:
    config = EnvConfig(dataset=dataset, objects=(object_id,), episode_steps=steps, render=render)
    env = TouchEnv(config)
    legacy = LegacyHandPhysics(build_scene(object_key(dataset, object_id)))
    commands = [_commands(e, steps) for e in range(episodes)]
    # Warm up both (renderer contexts, caches), then time them alternately.
    legacy_episode(legacy, env, 0, object_id, commands[0][:2], render)
    dm_control_episode(env, 0, object_id, commands[0][:2])
    t_legacy = t_dm = 0.0
    identical = deterministic = True
    flex_moved = 0.0
    for e in range(episodes):
        start = time.perf_counter()
        a = legacy_episode(legacy, env, 100 + e, object_id, commands[e], render)
        t_legacy += time.perf_counter() - start
        start = time.perf_counter()
        b = dm_control_episode(env, 100 + e, object_id, commands[e])
        t_dm += time.perf_counter() - start
        identical &= _same(a, b)
        physics = env.physics
        if physics.model.nflex:
            flex_moved = max(flex_moved, float(np.abs(physics.data.flexvert_xpos - legacy.data.flexvert_xpos).max()))
            identical &= bool(np.array_equal(physics.data.flexvert_xpos, legacy.data.flexvert_xpos))
    deterministic = _same(dm_control_episode(env, 7, object_id, commands[0]),
                          dm_control_episode(TouchEnv(config), 7, object_id, commands[0]))
    physics = env.physics
    row = {
        "legacy_steps_per_s": episodes * steps / t_legacy,
        "dm_control_steps_per_s": episodes * steps / t_dm,
        "ratio": t_legacy / t_dm,
        "identical_to_legacy": bool(identical),
        "deterministic": bool(deterministic),
        "nflex": int(physics.model.nflex),
    }
    if physics.model.nflex:
        rest = TouchEnv(config)
        rest.reset_to(100 + episodes - 1, object_id)
        row["flex_max_vertex_travel_mm"] = 1e3 * float(
            np.abs(physics.data.flexvert_xpos - rest.physics.data.flexvert_xpos).max())
        row["flex_legacy_difference"] = flex_moved
    if render:
        frames = 30
        start = time.perf_counter()
        for _ in range(frames):
            ours = physics.render(IMAGE_SIZE)
        t_ours = time.perf_counter() - start
        theirs = super(type(physics), physics).render(IMAGE_SIZE, IMAGE_SIZE, camera_id=CAMERA)  # warm-up
        start = time.perf_counter()
        for _ in range(frames):
            theirs = super(type(physics), physics).render(IMAGE_SIZE, IMAGE_SIZE, camera_id=CAMERA)
        t_theirs = time.perf_counter() - start
        row["mujoco_renderer_fps"] = frames / t_ours
        row["dm_control_render_fps"] = frames / t_theirs
        row["dm_control_render_max_pixel_difference"] = int(np.abs(ours.astype(int) - theirs).max())
    env.close()
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--json", default=None, help="also write the rows here")
    args = parser.parse_args(argv)
    rows = {}
    print(f"{'case':<24} {'legacy st/s':>11} {'dm st/s':>8} {'ratio':>6} {'same':>5} {'determ.':>7}  extra")
    for name, (dataset, object_id) in CASES.items():
        for render in (False, True):
            label = f"{name}{' + frames' if render else ''}"
            row = run_case(dataset, object_id, args.episodes, args.steps, render)
            rows[label] = row
            extra = {k: round(v, 2) if isinstance(v, float) else v for k, v in row.items()
                     if k.startswith(("flex", "mujoco", "dm_control_render", "nflex"))}
            print(f"{label:<24} {row['legacy_steps_per_s']:>11.0f} {row['dm_control_steps_per_s']:>8.0f} "
                  f"{row['ratio']:>6.2f} {str(row['identical_to_legacy']):>5} {str(row['deterministic']):>7}  {extra}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0 if all(r["identical_to_legacy"] and r["deterministic"] for r in rows.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
