"""``manifest.json``: what a collection directory holds, and how it was made.

The manifest is the directory's ledger. The collector rewrites it
atomically (temp file, fsync, ``os.replace``) after every shard it commits,
so at any moment it lists exactly the shards that are complete on disk,
each with its sha256; a shard file the manifest does not list is not part
of the dataset (a crash between the shard's rename and the manifest's
update leaves one; the next run rewrites it, byte-identical).

Layout of the JSON (keys sorted)::

    format        "cmtouch-collection/1"
    identity      fields that decide the bytes (collect.config's
                  CollectConfig.identity); a rerun into the directory must
                  match them
    env           the environment's configuration (EnvConfig fields)
    versions      python, numpy, mujoco, torch, cmtouch, dm-env, and the
                  machine: architecture, CPU model, SIMD flags (first run)
    seeds         root seed and the derivation rule of every episode seed
    layout        how episode ids map to (class, pose, repetition)
    config        the latest run's full CollectConfig
    requested     class id → episodes per class asked for so far (max)
    complete      every requested episode is on disk
    shards        name → {class_id, start, end, count, sha256, bytes,
                  poses, unstable_attempts, retried, contact_steps, steps};
                  each name a plain file name of the directory (no path, no
                  symlink out of it), the ranges of a class disjoint
    counts        episodes, per_class, per_class_pose (derived from shards)
    instability   unstable attempts, retried episodes (derived from shards)
    policy        the policy name
    test_split    test_per_class and, per class, the held-out episode ids
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import os
import platform
import re
from collections.abc import Mapping
from typing import Any

from cmtouch.data import layout
from cmtouch.data.objects import NUM_CLASSES, NUM_POSES
from cmtouch.files import atomic_write_text, sha256_file

MANIFEST_NAME = "manifest.json"
FORMAT = "cmtouch-collection/1"

__all__ = [
    "FORMAT",
    "MANIFEST_NAME",
    "ConfigMismatchError",
    "Manifest",
    "ManifestError",
    "ShardRecord",
    "check_shard",
    "machine_info",
    "package_versions",
    "shard_path",
]


class ManifestError(ValueError):
    """A manifest that cannot be read or does not describe its directory."""


class ConfigMismatchError(ValueError):
    """A rerun whose configuration differs from the directory's collection."""


# SIMD / floating-point features that can change numerical results (MuJoCo, BLAS, torch kernels).
_SIMD_FLAG = re.compile(r"^(sse\d?|ssse3|sse4_[12]|avx.*|fma.*|f16c|amx.*|asimd.*|sve.*|neon|fp(16|hp)?|fphp|bf16|i8mm)$")


def machine_info() -> dict[str, str | None]:
    """The machine an episode's bytes were computed on (for the manifest).

    Physics and kernels may pick different code paths on different CPUs
    (AVX2 vs AVX-512 vs NEON), so the manifest records them next to the
    package versions; a cross-machine comparison can then name the cause.

    Returns:
      ``machine`` (e.g. x86_64), ``cpu_model`` (``/proc/cpuinfo`` model name,
      or ``platform.processor()``), ``cpu_flags`` (the SIMD/FP feature flags,
      sorted, space separated; None when unknown).
    """
    model, flags = None, None
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if model is None and key in ("model name", "cpu model", "hardware"):
                    model = value.strip() or None
                elif flags is None and key in ("flags", "features"):
                    flags = " ".join(sorted({x for x in value.split() if _SIMD_FLAG.match(x)}))
                if model is not None and flags is not None:
                    break
    except OSError:
        pass
    return {"machine": platform.machine() or None, "cpu_model": model or platform.processor() or None,
            "cpu_flags": flags}


