"""Which files of a dataset directory a reader takes: the manifest's, checked.

Every reader of episodes (pretraining, few-shot pools, inspection) resolves
its directory with :func:`resolve_dataset` and reads through the returned
:class:`DatasetFiles`, so that all of them agree on what the dataset is.

With a ``manifest.json`` (a directory written by ``cmtouch collect``):

- exactly the shards it lists are read; every other ``*.tfrecord*`` file
  under the directory (a copied shard, a ``.bak``, a leftover of a crash, a
  ``... (copy).tfrecord``) is ignored and *named* (``DatasetFiles.ignored``,
  and an :class:`IgnoredFilesWarning`);
- each listed shard must exist with the listed size (a zero-length file is
  an error), and with ``verify=True`` its sha256 (streamed) must match, so
  an edited payload whose record CRCs were recomputed is refused;
- held-out episodes come from the manifest (``k < test_per_class`` of each
  class, i.e. ``Manifest.held_out_ids``), never from file names: the split
  is applied per record from the shard's ``[start, end)`` range, and each
  decoded ``episode_index`` is checked against it;
- ``complete: false`` (an interrupted or growing collection) is refused
  unless ``allow_incomplete=True``.

Without a manifest (the official release, linked by
:func:`cmtouch.data.official.link_release`) the file-name rules hold: every
``*.tfrecord*`` file under the directory (recursive, hidden files excluded),
the release's few-shot subsets (``_train48``) and per-object files
(``_obj3_``) left out as repeats, held out = a ``val``/``test`` token in the
name; in addition a zero-length file is an error.

``DatasetFiles.digest`` names the dataset's contents for run identity (a
checkpoint or feature cache bound to its data): from the manifest's sha256s
(no hashing needed) or, without one, from the files' contents (or only
their names, sizes and mtimes with ``verify=False``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from cmtouch.data import tfrecord
from cmtouch.data.layout import HELD_OUT_RE, index_of
from cmtouch.data.manifest import MANIFEST_NAME, Manifest, ManifestError, check_shard, shard_path
from cmtouch.data.schema import EPISODE_INDEX
from cmtouch.files import sha256_file

__all__ = [
    "DUPLICATE_RE",
    "DatasetError",
    "DatasetFiles",
    "IgnoredFilesWarning",
    "resolve_dataset",
]

#: Release files that repeat episodes of the full files (few-shot subsets, per-object pose files).
DUPLICATE_RE = re.compile(r"(_train\d+)|(_obj\d+_)")

# sha256 of files already verified in this process, by (realpath, size, mtime_ns, inode): the six
# checkpoints of one notebook read the same shards; an edit changes mtime (or size) and is re-hashed.
_HASHES: dict[tuple[str, int, int, int], str] = {}


class DatasetError(ValueError):
    """A dataset directory that cannot be read as it is (the message names the file)."""


class IgnoredFilesWarning(UserWarning):
    """Files under a dataset directory that its manifest does not list (not read)."""


def _sha256_cached(path: str) -> str:
    st = os.stat(path)
    key = (os.path.realpath(path), st.st_size, st.st_mtime_ns, st.st_ino)
    if key not in _HASHES:
        _HASHES[key] = sha256_file(path)
    return _HASHES[key]


@dataclasses.dataclass(frozen=True)
class DatasetFiles:
    """The resolved files of a dataset directory.

    Attributes:
      root: the directory.
      manifest: its ``manifest.json``, or None (file-name rules).
      dataset: ``"props"`` / ``"ycb"`` from the manifest, else None.
      complete: the manifest's ``complete`` flag (None without one).
      train_paths: shards holding training episodes (manifest order: class, k).
      test_paths: shards holding held-out episodes.
      test_per_class: the manifest's held-out count per class (None without one).
      held_out_ids: global ids of the held-out episodes (manifest), else None.
      held_out_rule: the rule, in words (for messages and records).
      digest: ``"sha256:<hex>"`` of the contents (see the module doc); the
        prefix is ``"stat:"`` for a manifest-less directory read with
        ``verify=False``.
      ignored: files under ``root`` that look like shards and are not read.
      verified: every file's sha256 was checked (manifest) or hashed.
      episodes: episodes in the listed shards (None without a manifest).
      shard_ranges: path → (class id, start, end) of every listed shard.
    """

    root: Path
    manifest: Path | None
    dataset: str | None
    complete: bool | None
    train_paths: tuple[str, ...]
    test_paths: tuple[str, ...]
    test_per_class: int | None
    held_out_ids: frozenset[int] | None
    held_out_rule: str
    digest: str
    ignored: tuple[str, ...] = ()
    verified: bool = False
    episodes: int | None = None
    shard_ranges: Mapping[str, tuple[int, int, int]] = dataclasses.field(default_factory=dict)

    @property
    def paths(self) -> list[str]:
        """Every file read (train and test), sorted, once each."""
        return sorted(set(self.train_paths) | set(self.test_paths))

    def identity(self) -> dict[str, Any]:
        """What a run bound to this data records (and compares on resume)."""
        return {"data_dir": str(self.root), "digest": self.digest, "dataset": self.dataset,
                "manifest": self.manifest is not None, "test_per_class": self.test_per_class,
                "held_out_rule": self.held_out_rule}

    def _is_test_record(self, path: str, index: int) -> bool:
        if self.manifest is None:
            return path in self.test_paths
        _class_id, start, _end = self.shard_ranges[path]
        return start + index < int(self.test_per_class or 0)

    def iter_labelled(self, split: str = "all", **kwargs: Any) -> Iterator[tuple[dict[str, Any], bool]]:
        """Streams ``(episode, is_test)`` of a split, CRC-checked.

        Args:
          split: ``"train"``, ``"test"`` or ``"all"``.
          **kwargs: passed to :func:`cmtouch.data.tfrecord.iter_episodes`
            (``keys``, ``check_dims``, ``skip_corrupt``, ``stats`` …; not
            ``select`` / ``with_location``).

        Yields:
          Episodes in file and record order with their held-out flag.

        Raises:
          DatasetError: a decoded ``episode_index`` differs from the one the
            manifest's shard range says (the message names file and record).
          CorruptRecordError: as ``iter_episodes``.
        """
        if split not in ("train", "test", "all"):
            raise ValueError(f"split must be 'train', 'test' or 'all', got {split!r}")
        paths = {"train": self.train_paths, "test": self.test_paths, "all": self.paths}[split]
        if not paths:
            return
        want = {"train": False, "test": True}.get(split)

        def select(path: str, index: int) -> bool:
            if self.manifest is not None:
                _class_id, start, end = self.shard_ranges[path]
                if start + index >= end:  # extra records would repeat episodes of the next shard
                    raise DatasetError(f"{path}: record {index} lies past the manifest's range k {start}–{end - 1} "
                                       f"({end - start} records); the shard does not match its name")
            return want is None or self._is_test_record(path, index) == want

        for path, index, ep in tfrecord.iter_episodes(list(paths), select=select, with_location=True, **kwargs):
            if self.manifest is not None:
                class_id, start, _end = self.shard_ranges[path]
                expected = index_of(str(self.dataset), class_id, start + index)
                got = ep.get(EPISODE_INDEX)
                if got is not None and int(got) >= 0 and int(got) != expected:
                    raise DatasetError(f"{path}: record {index} holds episode {int(got)}, the manifest's range "
                                       f"says {expected}; the shard does not match its name")
            yield ep, self._is_test_record(path, index)

    def iter_episodes(self, split: str = "train", **kwargs: Any) -> Iterator[dict[str, Any]]:
        """Streams the episodes of a split (``"train"``, ``"test"`` or ``"all"``); see :meth:`iter_labelled`."""
        for ep, _ in self.iter_labelled(split, **kwargs):
            yield ep

    def describe(self) -> str:
        """One line: what was resolved (for logs and notebooks)."""
        src = f"manifest {self.manifest}" if self.manifest else "no manifest (file-name rules)"
        n = f"{self.episodes} episodes, " if self.episodes is not None else ""
        ign = f"; ignored {len(self.ignored)} unlisted file(s): {', '.join(self.ignored[:3])}" if self.ignored else ""
        return (f"{self.root}: {src}; {n}{len(self.train_paths)} train / {len(self.test_paths)} test file(s); "
                f"held out: {self.held_out_rule}; {'verified' if self.verified else 'not verified'}; "
                f"{self.digest[:19]}{ign}")


def _shard_like_files(root: Path) -> list[str]:
    """Relative paths of every file under ``root`` whose name contains ``.tfrecord``."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(filenames):
            if ".tfrecord" in name:
                out.append(os.path.relpath(os.path.join(dirpath, name), root))
    return out


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def resolve_dataset(data_dir: str | os.PathLike[str], *, verify: bool = True, allow_incomplete: bool = False,
                    warn: bool = True) -> DatasetFiles:
    """Resolves the files of a dataset directory (see the module doc for the rules).

    Args:
      data_dir: a collection directory (with ``manifest.json``) or a
        directory of released TFRecords.
      verify: check every listed shard's sha256 (streamed; results are
        cached in-process by path, size, mtime and inode). False checks
        existence and size only: for huge trusted data.
      allow_incomplete: accept a manifest with ``complete: false``.
      warn: emit an :class:`IgnoredFilesWarning` naming unlisted files.

    Returns:
      The resolved :class:`DatasetFiles`.

    Raises:
      FileNotFoundError: ``data_dir`` is not a directory, or (no manifest)
        holds no ``*.tfrecord*`` file.
      DatasetError: an invalid manifest; a listed shard missing, of another
        size or sha256; ``complete: false``; a zero-length file; manifests
        only in subdirectories. Every message names the file.
    """
    root = Path(data_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset directory {root} does not exist" if not root.exists()
                                else f"dataset path {root} is not a directory")
    if (root / MANIFEST_NAME).exists():
        files = _resolve_manifest(root, verify=verify, allow_incomplete=allow_incomplete)
    else:
        files = _resolve_release(root, verify=verify)
    if warn and files.ignored:
        shown = ", ".join(files.ignored[:10]) + (f", … ({len(files.ignored)} in all)" if len(files.ignored) > 10 else "")
        warnings.warn(f"{root}: ignored {len(files.ignored)} file(s) that "
                      f"{'the manifest does not list' if files.manifest else 'repeat the full release files'}: "
                      f"{shown}", IgnoredFilesWarning, stacklevel=2)
    return files


