"""Fault injection (issue #13): nothing stale, nothing silently wrong.

One test per case: each asserts the error (or exit code), that the message
names the file / key, and that nothing was lost or silently changed.
"""

from __future__ import annotations

import gzip
import json
import os
import re
import struct
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest

from cmtouch import files, pipeline
from cmtouch.data import dataset as ds
from cmtouch.data import layout, schema
from cmtouch.data import tfrecord as tfr
from cmtouch.data.manifest import Manifest, ShardRecord, machine_info, package_versions
from cmtouch.locks import DirectoryLock, LockedError

KEYS = (schema.JOINTS_POS, schema.SPATIAL_TOUCH)


# --------------------------------------------------------------------------
# A synthetic collection directory: shards + manifest, as the collector writes them.


def make_collection(out: Path, *, dataset: str = "props", classes=(0, 1), per_class: int = 4, test_per_class: int = 1,
                    shard_size: int = 2, complete: bool = True, test_names: bool = True) -> Manifest:
    out.mkdir(parents=True, exist_ok=True)
    shards = {}
    for c in classes:
        for start, end in layout.shard_ranges(per_class, shard_size, test_per_class if test_names else 0):
            name = layout.shard_name(dataset, c, start, end, test=test_names and end <= test_per_class)
            eps = [schema.random_episode(seed=layout.index_of(dataset, c, k), length=4, object_id=c,
                                         episode_index=layout.index_of(dataset, c, k)) for k in range(start, end)]
            sha = tfr.write_episodes(out / name, eps)
            shards[name] = ShardRecord(name=name, class_id=c, start=start, end=end, sha256=sha,
                                       bytes=(out / name).stat().st_size, poses={-1: end - start})
    m = Manifest(identity={"dataset": dataset, "test_per_class": test_per_class, "policy": "random", "seed": 0},
                 env={}, versions=package_versions(), config={}, requested={c: per_class for c in classes},
                 shards=shards, complete=complete)
    m.write(out)
    return m


def ids(files_: ds.DatasetFiles, split: str) -> list[int]:
    return sorted(int(e["episode_index"]) for e in files_.iter_episodes(split, keys=KEYS))


def snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture
def collection(tmp_path) -> Path:
    d = tmp_path / "props"
    make_collection(d)
    return d


TRAIN_IDS = sorted(layout.index_of("props", c, k) for c in (0, 1) for k in range(1, 4))
TEST_IDS = sorted(layout.index_of("props", c, 0) for c in (0, 1))


def test_manifest_dataset_reads_exactly_its_shards_and_split(collection):
    f = ds.resolve_dataset(collection)
    assert f.manifest == collection / "manifest.json" and f.dataset == "props" and f.verified
    assert ids(f, "train") == TRAIN_IDS and ids(f, "test") == TEST_IDS
    assert f.held_out_ids == frozenset(TEST_IDS) and f.ignored == () and f.episodes == 8
    assert [flag for _, flag in f.iter_labelled(keys=KEYS)].count(True) == 2
    assert f.digest.startswith("sha256:") and f.digest == ds.resolve_dataset(collection, verify=False).digest
    assert "manifest" in f.describe()


def test_unlisted_copies_backups_and_leftovers_are_ignored_and_named(collection):
    test_shard = collection / "props-c00-k0000000-0000001-test.tfrecord"
    train_shard = collection / "props-c00-k0000001-0000003.tfrecord"
    extra = {
        "props-c00-k0000000-0000001-test (copy).tfrecord": test_shard,  # escapes the -test name rule
        "props-c00-k0000001-0000003.tfrecord.bak": train_shard,
        "props-c05-k0000000-0000002.tfrecord": train_shard,  # a leftover shard of another class
        "sub/props-c00-k0000001-0000003.tfrecord": train_shard,
    }
    for name, src in extra.items():
        (collection / name).parent.mkdir(exist_ok=True)
        (collection / name).write_bytes(src.read_bytes())
    with pytest.warns(ds.IgnoredFilesWarning, match=r"test \(copy\)\.tfrecord"):
        f = ds.resolve_dataset(collection)
    assert sorted(f.ignored) == sorted(extra)
    assert ids(f, "train") == TRAIN_IDS  # no held-out episode became training data, nothing read twice
    assert ids(f, "test") == TEST_IDS


