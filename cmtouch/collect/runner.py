"""The collector: episode identity → episode → sharded TFRecords + manifest.

:func:`collect` turns a :class:`~cmtouch.collect.config.CollectConfig` into
a directory of official-schema shards and a ``manifest.json``. The episode
layout (ids, poses, seeds, shard ranges) is in :mod:`cmtouch.data.layout`;
this module runs it.

Parallelism. Workers (local processes started with ``spawn`` — MuJoCo's
EGL contexts and ``fork`` do not mix — or Ray tasks) each hold their own
environments and policy, compute one episode per task and return its
serialized record; the parent consumes results in episode order through a
bounded window and streams them into the current shard's
:class:`~cmtouch.data.tfrecord.RecordWriter`. A shard's bytes therefore
depend only on its episodes, never on the worker count or scheduling.

Crash safety. A shard is written to a temporary file and renamed into place
once complete (``RecordWriter``); the manifest is rewritten atomically right
after, listing the shard with its sha256. A rerun of the same command
verifies the listed shards, deletes stray temporaries and unlisted shard
files (left by a kill between a rename and the manifest's update) and
collects whatever is missing. Rerunning with a larger count adds episodes;
a final partial shard is superseded by the fuller one, reusing its records.
A rerun whose settings would change the episodes' bytes is refused
(:class:`~cmtouch.data.manifest.ConfigMismatchError`) before anything is
touched.

Instability. If the physics diverges (``SimulationUnstableError``) the
attempt is discarded and the episode rerun with its next derived seed
(attempt 1, 2, …); the manifest counts discarded attempts per class and
lists retried episodes. An episode failing ``max_attempts`` times stops the
collection with an error: nothing is dropped silently.

Episodes follow SPEC §7: observation o_t (before action a_t) and a_t for
t = 0…T−1; the observation after the last action is dropped. Besides the
official keys each record stores ``spatial_touch_grid`` (the raw 5×4×4×3
taxels, flattened to 240), ``contacts`` (uint8 [T, 5]) and
``episode_index`` (the stable global id).
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import dataclasses
import fcntl
import importlib.util
import multiprocessing
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np

from cmtouch.collect import config as cfg
from cmtouch.collect.config import CollectConfig
from cmtouch.data import layout, schema
from cmtouch.data.manifest import (
    ConfigMismatchError,
    Manifest,
    ManifestError,
    ShardRecord,
    package_versions,
    shard_path,
)
from cmtouch.data.tfrecord import RecordWriter, iter_records
from cmtouch.files import sha256_file
from cmtouch.seeding import derive_seeds

__all__ = [
    "CollectError",
    "ConfigMismatchError",
    "EpisodeResult",
    "EpisodeWorker",
    "collect",
    "collection_episode_seeds",
    "make_env_config",
    "read_manifest",
    "shard_paths",
]

# Environments kept per worker (one per object): bounds memory (a renderer
# each) while consecutive episodes of a class reuse theirs.
_ENV_CACHE = 4
# Thread pools of numerical libraries inside one worker: workers are the
# parallelism, so each stays single-threaded (LP_NUM_THREADS: Mesa llvmpipe).
_WORKER_ENV = {"LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
# Results buffered ahead of the writer, per worker.
_WINDOW_PER_WORKER = 4
_TMP_RE = re.compile(r"^\..+\.tmp-\d+-[0-9a-f]+$")
_LOCK_NAME = ".collect.lock"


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


# --------------------------------------------------------------------------
# Executors: ordered, bounded-window maps of (class_id, k) → EpisodeResult.

_PROCESS_WORKER: EpisodeWorker | None = None


def _init_process(config: CollectConfig, policy: str) -> None:
    global _PROCESS_WORKER
    _watch_parent(os.getppid())
    _PROCESS_WORKER = EpisodeWorker(config, policy)


def _watch_parent(parent: int) -> None:
    """Exits this worker when the collector dies (e.g. SIGKILL).

    A pool's workers otherwise outlive a killed parent, idle, holding their
    environments' memory. Re-parenting changes ``getppid``.
    """

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="cmtouch-parent-watch", daemon=True).start()


def _process_task(class_id: int, k: int) -> EpisodeResult:
    assert _PROCESS_WORKER is not None, "worker not initialised"
    return _PROCESS_WORKER.result(class_id, k)


def _ordered(submit: Callable[[tuple[int, int]], Any], get: Callable[[Any], EpisodeResult],
             tasks: Sequence[tuple[int, int]], window: int) -> Iterator[EpisodeResult]:
    """Yields results in task order, keeping at most ``window`` tasks in flight."""
    pending: collections.deque = collections.deque()
    it = iter(tasks)
    for task in it:
        pending.append(submit(task))
        if len(pending) >= window:
            break
    while pending:
        result = get(pending.popleft())
        nxt = next(it, None)
        if nxt is not None:
            pending.append(submit(nxt))
        yield result


class _InlineExecutor:
    """Runs episodes in this process (``workers=1``)."""

    def __init__(self, config: CollectConfig, policy: str):
        self.worker = EpisodeWorker(config, policy)

    def map(self, tasks: Sequence[tuple[int, int]]) -> Iterator[EpisodeResult]:
        return (self.worker.result(c, k) for c, k in tasks)

    def close(self) -> None:
        self.worker.close()


class _ProcessExecutor:
    """Local worker processes (``spawn``), one episode per task."""

    def __init__(self, config: CollectConfig, policy: str, workers: int):
        self.workers = workers
        self.pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_process, initargs=(config, policy),
        )

    def map(self, tasks: Sequence[tuple[int, int]]) -> Iterator[EpisodeResult]:
        return _ordered(lambda t: self.pool.submit(_process_task, *t), lambda f: f.result(),
                        tasks, self.workers * _WINDOW_PER_WORKER)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


_RAY_WORKERS: dict[str, EpisodeWorker] = {}


def _ray_task(config: CollectConfig, policy: str, class_id: int, k: int) -> EpisodeResult:
    # Ray reuses worker processes: keep one EpisodeWorker per (config, policy) in each.
    key = repr((config, policy))
    if key not in _RAY_WORKERS:
        _RAY_WORKERS.clear()
        _RAY_WORKERS[key] = EpisodeWorker(config, policy)
    return _RAY_WORKERS[key].result(class_id, k)


#: Ray's switch for a single-machine instance: with it off, every Ray process
#: (GCS, raylet, workers) advertises and listens on 127.0.0.1 instead of the
#: machine's network address (``ray._private.ray_constants.ENABLE_RAY_CLUSTER``).
RAY_LOCAL_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
_RAY_TOKEN_ENVS = ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH")
_RAY_LOCAL_TOKEN: list[str] = []  # One per process: Ray's token loader keeps the first it reads.


def _is_loopback(address: str) -> bool:
    host = address.split("://")[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("localhost", "::1") or host.startswith("127.")


class _RayExecutor:
    """Ray tasks on the cluster at ``RAY_ADDRESS``, else on a private local instance.

    Without ``RAY_ADDRESS`` a fresh Ray instance is started for this
    collection and stopped with it (``address="local"``: an instance that
    ``ray start`` left running is not joined). It is bound to loopback (Ray's
    local-only mode, :data:`RAY_LOCAL_ONLY_ENV` = 0, node address
    127.0.0.1) and, since Ray 2.61 requires token authentication, given a
    token: the one the environment names (``RAY_AUTH_TOKEN``,
    ``RAY_AUTH_TOKEN_PATH``, or ``~/.ray/auth_token``), else a fresh random
    one held in this process's environment only (nothing is written to
    ``$HOME``). A ``RAY_ADDRESS`` on loopback (``ray start --head
    --node-ip-address=127.0.0.1`` in local-only mode, README "Scale-out")
    gets the local-only mode too, so the driver connects to 127.0.0.1 rather
    than to the machine's network address.
    """

    def __init__(self, config: CollectConfig, policy: str, workers: int | None):
        self.started = False
        self._saved_env: dict[str, str | None] = {}
        address = os.environ.get("RAY_ADDRESS") or None
        local = address is None or _is_loopback(address)
        if local:
            self._setenv(RAY_LOCAL_ONLY_ENV, "0")
        if address is None and not any(os.environ.get(k) for k in _RAY_TOKEN_ENVS) \
                and not os.path.isfile(os.path.expanduser("~/.ray/auth_token")):
            import secrets

            if not _RAY_LOCAL_TOKEN:
                _RAY_LOCAL_TOKEN.append(secrets.token_hex(32))
            self._setenv("RAY_AUTH_TOKEN", _RAY_LOCAL_TOKEN[0])
        import ray

        self.ray = ray
        if local:  # Read at call time by ray._private.services; also right if ray was imported earlier.
            from ray._private import ray_constants

            self._saved_cluster = ray_constants.ENABLE_RAY_CLUSTER
            ray_constants.ENABLE_RAY_CLUSTER = False
        try:
            if not ray.is_initialized():
                kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
                if address is None:
                    kwargs.update(address="local", num_cpus=workers or os.cpu_count() or 1,
                                  _node_ip_address="127.0.0.1")
                else:
                    kwargs["address"] = address
                ray.init(**kwargs)
                self.started = True
            self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
            self.task = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
            self.config_ref = ray.put(config)
            self.policy = policy
        except BaseException:
            self.close()
            raise

    def _setenv(self, key: str, value: str) -> None:
        self._saved_env.setdefault(key, os.environ.get(key))
        os.environ[key] = value

    def map(self, tasks: Sequence[tuple[int, int]]) -> Iterator[EpisodeResult]:
        submit = lambda t: self.task.remote(self.config_ref, self.policy, *t)
        return _ordered(submit, self.ray.get, tasks, self.workers * _WINDOW_PER_WORKER)

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()
            self.started = False
        if hasattr(self, "_saved_cluster"):
            from ray._private import ray_constants

            ray_constants.ENABLE_RAY_CLUSTER = self._saved_cluster
            del self._saved_cluster
        for key, value in self._saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        self._saved_env = {}


def _make_executor(config: CollectConfig, policy: str, n_tasks: int):
    if config.executor == "ray":
        return _RayExecutor(config, policy, config.workers)
    workers = max(1, min(config.num_workers, n_tasks))
    if workers == 1:
        return _InlineExecutor(config, policy)
    return _ProcessExecutor(config, policy, workers)


# --------------------------------------------------------------------------
# The collection.


@dataclasses.dataclass
class _ShardPlan:
    class_id: int
    start: int
    end: int
    reuse: ShardRecord | None  # a committed prefix of this block, superseded by it

    @property
    def missing(self) -> range:
        return range(self.reuse.end if self.reuse else self.start, self.end)


@contextlib.contextmanager
def _directory_lock(out_dir: str) -> Iterator[None]:
    # flock dies with its process (SIGKILL included): no stale lock to clean. O_NOFOLLOW: a symlink
    # planted as the lock never makes the collector create or open a file outside out_dir.
    fd = os.open(os.path.join(out_dir, _LOCK_NAME), os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CollectError(f"another collector is writing to {out_dir!r}") from None
        yield
    finally:
        os.close(fd)


def _resolve_policy(config: CollectConfig) -> tuple[str, str | None]:
    """(policy name, fingerprint of its parameters or None)."""
    from cmtouch.collect.policies import make_policy, policy_names

    name = config.policy or cfg.default_policy()
    valid = policy_names()
    if name not in valid:
        raise ValueError(f"unknown policy {name!r}; valid: {', '.join(valid)}")
    # A learned policy's weights decide the episodes as much as its name: a
    # policy exposing ``fingerprint`` (str or callable) has it checked on reruns.
    fp = getattr(make_policy(name), "fingerprint", None)
    fp = fp() if callable(fp) else fp
    return name, None if fp is None else str(fp)


def _open_manifest(config: CollectConfig, out_dir: str, policy: str, fingerprint: str | None) -> Manifest:
    identity = config.identity(policy, fingerprint)
    env = env_config_json(config)
    versions = package_versions()
    manifest = Manifest.load(out_dir)
    if manifest is None:
        _refuse_foreign(out_dir)
        return Manifest(identity=identity, env=env, versions=versions, config=config.to_json())
    manifest.check_compatible(identity, env, versions, os.path.join(out_dir, "manifest.json"))
    manifest.config = config.to_json()
    return manifest


def _refuse_foreign(out_dir: str) -> None:
    """Refuses a non-empty directory without a manifest (someone else's files)."""
    if os.path.exists(os.path.join(out_dir, "manifest.json")):
        return
    foreign = sorted(n for n in os.listdir(out_dir) if n != _LOCK_NAME and not _TMP_RE.match(n))
    if foreign:
        raise CollectError(
            f"{out_dir!r} has no manifest.json but is not empty ({', '.join(foreign[:5])}"
            f"{', …' if len(foreign) > 5 else ''}): not a collection directory; use an empty or new --out"
        )


def _clean_and_verify(manifest: Manifest, out_dir: str, dataset: str) -> None:
    """Removes stray temporaries and unlisted shards; checks every listed shard's sha256."""
    for name in os.listdir(out_dir):
        path = os.path.join(out_dir, name)
        parsed = layout.parse_shard_name(name)
        if _TMP_RE.match(name) or (parsed is not None and parsed[0] == dataset and name not in manifest.shards):
            os.unlink(path)
    for name, shard in sorted(manifest.shards.items()):
        path = shard_path(out_dir, name)  # never a file outside out_dir
        if not os.path.exists(path):
            raise ManifestError(f"{path}: listed in the manifest but missing; restore it or delete its entry "
                                "from manifest.json to recollect it")
        if os.path.getsize(path) != shard.bytes or sha256_file(path) != shard.sha256:
            raise ManifestError(f"{path}: contents differ from the manifest's sha256 (modified or corrupt); "
                                "delete the file and its manifest entry to recollect it")


def _plan(config: CollectConfig, manifest: Manifest) -> tuple[list[_ShardPlan], dict[int, int]]:
    by_block: dict[tuple[int, int], ShardRecord] = {(s.class_id, s.start): s for s in manifest.shards.values()}
    plans, targets = [], {}
    for c in config.class_ids:
        on_disk = max((s.end for s in manifest.shards.values() if s.class_id == c), default=0)
        # Never shrink: a smaller request leaves what is there.
        target = max(config.count_per_class, on_disk)
        targets[c] = target
        for start, end in layout.shard_ranges(target, config.shard_size, config.test_per_class):
            have = by_block.get((c, start))
            if have is not None and have.end >= end:
                continue
            plans.append(_ShardPlan(c, start, end, have))
    return plans, targets


def collect(config: CollectConfig, out_dir: str | os.PathLike[str], progress: bool = True) -> Manifest:
    """Collects (or completes) a dataset directory.

    Args:
      config: what to collect.
      out_dir: the dataset directory (created if needed). Rerunning into it
        resumes, or adds episodes when counts grew.
      progress: show a tqdm bar (episodes/s, ETA).

    Returns:
      The final manifest (also written to ``out_dir/manifest.json``).

    Raises:
      ConfigMismatchError: the directory holds a collection with other
        settings (nothing is changed).
      ManifestError: a listed shard is missing or modified.
      CollectError: an episode diverged in every attempt, or another
        collector holds the directory.
      ValueError: an unknown policy.
    """
    out_dir = os.fspath(out_dir)
    if config.executor == "ray" and importlib.util.find_spec("ray") is None:
        raise CollectError("--executor ray needs the 'ray' package (pip install -e '.[ray]'); or use --executor local")
    policy, fingerprint = _resolve_policy(config)
    os.makedirs(out_dir, exist_ok=True)
    _refuse_foreign(out_dir)  # Before the lock file lands in someone else's directory.
    with _directory_lock(out_dir):
        manifest = _open_manifest(config, out_dir, policy, fingerprint)
        _clean_and_verify(manifest, out_dir, config.dataset)
        plans, targets = _plan(config, manifest)
        manifest.requested.update(targets)
        manifest.complete = not plans and _covers(manifest)
        manifest.write(out_dir)
        tasks = [(p.class_id, k) for p in plans for k in p.missing]
        if tasks:
            _run(config, policy, out_dir, manifest, plans, tasks, progress)
        manifest.complete = _covers(manifest)
        manifest.write(out_dir)
    return manifest


def _covers(manifest: Manifest) -> bool:
    counts = manifest.counts_per_class()
    return all(counts.get(c, 0) >= n for c, n in manifest.requested.items())


def _run(config: CollectConfig, policy: str, out_dir: str, manifest: Manifest,
         plans: list[_ShardPlan], tasks: list[tuple[int, int]], progress: bool) -> None:
    from tqdm.auto import tqdm

    bar = tqdm(total=len(tasks), unit="ep", desc=f"collect {config.dataset}", disable=not progress,
               dynamic_ncols=True)
    executor = _make_executor(config, policy, len(tasks))
    try:
        results = executor.map(tasks)
        for plan in plans:
            _write_shard(config, out_dir, manifest, plan, results, bar)
    finally:
        bar.close()
        executor.close()


def _write_shard(config: CollectConfig, out_dir: str, manifest: Manifest, plan: _ShardPlan,
                 results: Iterator[EpisodeResult], bar) -> None:
    name = layout.shard_name(config.dataset, plan.class_id, plan.start, plan.end,
                          test=plan.end <= config.test_per_class)
    path = os.path.join(out_dir, name)
    poses: dict[int, int] = {}
    for k in range(plan.start, plan.end):
        p = layout.pose_of(config.dataset, k)[0]
        poses[p] = poses.get(p, 0) + 1
    old = plan.reuse
    rec = ShardRecord(name=name, class_id=plan.class_id, start=plan.start, end=plan.end, sha256="", bytes=0,
                      poses=poses)
    if old is not None:
        rec.unstable_attempts, rec.retried = old.unstable_attempts, dict(old.retried)
        rec.contact_steps, rec.contact3_steps, rec.steps = old.contact_steps, old.contact3_steps, old.steps
    with RecordWriter(path) as writer:
        if old is not None:
            # Records are pure functions of their ids: copying = recomputing, for free.
            for _path, _index, data in iter_records(shard_path(out_dir, old.name)):
                writer.write(data)
            if writer.count != old.count:
                raise ManifestError(f"{old.name}: holds {writer.count} records, manifest says {old.count}")
        for k in plan.missing:
            r = next(results)
            expected = layout.index_of(config.dataset, plan.class_id, k)
            if r.episode_index != expected:  # The ordered map guarantees this; a bug otherwise.
                raise CollectError(f"result for episode {r.episode_index} arrived in place of {expected}")
            writer.write(r.record)
            rec.unstable_attempts += r.attempts - 1
            if r.attempts > 1:
                rec.retried[r.episode_index] = r.attempts
            rec.contact_steps += r.contact_steps
            rec.contact3_steps += r.contact3_steps
            rec.steps += r.steps
            bar.update(1)
    rec.sha256 = writer.sha256 or ""
    rec.bytes = os.path.getsize(path)
    manifest.shards[name] = rec
    if old is not None:
        del manifest.shards[old.name]
    manifest.write(out_dir)
    if old is not None:
        # After the manifest stopped listing it: a crash before this leaves an
        # unlisted file that the next run removes.
        os.unlink(shard_path(out_dir, old.name))


def read_manifest(out_dir: str | os.PathLike[str]) -> Manifest:
    """Loads a collection directory's manifest.

    Args:
      out_dir: the directory.

    Returns:
      The manifest.

    Raises:
      ManifestError: none there, or invalid.
    """
    m = Manifest.load(out_dir)
    if m is None:
        raise ManifestError(f"{os.fspath(out_dir)!r} has no manifest.json")
    return m


def shard_paths(out_dir: str | os.PathLike[str], manifest: Manifest | None = None,
                classes: Iterable[int] | None = None) -> list[str]:
    """The dataset's shard files (listed in its manifest), optionally of some classes.

    Args:
      out_dir: the directory.
      manifest: its manifest (read when None).
      classes: class ids to keep (all when None) — e.g. ``objects.PROPS_SET1``.

    Returns:
      Sorted paths.
    """
    m = manifest or read_manifest(out_dir)
    keep = None if classes is None else {int(c) for c in classes}
    return [os.path.join(os.fspath(out_dir), n) for n, s in sorted(m.shards.items())
            if keep is None or s.class_id in keep]