def _resolve_manifest(root: Path, *, verify: bool, allow_incomplete: bool) -> DatasetFiles:
    path = root / MANIFEST_NAME
    try:
        manifest = Manifest.load(root)
    except ManifestError as e:
        raise DatasetError(str(e)) from None
    assert manifest is not None
    try:
        manifest.check_complete(str(path))
    except ManifestError as e:
        raise DatasetError(str(e)) from None
    if not manifest.complete and not allow_incomplete:
        have = manifest.counts_per_class()
        asked = sum(manifest.requested.values())
        raise DatasetError(
            f"{path}: incomplete collection (complete: false; {sum(have.values())} of {asked} requested episodes "
            "on disk); finish it by rerunning the collection, or allow an incomplete dataset explicitly "
            "(allow_incomplete=True / --allow-incomplete)"
        )
    tpc = int(manifest.identity.get("test_per_class", 0))
    train, test, ranges = [], [], {}
    for name, rec in sorted(manifest.shards.items()):
        try:
            shard = shard_path(root, name)  # a plain name of root, no symlink out of it
            check_shard(shard, rec, verify=False)  # exists, listed size (a zero-length file fails here)
            if verify and _sha256_cached(shard) != rec.sha256:
                raise ManifestError(f"{shard}: contents differ from the manifest's sha256 (modified or corrupt)")
        except ManifestError as e:
            raise DatasetError(f"{e}; restore it, or recollect it (delete the file and its manifest entry, "
                               "rerun the collection)") from None
        ranges[shard] = (rec.class_id, rec.start, rec.end)
        if rec.end > tpc:
            train.append(shard)
        if rec.start < tpc:
            test.append(shard)
    listed = set(manifest.shards)
    ignored = tuple(p for p in _shard_like_files(root) if p not in listed)
    digest = _digest({"kind": "manifest", "dataset": manifest.dataset, "test_per_class": tpc,
                      "shards": [[n, s.sha256, s.class_id, s.start, s.end] for n, s in sorted(manifest.shards.items())]})
    return DatasetFiles(
        root=root, manifest=path, dataset=manifest.dataset, complete=manifest.complete,
        train_paths=tuple(train), test_paths=tuple(test), test_per_class=tpc,
        held_out_ids=manifest.held_out_ids(),
        held_out_rule=f"manifest: the first {tpc} episodes (k < {tpc}) of every class",
        digest="sha256:" + digest, ignored=ignored, verified=verify, episodes=manifest.num_episodes(),
        shard_ranges=ranges,
    )


