"""A collection directory as the collector writes it (shards + manifest), of random episodes: test data."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from cmtouch.data import layout, schema
from cmtouch.data import tfrecord as tfr
from cmtouch.data.manifest import Manifest, ShardRecord, package_versions


def write_collection(out: Path, dataset: str = "props", classes: Sequence[int] = (0, 1), per_class: int = 4,
                     test_per_class: int = 1, *, shard_size: int | None = None, length: int = 4,
                     complete: bool = True, test_names: bool = True) -> Manifest:
    """Writes ``per_class`` random episodes per class (``shard_size`` a shard, default one shard a class).

    YCB episodes carry pose ids (episode k of a class has pose k mod 60); ``test_names`` False
    writes the held-out episodes under training names (a collection that does not separate them).
    """
    out.mkdir(parents=True, exist_ok=True)
    shards = {}
    for c in classes:
        for start, end in layout.shard_ranges(per_class, shard_size or per_class, test_per_class if test_names else 0):
            name = layout.shard_name(dataset, c, start, end, test=test_names and end <= test_per_class)
            eps = [schema.random_episode(seed=layout.index_of(dataset, c, k), length=length, object_id=c,
                                         orientation_id=k % 60 if dataset == "ycb" else None,
                                         episode_index=layout.index_of(dataset, c, k)) for k in range(start, end)]
            sha = tfr.write_episodes(out / name, eps)
            shards[name] = ShardRecord(name=name, class_id=c, start=start, end=end, sha256=sha,
                                       bytes=(out / name).stat().st_size, poses={-1: end - start})
    manifest = Manifest(identity={"dataset": dataset, "test_per_class": test_per_class, "policy": "random", "seed": 0},
                        env={}, versions=package_versions(), config={}, requested={c: per_class for c in classes},
                        shards=shards, complete=complete)
    manifest.write(out)
    return manifest