def package_versions() -> dict[str, str | None]:
    """Versions of the packages an episode's bytes depend on (no imports), and the machine.

    Returns:
      name → version (None when not installed), plus :func:`machine_info`'s
      ``machine``, ``cpu_model`` and ``cpu_flags``.
    """
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("numpy", "mujoco", "torch", "cmtouch", "dm-env"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out.update(machine_info())
    return out


def _plain_name_problem(name: str) -> str | None:
    """Why ``name`` is not a plain file name of its directory (None: it is one)."""
    if not name or name in (".", ".."):
        return "empty or a directory reference"
    if os.path.isabs(name) or "/" in name or "\\" in name or (os.altsep and os.altsep in name):
        return "a path, not a file name of the directory"
    return None


def shard_path(root: str | os.PathLike[str], name: str) -> str:
    """The path of the listed shard ``name``, confined to the collection directory ``root``.

    A manifest names its shards by plain file names (:meth:`Manifest.from_json`
    refuses anything else); a symlink among them that leads out of ``root`` is
    refused here, so no reader reads, and no collector replaces or deletes, a
    file outside the directory.

    Raises:
      ManifestError: ``name`` is not a plain name, or it is a symlink whose
        target lies outside ``root`` (the message names both).
    """
    root = os.fspath(root)
    problem = _plain_name_problem(name)
    if problem:
        raise ManifestError(f"{os.path.join(root, MANIFEST_NAME)}: shard {name!r} is {problem}; a manifest lists "
                            "only files of its own directory")
    path = os.path.join(root, name)
    if os.path.islink(path):
        target = os.path.realpath(path)
        if os.path.dirname(target) != os.path.realpath(root):
            raise ManifestError(f"{path}: a symlink to {target}, outside the collection directory {root}; "
                                "copy the file into the directory or remove it and its manifest entry")
    return path


def check_shard(path: str | os.PathLike[str], record: ShardRecord, verify: bool = True) -> None:
    """Checks one listed shard against its manifest entry.

    Args:
      path: the shard file.
      record: its manifest entry.
      verify: also compare the sha256 (streamed); False checks existence and size only.

    Raises:
      ManifestError: missing, another size (a zero-length file included), or
        another sha256; the message names the file.
    """
    path = os.fspath(path)
    try:
        size = os.path.getsize(path)
    except FileNotFoundError:
        raise ManifestError(f"{path}: listed in the manifest but missing") from None
    if size != record.bytes:
        raise ManifestError(f"{path}: {size} bytes, the manifest lists {record.bytes} (truncated, replaced or "
                            "modified)")
    if verify and sha256_file(path) != record.sha256:
        raise ManifestError(f"{path}: contents differ from the manifest's sha256 (modified or corrupt)")


@dataclasses.dataclass
class ShardRecord:
    """One committed shard.

    Attributes:
      name: file name (see ``cmtouch.data.layout.shard_name``).
      class_id: the class of every episode in it.
      start: first sequence index ``k``.
      end: one past the last ``k``.
      sha256: hex digest of the file.
      bytes: file size.
      poses: pose id → episodes (props: ``{-1: count}``).
      unstable_attempts: attempts discarded because the physics diverged.
      retried: episode id → attempts it took (only episodes retried).
      contact_steps: steps with ≥ 1 fingertip on the object, summed.
      contact3_steps: steps with ≥ 3 fingertips on the object, summed.
      steps: recorded steps, summed.
    """

    name: str
    class_id: int
    start: int
    end: int
    sha256: str
    bytes: int
    poses: dict[int, int]
    unstable_attempts: int = 0
    retried: dict[int, int] = dataclasses.field(default_factory=dict)
    contact_steps: int = 0
    contact3_steps: int = 0
    steps: int = 0

    @property
    def count(self) -> int:
        """Episodes in the shard."""
        return self.end - self.start

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["count"] = self.count
        out["poses"] = {str(k): v for k, v in sorted(self.poses.items())}
        out["retried"] = {str(k): v for k, v in sorted(self.retried.items())}
        return out

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> ShardRecord:
        fields = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in fields}
        kw["poses"] = {int(k): int(v) for k, v in d.get("poses", {}).items()}
        kw["retried"] = {int(k): int(v) for k, v in d.get("retried", {}).items()}
        rec = cls(**kw)
        if "count" in d and int(d["count"]) != rec.count:
            raise ValueError(f"shard {rec.name}: count {d['count']} ≠ end − start = {rec.count}")
        return rec