def _resolve_release(root: Path, *, verify: bool) -> DatasetFiles:
    nested = sorted(str(p) for p in root.rglob(MANIFEST_NAME))
    if nested:
        raise DatasetError(f"{root} has no {MANIFEST_NAME} but {nested[0]} exists"
                           f"{f' (and {len(nested) - 1} more)' if len(nested) > 1 else ''}: "
                           "point at the collection directory itself")
    found = sorted(str(p) for p in root.glob("**/*.tfrecord*") if p.is_file())
    if not found:
        raise FileNotFoundError(f"no *.tfrecord* files under {root} (and no {MANIFEST_NAME})")
    ignored = tuple(os.path.relpath(p, root) for p in found if DUPLICATE_RE.search(Path(p).name))
    paths = [p for p in found if not DUPLICATE_RE.search(Path(p).name)]
    for p in paths:
        if os.path.getsize(p) == 0:
            raise DatasetError(f"{p}: zero-length file (an interrupted copy or download?); remove or replace it")
    test = [p for p in paths if HELD_OUT_RE.search(Path(p).name)]
    train = [p for p in paths if p not in set(test)]
    entries = []
    for p in paths:
        st = os.stat(p)
        rel = os.path.relpath(p, root)
        entries.append([rel, st.st_size, _sha256_cached(p)] if verify else [rel, st.st_size, st.st_mtime_ns])
    digest = _digest({"kind": "files" if verify else "stat", "files": entries, "test": [os.path.relpath(p, root) for p in test]})
    return DatasetFiles(
        root=root, manifest=None, dataset=None, complete=None, train_paths=tuple(train), test_paths=tuple(test),
        test_per_class=None, held_out_ids=None,
        held_out_rule="files whose name has a val/test token", digest=("sha256:" if verify else "stat:") + digest,
        ignored=ignored, verified=verify,
    )