@pytest.mark.parametrize("fault", ["zero-length", "missing", "truncated"])
def test_listed_shard_missing_or_zero_length_is_an_error_naming_it(collection, fault):
    shard = collection / "props-c01-k0000001-0000003.tfrecord"
    if fault == "missing":
        shard.unlink()
    else:
        data = shard.read_bytes()
        shard.write_bytes(b"" if fault == "zero-length" else data[:-7])
    before = snapshot(collection)
    with pytest.raises(ds.DatasetError, match=str(shard)):
        ds.resolve_dataset(collection, verify=False)
    assert snapshot(collection) == before


def test_payload_edit_with_recomputed_crc_is_caught_by_sha256(collection):
    shard = collection / "props-c00-k0000001-0000003.tfrecord"
    ds.resolve_dataset(collection)  # verified once (and cached) before the edit
    records = [bytearray(r) for _, _, r in tfr.iter_records(shard)]
    records[0][-20] ^= 0xFF  # a byte of array data; the frames are rewritten with valid CRCs
    tfr.write_records(shard, [bytes(r) for r in records])
    assert sum(1 for _ in tfr.iter_records(shard)) == 2  # the CRCs alone accept it
    with pytest.raises(ds.DatasetError, match=f"{shard}.*sha256"):
        ds.resolve_dataset(collection)
    ds.resolve_dataset(collection, verify=False)  # the --no-verify escape: size only


def test_incomplete_collection_is_refused_unless_allowed(tmp_path):
    d = tmp_path / "props"
    make_collection(d, complete=False)
    with pytest.raises(ds.DatasetError, match=r"manifest\.json: incomplete collection.*allow_incomplete"):
        ds.resolve_dataset(d)
    f = ds.resolve_dataset(d, allow_incomplete=True)
    assert f.complete is False and ids(f, "train") == TRAIN_IDS


def test_held_out_episodes_come_from_the_manifest_not_file_names(tmp_path):
    d = tmp_path / "props"
    # One shard per class holding k = 0..3, no "-test" in any name; test_per_class = 1.
    make_collection(d, per_class=4, shard_size=4, test_per_class=1, test_names=False)
    assert not any("test" in p.name for p in d.iterdir())
    f = ds.resolve_dataset(d)
    assert f.train_paths == f.test_paths  # mixed shards: the split is per record
    assert ids(f, "train") == TRAIN_IDS and ids(f, "test") == TEST_IDS


def test_a_shard_holding_other_episodes_than_its_range_is_refused(tmp_path):
    d = tmp_path / "props"
    m = make_collection(d)
    name = "props-c00-k0000001-0000003.tfrecord"
    eps = [schema.random_episode(seed=k, length=4, object_id=0, episode_index=999) for k in range(2)]
    m.shards[name].sha256 = tfr.write_episodes(d / name, eps)
    m.shards[name].bytes = (d / name).stat().st_size
    m.write(d)
    f = ds.resolve_dataset(d)
    with pytest.raises(ds.DatasetError, match=f"{d / name}: record 0 holds episode 999"):
        ids(f, "train")


def test_invalid_manifest_and_missing_directory_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "nope")):
        ds.resolve_dataset(tmp_path / "nope")
    d = tmp_path / "props"
    d.mkdir()
    (d / "manifest.json").write_text("{not json")
    with pytest.raises(ds.DatasetError, match=r"manifest\.json: not valid JSON"):
        ds.resolve_dataset(d)


