"""The scaling study: its runs, their kept checkpoints, the shuffled-pairs control, runs side by side."""

from __future__ import annotations

from pathlib import Path

import pytest

from cmtouch import pretrain_scaling as ps
from cmtouch.data import layout, schema
from cmtouch.data import tfrecord as tfr
from cmtouch.data.manifest import Manifest, ShardRecord, package_versions
from cmtouch.train import PretrainConfig, list_checkpoints, load_checkpoint

TINY = dict(batch_size=2, seq_len=8, vision_steps=3, ckpt_every=0, latent_dim=16, vision_channels=(4,),
            touch_hidden=(16,), head_hidden=8, decoder_channels=(8, 8, 4, 4, 4), device="cpu", prefetch=0, num_threads=1)


def tiny_dataset(out: Path, dataset: str, classes=(0, 1, 2), per_class: int = 3, test_per_class: int = 1,
                 length: int = 10) -> Path:
    """A collection directory as the collector writes it (shards + manifest), of random episodes."""
    out.mkdir(parents=True, exist_ok=True)
    shards = {}
    for c in classes:
        for start, end in layout.shard_ranges(per_class, per_class, test_per_class):
            name = layout.shard_name(dataset, c, start, end, test=end <= test_per_class)
            eps = [schema.random_episode(seed=layout.index_of(dataset, c, k), length=length, object_id=c,
                                         orientation_id=k % 60 if dataset == "ycb" else None,
                                         episode_index=layout.index_of(dataset, c, k)) for k in range(start, end)]
            sha = tfr.write_episodes(out / name, eps)
            shards[name] = ShardRecord(name=name, class_id=c, start=start, end=end, sha256=sha,
                                       bytes=(out / name).stat().st_size, poses={-1: end - start})
    Manifest(identity={"dataset": dataset, "test_per_class": test_per_class, "policy": "random", "seed": 0}, env={},
             versions=package_versions(), config={}, requested={c: per_class for c in classes}, shards=shards,
             complete=True).write(out)
    return out


def test_plan_lists_the_arms_and_refuses_a_run_twice() -> None:
    runs = ps.plan(["gen", "cmc"], [100, 101], 3200, control_seeds=[100], ycb_seeds=[100], ycb_steps=1600)
    assert [r.name for r in runs] == ["gen/props-seed100", "gen/props-seed101", "cmc/props-seed100",
                                      "cmc/props-seed101", "gen-shuffled/props-seed100", "gen/ycb-seed100"]
    assert runs[-1].steps == 1600 and runs[4].shuffled and not runs[0].shuffled
    assert ps.kept_steps(runs[-1], [0, 100, 800, 3200]) == (0, 100, 800, 1600)
    with pytest.raises(ValueError, match="twice"):
        ps.plan(["gen"], [1, 1], 10)


def test_runs_side_by_side_keep_their_checkpoints_and_the_control_its_flag(tmp_path: Path) -> None:
    tiny_dataset(tmp_path / "data" / "props", "props")
    runs = ps.plan(["gen"], [0], 4, control_seeds=[0])
    recipe = PretrainConfig(**TINY)
    got = ps.run_all(runs, recipe, tmp_path, [0, 2], workers=2, report=lambda _: None)
    assert set(got) == {"gen/props-seed0", "gen-shuffled/props-seed0"}
    for r in runs:
        assert [s for s, _ in list_checkpoints(r.directory(tmp_path))] == [0, 2, 4]
        config = load_checkpoint(got[r.name])["config"]
        assert config["shuffled_pairs"] is r.shuffled and config["objective"] == "gen" and config["seed"] == 0
    # Same seed, same init: the two arms' step 0 are the same encoder; training apart, they differ.
    a, b = (load_checkpoint(r.directory(tmp_path) / "ckpt-00000000.pt")["model"] for r in runs)
    assert all(bool((a[k] == b[k]).all()) for k in a)
    assert ps.run_all(runs, recipe, tmp_path, [0, 2], workers=1, report=lambda _: None) == got  # finished: at once
