"""One collected episode: its seeds, its environment, and the worker that runs and serializes it.

Episodes follow SPEC §7: observation o_t (before action a_t) and a_t for
t = 0…T−1; the observation after the last action is dropped. Besides the
official keys each record stores ``spatial_touch_grid`` (the raw 5×4×4×3
taxels, flattened to 240), ``contacts`` (uint8 [T, 5]) and
``episode_index`` (the stable global id).
"""

from __future__ import annotations

import collections
import dataclasses
import os
from typing import Any

import numpy as np

from cmtouch.collect.config import CollectConfig
from cmtouch.data import layout, schema
from cmtouch.seeding import derive_seeds

# Environments kept per worker (one per object): bounds memory (a renderer
# each) while consecutive episodes of a class reuse theirs.
_ENV_CACHE = 4
# Thread pools of numerical libraries inside one worker: workers are the
# parallelism, so each stays single-threaded (LP_NUM_THREADS: Mesa llvmpipe).
_WORKER_ENV = {"LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MUJOCO_GL": "egl"}


class CollectError(RuntimeError):
    """The collection cannot proceed (diverging episode, busy directory, …)."""


def collection_episode_seeds(dataset: str, seed: int, episode_index: int, attempt: int = 0) -> tuple[int, int]:
    """The (environment, policy) seeds of one attempt of one collected episode.

    ``SeedSequence(seed, spawn_key=(dataset code, episode_index, attempt))``
    (the spawn form of :func:`cmtouch.seeding.derive_seeds`), as the manifest records.

    Args:
      dataset: ``"props"`` or ``"ycb"``.
      seed: the collection's root seed.
      episode_index: the episode's global id.
      attempt: 0, or the retry number after a diverged simulation.

    Returns:
      Two 64-bit seeds, a pure function of the arguments.
    """
    env_seed, policy_seed = derive_seeds(int(seed), layout.DATASET_CODES[dataset], int(episode_index), int(attempt),
                                         n=2, bits=64)
    return env_seed, policy_seed


def make_env_config(config: CollectConfig):
    """The :class:`~cmtouch.sim.env.EnvConfig` episodes run in.

    Args:
      config: the collection config.

    Returns:
      The environment config (instabilities raise, so they can be retried).
    """
    from cmtouch.sim.env import EnvConfig

    return EnvConfig(dataset=config.dataset, episode_steps=config.episode_steps, render=config.render,
                     render_samples=config.render_samples, on_instability="raise")


def env_config_json(config: CollectConfig) -> dict[str, Any]:
    """The environment config as JSON-able data (for the manifest and its checks)."""
    out = dataclasses.asdict(make_env_config(config))
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}


@dataclasses.dataclass
class EpisodeResult:
    """One collected episode, serialized.

    Attributes:
      episode_index: its global id.
      record: the serialized ``tf.train.Example``.
      attempts: attempts it took (1 unless the physics diverged).
      contact_steps: steps with ≥ 1 fingertip in contact.
      contact3_steps: steps with ≥ 3 fingertips in contact.
      steps: recorded steps (T).
    """

    episode_index: int
    record: bytes
    attempts: int
    contact_steps: int
    contact3_steps: int
    steps: int