def test_growing_or_replacing_the_data_changes_the_digest(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    make_collection(a)
    make_collection(b, per_class=6)
    assert ds.resolve_dataset(a).digest != ds.resolve_dataset(b).digest
    make_collection(tmp_path / "c")
    assert ds.resolve_dataset(a).digest == ds.resolve_dataset(tmp_path / "c").digest  # contents, not location


def test_release_without_manifest_keeps_name_rules_and_refuses_zero_length(tmp_path):
    d = tmp_path / "props"
    d.mkdir()
    ep = lambda i: schema.random_episode(seed=i, length=4, object_id=i)
    tfr.write_episodes(d / "cmtouch_touch_props_all_im64_train.tfrecords", [ep(0), ep(1)])
    tfr.write_episodes(d / "cmtouch_touch_props_all_im64_val.tfrecords", [ep(2)])
    tfr.write_episodes(d / "cmtouch_touch_props_all_im64_train48.tfrecords", [ep(0)])
    tfr.write_episodes(d / "extra-test (copy).tfrecord", [ep(3)])
    with pytest.warns(ds.IgnoredFilesWarning, match="train48"):
        f = ds.resolve_dataset(d)
    assert f.manifest is None and f.digest.startswith("sha256:")
    assert [Path(p).name for p in f.train_paths] == ["cmtouch_touch_props_all_im64_train.tfrecords"]
    assert sorted(Path(p).name for p in f.test_paths) == ["cmtouch_touch_props_all_im64_val.tfrecords",
                                                         "extra-test (copy).tfrecord"]
    assert ds.resolve_dataset(d, verify=False, warn=False).digest.startswith("stat:")
    (d / "cmtouch_touch_props_all_im64_val2.tfrecords").write_bytes(b"")
    with pytest.raises(ds.DatasetError, match=r"im64_val2\.tfrecords: zero-length"):
        ds.resolve_dataset(d, warn=False)


def test_manifests_only_in_subdirectories_are_an_error(tmp_path):
    make_collection(tmp_path / "data" / "props")
    with pytest.raises(ds.DatasetError, match=r"props/manifest\.json exists.*collection directory itself"):
        ds.resolve_dataset(tmp_path / "data")


# --------------------------------------------------------------------------
# Leaks: gzip allocation, stale temporaries.


def test_gzip_bomb_allocates_no_more_than_the_declared_record(tmp_path):
    length = 32 << 20
    header = struct.pack("<Q", length)
    raw = header + struct.pack("<I", tfr.masked_crc32c(header)) + bytes(length) + b"\0" * 4
    path = tmp_path / "bomb.tfrecord.gz"
    path.write_bytes(gzip.compress(raw, 6))
    assert path.stat().st_size < length // 100
    tracemalloc.start()
    try:
        with pytest.raises(tfr.CorruptRecordError, match=f"{path}: record 0: data checksum"):
            list(tfr.iter_records(path, max_record_bytes=length))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1.25 * length, peak / length  # was ~2× (chunks + join + copy)


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temporaries_of_killed_writers_are_removed_on_the_next_write(tmp_path):
    old = time.time() - 3600
    dead = _dead_pid()
    stale = tmp_path / f".ckpt-100.pt.tmp-{dead}-0123abcd"
    other = tmp_path / f".loss.csv.tmp-{dead}-0123abce"
    young = tmp_path / f".loss.csv.tmp-{dead}-0123abcf"
    live = tmp_path / f".loss.csv.tmp-{os.getpid()}-0123abd0"
    for p in (stale, other, young, live):
        p.write_bytes(b"partial")
    for p in (stale, other, live):
        os.utime(p, (old, old))
    files.atomic_write_bytes(tmp_path / "ckpt-100.pt", b"done")
    assert not stale.exists() and other.exists()  # a write cleans its own name only
    assert files.remove_stale_temps(tmp_path) == [other]
    assert young.exists() and live.exists()  # too young to judge; a live writer's
    assert (tmp_path / "ckpt-100.pt").read_bytes() == b"done"
    ancient = time.time() - 3 * 24 * 3600
    os.utime(live, (ancient, ancient))
    assert files.remove_stale_temps(tmp_path) == [live]  # pid reuse: too old whatever the pid


# --------------------------------------------------------------------------
# Locks, machine info.


def test_directory_lock_refuses_a_second_writer_naming_the_holder(tmp_path):
    with DirectoryLock(tmp_path / "pretrain", what="pretraining") as lock:
        assert lock.held
        with pytest.raises(LockedError, match=rf"another pretraining is writing to {tmp_path / 'pretrain'}.*pid {os.getpid()}"):
            DirectoryLock(tmp_path / "pretrain", what="pretraining").acquire()
    with DirectoryLock(tmp_path / "pretrain"):  # released
        pass
    code = ("import os, sys; from cmtouch.locks import DirectoryLock; DirectoryLock(sys.argv[1]).acquire(); "
            "os.kill(os.getpid(), 9)")
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "killed")], check=False)
    with DirectoryLock(tmp_path / "killed"):  # a killed holder leaves no stale lock
        pass


