"""The collector: episode identity → episode → sharded TFRecords + manifest.

:func:`collect` turns a :class:`~cmtouch.collect.config.CollectConfig` into
a directory of official-schema shards and a ``manifest.json``. The episode
layout (ids, poses, seeds, shard ranges) is in :mod:`cmtouch.data.layout`;
this module runs it.

Parallelism. Workers (:mod:`cmtouch.collect.executors`: local processes or
Ray tasks, each running a :class:`~cmtouch.collect.episode.EpisodeWorker`)
compute one episode per task and return its serialized record; the parent
consumes results in episode order through a bounded window and streams them
into the current shard's :class:`~cmtouch.data.tfrecord.RecordWriter`. A
shard's bytes therefore depend only on its episodes, never on the worker
count or scheduling.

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

The episodes themselves (SPEC §7, the record's keys) are in
:mod:`cmtouch.collect.episode`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import importlib.util
import os
import re
from collections.abc import Iterable, Iterator

from cmtouch.collect import config as cfg
from cmtouch.collect.config import CollectConfig
from cmtouch.collect.episode import (
    CollectError,
    EpisodeResult,
    EpisodeWorker,
    collection_episode_seeds,
    env_config_json,
    make_env_config,
)
from cmtouch.collect.executors import RAY_LOCAL_ONLY_ENV, InlineExecutor, ProcessExecutor, RayExecutor
from cmtouch.data import layout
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

__all__ = [
    "RAY_LOCAL_ONLY_ENV",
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

_TMP_RE = re.compile(r"^\..+\.tmp-\d+-[0-9a-f]+$")
_LOCK_NAME = ".collect.lock"


def _make_executor(config: CollectConfig, policy: str, n_tasks: int):
    if config.executor == "ray":
        return RayExecutor(config, policy, config.workers)
    workers = max(1, min(config.num_workers, n_tasks))
    if workers == 1:
        return InlineExecutor(config, policy)
    return ProcessExecutor(config, policy, workers)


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