class EpisodeWorker:
    """Environments and a policy that turn episode identities into episodes.

    One per worker process; episodes are pure functions of
    ``(config, class_id, k)`` whatever was computed before.

    Args:
      config: the collection config.
      policy: the resolved policy name.
    """

    def __init__(self, config: CollectConfig, policy: str):
        for k, v in _WORKER_ENV.items():
            if k != "MUJOCO_GL" or config.render:
                os.environ.setdefault(k, v)
        from cmtouch.collect.policies import make_policy

        self.config = config
        self.env_config = make_env_config(config)
        self.policy = make_policy(policy)
        self._envs: collections.OrderedDict[int, Any] = collections.OrderedDict()

    def _env(self, class_id: int):
        from cmtouch.sim.env import TouchEnv

        if class_id in self._envs:
            self._envs.move_to_end(class_id)
        else:
            if len(self._envs) >= _ENV_CACHE:
                self._envs.popitem(last=False)[1].close()
            self._envs[class_id] = TouchEnv(self.env_config, seed=0)
        return self._envs[class_id]

    def episode(self, class_id: int, k: int) -> tuple[dict[str, Any], int]:
        """Runs the ``k``-th episode of a class.

        Args:
          class_id: the class.
          k: the episode's sequence index in its class.

        Returns:
          (the episode dict of the data contract, attempts taken).

        Raises:
          CollectError: every attempt diverged.
        """
        from cmtouch.sim.env import SimulationUnstableError

        c = self.config
        index = layout.index_of(c.dataset, class_id, k)
        pose, _ = layout.pose_of(c.dataset, k)
        errors = []
        for attempt in range(c.max_attempts):
            env_seed, policy_seed = collection_episode_seeds(c.dataset, c.seed, index, attempt)
            try:
                return self._run(class_id, pose, index, env_seed, policy_seed), attempt + 1
            except SimulationUnstableError as e:
                errors.append(str(e))
        raise CollectError(
            f"episode {index} (class {class_id}, pose {pose}, k {k}) diverged in all {c.max_attempts} attempts: "
            + " | ".join(errors)
        )

    def _run(self, class_id: int, pose: int, index: int, env_seed: int, policy_seed: int) -> dict[str, Any]:
        from cmtouch.sim.env import rollout

        c = self.config
        env = self._env(class_id)
        self.policy.reset(policy_seed)
        obs_keys = (schema.JOINTS_POS, schema.JOINTS_VEL, schema.SPATIAL_TOUCH, schema.SPATIAL_TOUCH_GRID, schema.CONTACTS)
        rec: dict[str, list[np.ndarray]] = {k: [] for k in obs_keys + (schema.ACTIONS, schema.CAMERA)}
        # The environment's episode length is c.episode_steps (make_env_config), and instabilities raise.
        for ts, action, _ in rollout(env, self.policy, env_seed, class_id, pose if c.dataset == "ycb" else None):
            obs = ts.observation
            for key in obs_keys:
                rec[key].append(obs[key])
            if c.render:
                rec[schema.CAMERA].append(obs[schema.CAMERA])
            rec[schema.ACTIONS].append(action.astype(np.float32))  # as applied (clipped)
        first = env.episode
        if first.object_id != class_id or (c.dataset == "ycb" and first.pose_id != pose):
            raise CollectError(f"environment placed object {first.object_id} pose {first.pose_id}, "
                               f"asked for {class_id} pose {pose}")
        t = c.episode_steps
        camera = np.stack(rec[schema.CAMERA]) if c.render else np.zeros((t, 1, 1, 3), np.uint8)
        return {
            schema.CAMERA: camera,
            schema.JOINTS_POS: np.stack(rec[schema.JOINTS_POS]).astype(np.float32),
            schema.JOINTS_VEL: np.stack(rec[schema.JOINTS_VEL]).astype(np.float32),
            schema.SPATIAL_TOUCH: np.stack(rec[schema.SPATIAL_TOUCH]).astype(np.float32),
            schema.ACTIONS: np.stack(rec[schema.ACTIONS]),
            schema.SPATIAL_TOUCH_GRID: np.stack(rec[schema.SPATIAL_TOUCH_GRID]).reshape(t, -1).astype(np.float32),
            schema.CONTACTS: np.stack(rec[schema.CONTACTS]).astype(np.uint8),
            schema.OBJECT_ID: int(class_id),
            schema.ORIENTATION_ID: int(pose),
            schema.EPISODE_INDEX: int(index),
        }

    def result(self, class_id: int, k: int) -> EpisodeResult:
        """Runs and serializes the ``k``-th episode of a class."""
        ep, attempts = self.episode(class_id, k)
        # Without frames the camera is a 1×1 placeholder, so the frame-size check is off.
        record = schema.encode_episode(ep, check_dims=self.config.render)
        n = ep[schema.CONTACTS].sum(axis=1)
        return EpisodeResult(int(ep[schema.EPISODE_INDEX]), record, attempts,
                             int((n >= 1).sum()), int((n >= 3).sum()), int(n.size))

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