def test_manifest_records_the_machine_next_to_package_versions():
    info = machine_info()
    assert set(info) == {"machine", "cpu_model", "cpu_flags"}
    assert set(info) <= set(package_versions())
    if sys.platform.startswith("linux") and info["machine"] == "x86_64":
        assert "sse2" in (info["cpu_flags"] or "").split()


# --------------------------------------------------------------------------
# Pipeline: preset errors are one line naming file and key, exit 1, nothing written.

BASE = "stages:\n  - notebook: 00_environment.ipynb\n"
BAD_PRESETS = {
    "stages_not_list": ("stages: 5\n", r"'stages' must be a list.*int 5"),
    "stage_not_mapping": ("stages: [5]\n", r"stage 0: expected a mapping"),
    "steps_string": ("stages:\n  - notebook: 02_pretraining.ipynb\n    parameters: {steps: ten}\n",
                     r"stage 0 \(02_pretraining.ipynb\): parameters\.steps: expected an int .*'ten'"),
    "float_for_int": (BASE + "    parameters: {render_size: 4.5}\n", r"parameters\.render_size: expected an int"),
    "bool_for_int": (BASE + "    parameters: {render_size: true}\n", r"parameters\.render_size: expected an int"),
    "list_item": ("stages:\n  - notebook: 03_few_shot.ipynb\n    parameters: {shots: [1, two]}\n",
                  r"parameters\.shots: item 1: expected an int"),
    "foreach_string": ("stages:\n  - notebook: 02_pretraining.ipynb\n    foreach: {objective: l3}\n",
                       r"foreach\.objective must be a list of values, got str 'l3'; for one value write \[l3\]"),
    "foreach_empty": ("stages:\n  - notebook: 02_pretraining.ipynb\n    foreach: {objective: []}\n",
                      r"foreach\.objective is an empty list"),
    "foreach_type": ("stages:\n  - notebook: 02_pretraining.ipynb\n    foreach: {steps: [1, x]}\n",
                     r"foreach\.steps\[1\]: expected an int"),
    "parameters_list": (BASE + "    parameters: [1]\n", r"'parameters' must be a mapping"),
    "needs_number": (BASE + "  - notebook: 04_tables.ipynb\n    needs: 3\n", r"stage 1 \(04_tables.ipynb\): 'needs' must be"),
    "name_escape": (BASE + "    name: ../../../x\n", r"stage name '\.\./\.\./\.\./x' is not a plain file name"),
    "name_template": ("stages:\n  - notebook: 02_pretraining.ipynb\n    name: p-{nope}\n    foreach: {objective: [l3]}\n",
                      r"name 'p-\{nope\}': cannot fill it"),
    "notebook_escape": ("stages:\n  - notebook: ../../x.ipynb\n", r"notebook '\.\./\.\./x\.ipynb' is not a plain \.ipynb"),
    "notebook_type": ("stages:\n  - notebook: [a]\n", r"'notebook' must be a file name"),
    "reserved": (BASE + "    parameters: {out_dir: /tmp/x}\n", r"parameters \['out_dir'\] are set by the pipeline"),
    "description": ("description: [1]\n" + BASE, r"'description' must be text"),
}


@pytest.fixture
def presets(tmp_path, monkeypatch) -> Path:
    d = tmp_path / "presets"
    d.mkdir()
    monkeypatch.setattr(pipeline, "PRESETS", d)
    return d