@dataclasses.dataclass
class Manifest:
    """The in-memory manifest (see the module doc for the JSON form).

    Attributes:
      identity: ``CollectConfig.identity`` of the collection.
      env: the environment's configuration.
      versions: package versions of the run that created the directory.
      config: the latest run's ``CollectConfig.to_json()``.
      requested: class id → the largest per-class count asked for.
      shards: name → :class:`ShardRecord`, committed shards only.
      complete: every requested episode is on disk.
    """

    identity: dict[str, Any]
    env: dict[str, Any]
    versions: dict[str, str | None]
    config: dict[str, Any]
    requested: dict[int, int] = dataclasses.field(default_factory=dict)
    shards: dict[str, ShardRecord] = dataclasses.field(default_factory=dict)
    complete: bool = False

    # -- derived views -------------------------------------------------------
    @property
    def dataset(self) -> str:
        return str(self.identity["dataset"])

    def counts_per_class(self) -> dict[int, int]:
        """Class id → episodes on disk."""
        out: dict[int, int] = {}
        for s in self.shards.values():
            out[s.class_id] = out.get(s.class_id, 0) + s.count
        return dict(sorted(out.items()))

    def counts_per_class_pose(self) -> dict[int, dict[int, int]]:
        """Class id → pose id → episodes on disk (props: pose −1)."""
        out: dict[int, dict[int, int]] = {}
        for s in self.shards.values():
            cell = out.setdefault(s.class_id, {})
            for p, n in s.poses.items():
                cell[p] = cell.get(p, 0) + n
        return {c: dict(sorted(v.items())) for c, v in sorted(out.items())}

    def counts_per_pose(self) -> dict[int, int]:
        """Pose id → episodes on disk, over all classes.

        Returns:
          For YCB every pose id 0…59, in order, including those with no
          episode (a histogram's bins); for props ``{-1: episodes}`` (none:
          ``{}``).
        """
        out = dict.fromkeys(range(NUM_POSES), 0) if self.dataset == "ycb" else {}
        for s in self.shards.values():
            for p, n in s.poses.items():
                out[p] = out.get(p, 0) + n
        return dict(sorted(out.items()))

    def num_episodes(self) -> int:
        """Episodes on disk."""
        return sum(s.count for s in self.shards.values())

    def episode_indices(self, class_id: int | None = None) -> list[int]:
        """Sorted global ids of the episodes on disk (optionally of one class)."""
        out = [
            layout.index_of(self.dataset, s.class_id, k)
            for s in self.shards.values()
            if class_id is None or s.class_id == class_id
            for k in range(s.start, s.end)
        ]
        return sorted(out)

    def held_out_ids(self) -> frozenset[int]:
        """Global ids of every held-out (test) episode on disk: ``k < test_per_class`` of each class."""
        tpc = int(self.identity["test_per_class"])
        return frozenset(layout.index_of(self.dataset, s.class_id, k) for s in self.shards.values()
                         for k in range(s.start, min(s.end, tpc)))

    def test_split(self) -> dict[int, list[int]]:
        """Class id → its held-out episode ids (classes on disk only)."""
        return layout.held_out_indices(self.dataset, list(self.counts_per_class()), int(self.identity["test_per_class"]))

    def instability(self) -> dict[str, Any]:
        """Counts of diverged simulations and the episodes retried because of them."""
        per_class: dict[int, int] = {}
        retried: dict[int, int] = {}
        for s in self.shards.values():
            per_class[s.class_id] = per_class.get(s.class_id, 0) + s.unstable_attempts
            retried.update(s.retried)
        return {
            "unstable_attempts": sum(per_class.values()),
            "episodes_retried": len(retried),
            "unstable_attempts_per_class": {str(c): n for c, n in sorted(per_class.items()) if n},
            "retried": {str(i): a for i, a in sorted(retried.items())},
            "policy": "an unstable attempt is rerun with the episode's next derived seed (attempt a+1); "
            "after max_attempts the collection fails; no episode is dropped",
        }

    def contact_stats(self) -> dict[str, float | None]:
        """Fractions of recorded steps with ≥ 1 and ≥ 3 fingertips in contact."""
        steps = sum(s.steps for s in self.shards.values())
        if not steps:
            return {"ge1": None, "ge3": None}
        return {
            "ge1": sum(s.contact_steps for s in self.shards.values()) / steps,
            "ge3": sum(s.contact3_steps for s in self.shards.values()) / steps,
        }

    # -- (de)serialisation ---------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """The JSON-able manifest."""
        dataset = self.dataset
        return {
            "format": FORMAT,
            "identity": self.identity,
            "env": self.env,
            "versions": self.versions,
            "policy": self.identity["policy"],
            "seeds": {
                "root": self.identity["seed"],
                "dataset_code": layout.DATASET_CODES[dataset],
                "derivation": "SeedSequence(root, spawn_key=(dataset_code, episode_index, attempt))"
                ".generate_state(2, uint64) -> (environment seed, policy seed); attempt 0 unless retried",
            },
            "layout": {
                "version": layout.LAYOUT_VERSION,
                "num_classes": NUM_CLASSES[dataset],
                "episode_index": "k * num_classes + class_id (k = the episode's sequence index in its class)",
                "pose": f"({layout.POSE_STRIDE} * k) mod {NUM_POSES}, repetition k // {NUM_POSES}"
                if dataset == "ycb" else "-1 (props)",
                "shard": "one class, k in [start, end), in k order; blocks of shard_size",
            },
            "config": self.config,
            "requested": {str(c): n for c, n in sorted(self.requested.items())},
            "complete": self.complete,
            "shards": {n: s.to_json() for n, s in sorted(self.shards.items())},
            "counts": {
                "episodes": self.num_episodes(),
                "per_class": {str(c): n for c, n in self.counts_per_class().items()},
                "per_class_pose": {
                    str(c): {str(p): n for p, n in v.items()} for c, v in self.counts_per_class_pose().items()
                },
            },
            "contact": self.contact_stats(),
            "instability": self.instability(),
            "test_split": {
                "test_per_class": self.identity["test_per_class"],
                "rule": "the first test_per_class episodes (k < test_per_class) of every class",
                "episode_indices": {str(c): v for c, v in self.test_split().items()},
            },
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any], path: str = MANIFEST_NAME) -> Manifest:
        """Parses a manifest dict.

        Args:
          d: the parsed JSON.
          path: the file, for error messages.

        Returns:
          The manifest.

        Raises:
          ManifestError: wrong format or missing/invalid fields.
        """
        if not isinstance(d, Mapping) or d.get("format") != FORMAT:
            got = d.get("format") if isinstance(d, Mapping) else type(d).__name__
            raise ManifestError(f"{path}: not a cmtouch collection manifest (format {got!r}, expected {FORMAT!r})")
        try:
            shards = {n: ShardRecord.from_json(s) for n, s in d["shards"].items()}
            for n, s in shards.items():
                problem = _plain_name_problem(str(n))
                if problem:
                    raise ManifestError(f"{path}: shard {n!r} is {problem}; a manifest lists only files of its "
                                        "own directory")
                if n != s.name or layout.parse_shard_name(n) != (d["identity"]["dataset"], s.class_id, s.start, s.end):
                    raise ValueError(f"shard entry {n!r} does not match its fields")
            manifest = cls(
                identity=dict(d["identity"]),
                env=dict(d["env"]),
                versions=dict(d["versions"]),
                config=dict(d["config"]),
                requested={int(c): int(n) for c, n in d.get("requested", {}).items()},
                shards=shards,
                complete=bool(d.get("complete", False)),
            )
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, ManifestError):
                raise
            raise ManifestError(f"{path}: invalid manifest: {type(e).__name__}: {e}") from None
        manifest.check_ranges(path)
        return manifest

    def check_ranges(self, path: str = MANIFEST_NAME) -> None:
        """Refuses shards that overlap.

        Each episode of a class lives in exactly one shard: the ``[start, end)``
        ranges of one class are disjoint (an overlap would read its episodes
        twice, in pretraining and in the few-shot pools).

        Args:
          path: the manifest, for the message.

        Raises:
          ManifestError: naming both shards.
        """
        by_class: dict[int, list[ShardRecord]] = {}
        for rec in self.shards.values():
            if not 0 <= rec.start < rec.end:
                raise ManifestError(f"{path}: shard {rec.name}: empty or negative range [{rec.start}, {rec.end})")
            by_class.setdefault(rec.class_id, []).append(rec)
        for class_id, recs in by_class.items():
            recs.sort(key=lambda r: (r.start, r.end))
            for prev, rec in zip(recs, recs[1:]):
                if rec.start < prev.end:
                    raise ManifestError(
                        f"{path}: shards {prev.name} and {rec.name} overlap (class {class_id}, k {rec.start}–"
                        f"{min(prev.end, rec.end) - 1} in both): an episode would be read twice; remove the "
                        "entry that does not belong")

    def contiguous_counts(self) -> dict[int, int]:
        """Class id → how many of its first episodes (``k = 0, 1, …``) are on disk without a gap."""
        reach: dict[int, int] = {}
        for rec in sorted(self.shards.values(), key=lambda r: (r.class_id, r.start)):
            if rec.start == reach.get(rec.class_id, 0):
                reach[rec.class_id] = rec.end
        return reach

    def check_complete(self, path: str = MANIFEST_NAME) -> None:
        """Refuses ``complete: true`` when a class lacks some of its ``k < requested`` episodes.

        Readers call it (a reader takes the flag on trust otherwise); the
        collector recomputes the flag itself, so it can finish a directory
        whose flag is wrong.

        Raises:
          ManifestError: naming the first class short and the counts.
        """
        if self.complete:
            covered = self.contiguous_counts()
            short = sorted((c, covered.get(c, 0), n) for c, n in self.requested.items() if covered.get(c, 0) < n)
            if short:
                c, have, n = short[0]
                raise ManifestError(
                    f"{path}: says complete: true, but class {c} has only its first {have} of {n} requested "
                    f"episodes on disk{f' ({len(short)} classes short)' if len(short) > 1 else ''}; rerun the "
                    "collection to finish it")

    def write(self, out_dir: str | os.PathLike[str]) -> str:
        """Writes ``out_dir/manifest.json`` atomically; returns its path."""
        path = os.path.join(os.fspath(out_dir), MANIFEST_NAME)
        atomic_write_text(path, json.dumps(self.to_json(), indent=1, sort_keys=True) + "\n")
        return path

    @classmethod
    def load(cls, out_dir: str | os.PathLike[str]) -> Manifest | None:
        """Reads ``out_dir/manifest.json``.

        Args:
          out_dir: a collection directory.

        Returns:
          The manifest, or None when the directory has none.

        Raises:
          ManifestError: the file is not valid JSON or not a manifest.
        """
        path = os.path.join(os.fspath(out_dir), MANIFEST_NAME)
        try:
            with open(path, encoding="utf-8") as f:
                text = f.read()
        except FileNotFoundError:
            return None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ManifestError(f"{path}: not valid JSON ({e})") from None
        return cls.from_json(data, path)

    def check_compatible(self, identity: Mapping[str, Any], env: Mapping[str, Any],
                         versions: Mapping[str, str | None], path: str = MANIFEST_NAME) -> None:
        """Refuses a rerun whose episodes would differ from the directory's.

        Args:
          identity: the new run's ``CollectConfig.identity``.
          env: the new run's environment configuration.
          versions: the new run's package versions.
          path: the manifest, for the message.

        Raises:
          ConfigMismatchError: naming every differing field.
        """
        diffs = [f"{k}: directory has {self.identity.get(k)!r}, this run {identity.get(k)!r}"
                 for k in sorted(set(self.identity) | set(identity)) if self.identity.get(k) != identity.get(k)]
        diffs += [f"env.{k}: directory has {self.env.get(k)!r}, this run {env.get(k)!r}"
                  for k in sorted(set(self.env) | set(env)) if self.env.get(k) != env.get(k)]
        # Physics may change between MuJoCo releases: mixing them would break
        # "an episode is a pure function of (config, index)".
        if self.versions.get("mujoco") != versions.get("mujoco"):
            diffs.append(f"mujoco version: directory has {self.versions.get('mujoco')!r}, "
                         f"this run {versions.get('mujoco')!r}")
        if diffs:
            raise ConfigMismatchError(
                f"{path}: this directory holds a different collection; nothing was changed. "
                "Use another --out, or rerun with the directory's settings. Differences: " + "; ".join(diffs)
            )
