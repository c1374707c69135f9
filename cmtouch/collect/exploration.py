"""How well an exploration policy touches, and the in-process episodes of the informativeness study.

Episodes are generated in-process (no rendering: the blind agent and the
touch classifier need touch + proprioception only):

* :func:`compare_policies` — contact statistics per policy: the fraction of
  steps with ≥ 1 and ≥ 3 fingertips on the object, each fingertip's contact
  rate, and **surface coverage**: the fraction of object-surface sample
  points (:data:`COVERAGE_POINTS` drawn uniformly by area on the object's
  rest surface, in its own frame) that lie within :data:`COVERAGE_RADIUS`
  (3 mm) of at least one fingertip–object contact point of the episode
  (contact points are MuJoCo's contact positions between a fingertip's
  collision capsule and the object, mapped into the object's frame).
* :func:`generate_episodes` — a policy's episodes per class (cached), the
  input of :func:`cmtouch.evaluate.informativeness.informativeness_curve`
  (how much the data says about the object; its command line is
  ``python -m cmtouch.evaluate.informativeness``).

Episodes are a pure function of (generation config, class, index): the
environment seed and the policy seed come from
``SeedSequence([seed, class, index])`` (:func:`exploration_episode_seeds`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing as mp
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from cmtouch.collect.policies import Policy, make_policy
from cmtouch.data.schema import CONTACTS, TOUCH_INPUT_KEYS, touch_input, touch_input_dim
from cmtouch.files import atomic_write_npz, atomic_write_text
from cmtouch.seeding import derive_seeds
from cmtouch.sim.env import EnvConfig, TouchEnv, rollout
from cmtouch.sim.hand import FINGERS, NUM_FINGERS, distal_geom

COVERAGE_RADIUS = 0.003
COVERAGE_POINTS = 2000


# ---------------------------------------------------------------------------
# Surface samples and contact points
# ---------------------------------------------------------------------------

def surface_points(dataset: str, class_id: int, n: int = COVERAGE_POINTS, seed: int = 0) -> np.ndarray:
    """Points spread uniformly by area over an object's rest surface, in its frame.

    Args:
      dataset: ``"props"`` or ``"ycb"``.
      class_id: the object's class id.
      n: number of points.
      seed: sampling seed.

    Returns:
      float64 [n, 3], metres, in the object's frame (props: bottom centre at 0).
    """
    import trimesh

    if dataset == "props":
        from cmtouch.sim import props as props_lib

        p = props_lib.prop(class_id)
        ext = p.extents
        if p.shape == "cube":
            mesh = trimesh.creation.box(extents=ext)
        elif p.shape == "sphere":
            mesh = trimesh.creation.icosphere(subdivisions=4, radius=ext[0] / 2)
        elif p.shape == "cylinder":
            mesh = trimesh.creation.cylinder(radius=ext[0] / 2, height=ext[2], sections=64)
        else:
            mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
            mesh.apply_scale(ext / 2)
        mesh.apply_translation((0.0, 0.0, ext[2] / 2))
    elif dataset == "ycb":
        from cmtouch.sim import ycb

        scan = ycb.load_scan(class_id)
        mesh = trimesh.Trimesh(np.asarray(scan.vertices), np.asarray(scan.faces), process=False)
    else:
        raise ValueError(f"unknown dataset {dataset!r}; valid: props, ycb")
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, np.float64)


def fingertip_contact_points(env: TouchEnv) -> np.ndarray:
    """Current fingertip–object contact positions in the object's frame.

    Args:
      env: an environment inside an episode.

    Returns:
      float64 [k, 3] (k may be 0).
    """
    phys = env.physics
    if phys is None:
        raise ValueError("fingertip_contact_points: the environment has no episode (call reset_to)")
    m, d = phys.model, phys.data
    tips = np.array([m.geom(distal_geom(f)).id for f in FINGERS])
    obj_geoms, obj_flexes = phys.scene.object_geoms, phys.scene.object_flexes
    pos, quat = phys.object_pose()
    rot = np.zeros(9)
    import mujoco

    mujoco.mju_quat2Mat(rot, quat)
    rot = rot.reshape(3, 3)
    out = []
    for k in range(d.ncon):
        g, fl = d.contact.geom[k], d.contact.flex[k]
        for side in (0, 1):
            if g[side] in tips and ((g[1 - side] >= 0 and g[1 - side] in obj_geoms)
                                    or (fl[1 - side] >= 0 and fl[1 - side] in obj_flexes)):
                out.append(rot.T @ (d.contact.pos[k] - pos))
                break
    return np.array(out).reshape(-1, 3)


def coverage(points: np.ndarray, contacts: np.ndarray, radius: float = COVERAGE_RADIUS) -> float:
    """Fraction of ``points`` within ``radius`` of any of ``contacts`` ([k, 3])."""
    if len(contacts) == 0:
        return 0.0
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(contacts).query(points, k=1)
    return float(np.mean(dist <= radius))


# ---------------------------------------------------------------------------
# Episodes
# ---------------------------------------------------------------------------

def exploration_episode_seeds(seed: int, class_id: int, index: int) -> tuple[int, int]:
    """(environment seed, policy seed) of one in-process exploration episode.

    ``SeedSequence([seed, class_id, index])`` (the flat form of
    :func:`cmtouch.seeding.derive_seeds`), 32-bit: not the collector's
    stream (:func:`cmtouch.collect.runner.collection_episode_seeds`).
    """
    env_seed, policy_seed = derive_seeds(int(seed), int(class_id), int(index), n=2, form="flat")
    return env_seed, policy_seed


def run_policy_episode(env: TouchEnv, policy: Policy, class_id: int, index: int, seed: int,
                       contact_points: bool = False) -> dict[str, np.ndarray]:
    """Runs one episode; returns the touch-encoder inputs and contact data.

    Args:
      env: the environment.
      policy: the blind policy (reseeded here).
      class_id: the object.
      index: the episode's index within its class.
      seed: the generation seed.
      contact_points: also gather fingertip contact points (object frame).

    Returns:
      ``inputs`` float32 [T, 63] (joints_pos, joints_vel, spatial_touch of the
      observations o_0..o_{T-1}, SPEC §7), ``contacts`` bool [T, 5], and
      ``points`` [k, 3] when asked.
    """
    env_seed, pol_seed = exploration_episode_seeds(seed, class_id, index)
    policy.reset(pol_seed)
    seen: dict[str, list[np.ndarray]] = {k: [] for k in TOUCH_INPUT_KEYS}
    contacts, points = [], []
    for ts, _, next_ts in rollout(env, policy, env_seed, class_id):
        for k in TOUCH_INPUT_KEYS:
            seen[k].append(ts.observation[k])
        contacts.append(next_ts.observation[CONTACTS])
        if contact_points:
            points.append(fingertip_contact_points(env))
    inputs = touch_input({k: np.stack(v) for k, v in seen.items()})
    out = {"inputs": inputs, "contacts": np.asarray(contacts, bool)}
    if contact_points:
        out["points"] = np.concatenate(points) if points else np.zeros((0, 3))
    return out


@dataclasses.dataclass(frozen=True)
class GenerationConfig:
    """What :func:`generate_episodes` generates.

    Attributes:
      policy: registry name of the policy.
      policy_kwargs: JSON of the policy's keyword arguments.
      dataset: ``"props"`` or ``"ycb"``.
      env_kwargs: JSON of extra :class:`EnvConfig` fields (e.g. jitter).
      episode_steps: steps per episode.
      seed: the generation seed.
    """

    policy: str = "scripted"
    policy_kwargs: str = "{}"
    dataset: str = "props"
    env_kwargs: str = "{}"
    episode_steps: int = 200
    seed: int = 0

    def tag(self) -> str:
        """A short stable hash of the config and the built policy's settings (cache folder names).

        The policy's scalar attributes after construction (its effective
        defaults) and its ``fingerprint`` (learned weights) enter the hash, so
        a changed default or retrained agent never reuses stale episodes.
        """
        policy = make_policy(self.policy, **json.loads(self.policy_kwargs))
        settings = {k: v for k, v in vars(policy).items() if isinstance(v, (bool, int, float, str))}
        fp = getattr(policy, "fingerprint", None)
        settings["fingerprint"] = fp() if callable(fp) else fp
        blob = json.dumps({"config": dataclasses.asdict(self), "policy": settings}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


_WORKER: dict = {}


def _worker_init(cfg: GenerationConfig) -> None:
    import torch

    torch.set_num_threads(1)
    env_cfg = EnvConfig(dataset=cfg.dataset, episode_steps=cfg.episode_steps, render=False,
                        on_instability="flag", **json.loads(cfg.env_kwargs))
    _WORKER["env"] = TouchEnv(env_cfg, 0)
    _WORKER["policy"] = make_policy(cfg.policy, **json.loads(cfg.policy_kwargs))
    _WORKER["cfg"] = cfg


def _worker_run(job: tuple[int, int]) -> tuple[int, int, np.ndarray, np.ndarray]:
    c, i = job
    ep = run_policy_episode(_WORKER["env"], _WORKER["policy"], c, i, _WORKER["cfg"].seed)
    return c, i, ep["inputs"], ep["contacts"]


def generate_episodes(cfg: GenerationConfig, classes: Sequence[int], per_class: int, *, workers: int = 1,
                      cache_dir: str | Path | None = None, progress: bool = True) -> dict[str, np.ndarray]:
    """Generates (or loads from cache, extending it) ``per_class`` episodes per class.

    Args:
      cfg: the generation config.
      classes: class ids.
      per_class: episodes per class (indices 0..per_class-1).
      workers: processes (1 = in this process).
      cache_dir: folder of per-(config, class) ``.npz`` caches; None = no cache.
      progress: show a tqdm bar.

    Returns:
      ``inputs`` float32 [N, T, 63], ``labels`` int64 [N], ``index`` int64 [N]
      (episode index within its class), ``contacts`` bool [N, T, 5]; ordered
      by class then index.
    """
    if per_class < 1:
        raise ValueError(f"per_class must be ≥ 1, got {per_class}")
    have: dict[int, dict[str, np.ndarray]] = {}
    cache = Path(cache_dir) / cfg.tag() if cache_dir is not None else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        atomic_write_text(cache / "config.json", json.dumps(dataclasses.asdict(cfg), indent=1))
        for c in classes:
            f = cache / f"class{int(c):03d}.npz"
            if f.is_file():
                with np.load(f) as z:
                    have[int(c)] = {k: z[k] for k in z.files}
    jobs = [(int(c), i) for c in classes for i in range(per_class)
            if int(c) not in have or i >= len(have[int(c)]["inputs"])]
    fresh: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    if jobs:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc=f"{cfg.policy} episodes", disable=not progress, leave=False)
        if workers <= 1:
            _worker_init(cfg)
            for job in jobs:
                c, i, x, k = _worker_run(job)
                fresh[(c, i)] = (x, k)
                bar.update()
        else:
            ctx = mp.get_context("fork")
            with ctx.Pool(workers, initializer=_worker_init, initargs=(cfg,)) as pool:
                for c, i, x, k in pool.imap_unordered(_worker_run, jobs, chunksize=4):
                    fresh[(c, i)] = (x, k)
                    bar.update()
        bar.close()
    xs, ys, idx, cs = [], [], [], []
    for c in classes:
        c = int(c)
        old = have.get(c, {"inputs": np.zeros((0, cfg.episode_steps, touch_input_dim()), np.float32),
                           "contacts": np.zeros((0, cfg.episode_steps, NUM_FINGERS), bool)})
        n_old = len(old["inputs"])
        new = [fresh[(c, i)] for i in range(n_old, per_class)]
        x = np.concatenate([old["inputs"], np.stack([a for a, _ in new])]) if new else old["inputs"]
        k = np.concatenate([old["contacts"], np.stack([b for _, b in new])]) if new else old["contacts"]
        if cache is not None and new:
            atomic_write_npz(cache / f"class{c:03d}.npz", {"inputs": x, "contacts": k})
        xs.append(x[:per_class])
        cs.append(k[:per_class])
        ys.append(np.full(per_class, c, np.int64))
        idx.append(np.arange(per_class))
    return {"inputs": np.concatenate(xs), "labels": np.concatenate(ys), "index": np.concatenate(idx),
            "contacts": np.concatenate(cs)}


# ---------------------------------------------------------------------------
# Policy comparison
# ---------------------------------------------------------------------------

def compare_policies(
    policies: Mapping[str, Callable[[], Policy]],
    dataset: str = "props",
    objects: Sequence[int] = tuple(range(0, 48, 3)),
    episodes_per_object: int = 2,
    seed: int = 0,
    episode_steps: int = 200,
    progress: bool = True,
) -> pd.DataFrame:
    """Contact statistics of several policies on the same episodes.

    Args:
      policies: name → factory of a fresh policy.
      dataset: ``"props"`` or ``"ycb"``.
      objects: class ids to present (every policy sees the same placements).
      episodes_per_object: episodes per object and policy.
      seed: generation seed.
      episode_steps: steps per episode.
      progress: show a tqdm bar.

    Returns:
      One row per policy: ``frac_ge1``, ``frac_ge3`` (fraction of steps with
      ≥ 1 / ≥ 3 fingertips on the object), ``mean_fingertips``, ``rate_<finger>``
      (fraction of steps each fingertip touches), ``coverage`` (mean over
      episodes of the surface coverage, see the module docstring),
      ``episodes``.
    """
    from tqdm.auto import tqdm

    env = TouchEnv(EnvConfig(dataset=dataset, episode_steps=episode_steps, render=False, on_instability="flag"), 0)
    surfaces = {int(c): surface_points(dataset, int(c)) for c in objects}
    rows = []
    total = len(policies) * len(objects) * episodes_per_object
    bar = tqdm(total=total, desc="compare policies", disable=not progress, leave=False)
    for name, factory in policies.items():
        policy = factory()
        contacts, covs = [], []
        for c in objects:
            for i in range(episodes_per_object):
                ep = run_policy_episode(env, policy, int(c), i, seed, contact_points=True)
                contacts.append(ep["contacts"])
                covs.append(coverage(surfaces[int(c)], ep["points"]))
                bar.update()
        k = np.concatenate(contacts)
        n = k.sum(1)
        row = {"policy": name, "frac_ge1": float(np.mean(n >= 1)), "frac_ge3": float(np.mean(n >= 3)),
               "mean_fingertips": float(n.mean())}
        row.update({f"rate_{f}": float(r) for f, r in zip(FINGERS, k.mean(0))})
        row.update({"coverage": float(np.mean(covs)), "episodes": len(covs)})
        rows.append(row)
    bar.close()
    env.close()
    return pd.DataFrame(rows).set_index("policy")