@pytest.mark.parametrize("case", sorted(BAD_PRESETS))
def test_preset_errors_are_one_line_naming_file_and_key(case, presets, tmp_path, capsys):
    text, pattern = BAD_PRESETS[case]
    (presets / f"{case}.yaml").write_text(text)
    runs = tmp_path / "runs"
    rc = pipeline.main(["--preset", case, "--runs-dir", str(runs), "--figures-dir", str(tmp_path / "fig"),
                        "--artifacts-dir", str(tmp_path / "art")])
    err = capsys.readouterr().err
    assert rc == 1
    assert err.startswith(f"error: {presets / case}.yaml") and err.count("\n") == 1, err
    assert re.search(pattern, err), err
    assert not runs.exists() and not (tmp_path / "fig").exists()  # nothing written


@pytest.mark.parametrize("name", ["../../x", "a/b", "..", "x.yaml", ""])
def test_preset_names_are_confined_to_presets(name, tmp_path, capsys):
    (tmp_path / "x.yaml").write_text(BASE)
    rc = pipeline.main(["--preset", name, "--dry-run", "--runs-dir", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert rc == 1 and f"invalid preset name {name!r}" in err and "available:" in err
    assert not (tmp_path / "runs").exists()


def test_every_shipped_preset_validates_and_types_check():
    for name in pipeline.available_presets():
        assert pipeline.load_preset(name)


def _fake_execute(calls):
    def execute(src, out, parameters=None, **kw):
        calls.append(Path(out).stem)
        Path(out).write_text(json.dumps({"parameters": parameters}))
    return execute


def test_full_disk_names_the_path_and_caches_nothing(presets, tmp_path, monkeypatch, capsys):
    import errno

    import papermill as pm

    (presets / "p.yaml").write_text(BASE)
    runs = tmp_path / "runs"

    def full(src, out, **kw):
        raise OSError(errno.ENOSPC, "No space left on device", out)

    monkeypatch.setattr(pm, "execute_notebook", full)
    rc = pipeline.main(["--preset", "p", "--runs-dir", str(runs), "--figures-dir", str(tmp_path / "f"),
                        "--artifacts-dir", str(tmp_path / "a")])
    err = capsys.readouterr().err
    assert rc == 1 and f"cannot write {runs / '00_environment.ipynb'}: No space left on device" in err
    assert not (runs / ".stages" / "00_environment.json").exists()
    # The notebook ran but its record cannot be written: named too.
    calls: list[str] = []
    monkeypatch.setattr(pm, "execute_notebook", _fake_execute(calls))

    def no_record(path, obj):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(pipeline, "atomic_write_json", no_record)
    rc = pipeline.main(["--preset", "p", "--runs-dir", str(runs), "--figures-dir", str(tmp_path / "f"),
                        "--artifacts-dir", str(tmp_path / "a")])
    err = capsys.readouterr().err
    assert rc == 1 and f"cannot write its record {runs / '.stages' / '00_environment.json'}" in err


def test_pipeline_removes_stale_temporaries_of_a_killed_run(presets, tmp_path, monkeypatch):
    import papermill as pm

    (presets / "p.yaml").write_text(BASE)
    runs = tmp_path / "runs"
    (runs / ".stages").mkdir(parents=True)
    stale = runs / ".stages" / f".00_environment.json.tmp-{_dead_pid()}-00ff00ff"
    stale.write_text("{")
    os.utime(stale, (time.time() - 600, time.time() - 600))
    monkeypatch.setattr(pm, "execute_notebook", _fake_execute([]))
    pipeline.run("p", runs, tmp_path / "f", artifacts_dir=tmp_path / "a")
    assert not stale.exists()


def test_nan_in_a_training_episode_is_named(tmp_path):
    import numpy as np
    import pytest

    from cmtouch.data.synthetic import synthetic_paired_episodes
    from cmtouch.train import EpisodeBatches

    eps = synthetic_paired_episodes(3, 12, seed=0, image_size=16)
    eps[1]["shadowhand_motor/joints_vel"] = np.array(eps[1]["shadowhand_motor/joints_vel"], dtype=np.float32)
    eps[1]["shadowhand_motor/joints_vel"][4, 2] = np.nan
    eps[1]["episode_index"] = 17
    with pytest.raises(ValueError, match=r"episode_index 17 .*NaN/Inf"):
        EpisodeBatches(eps, 2, 8, 4)
