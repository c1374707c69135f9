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
from fake_collection import write_collection

from cmtouch import files, pipeline
from cmtouch.data import dataset as ds
from cmtouch.data import layout, schema
from cmtouch.data import tfrecord as tfr
from cmtouch.data.manifest import Manifest, ShardRecord, machine_info, package_versions
from cmtouch.locks import DirectoryLock, LockedError

KEYS = (schema.JOINTS_POS, schema.SPATIAL_TOUCH)


# --------------------------------------------------------------------------
# A synthetic collection directory: shards + manifest, as the collector writes them.


def make_collection(out: Path, **kw) -> Manifest:
    """Two props classes of four 4-step episodes (one held out), two episodes a shard, unless ``kw`` says otherwise."""
    return write_collection(out, **{"shard_size": 2, **kw})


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
    # Strict YAML (issue 20): a repeated key used to win silently, a tagged value to fail after mkdir.
    "duplicate_stages": ("stages:\n  - notebook: 00_environment.ipynb\nstages:\n  - notebook: 04_tables.ipynb\n",
                         r": line 3, column 1: duplicate key 'stages' \(first at line 1, column 1\)"),
    "duplicate_parameter": ("stages:\n  - notebook: 02_pretraining.ipynb\n    parameters: {steps: 2, steps: 300000}\n",
                            r": line 3, column 28: duplicate key 'steps' \(first at line 3, column 18\)"),
    "duplicate_in_a_stage": (BASE + "    notebook: 04_tables.ipynb\n", r": line 3, column \d+: duplicate key 'notebook'"),
    "set_tag": ("stages:\n  - notebook: 03_few_shot.ipynb\n    parameters: {methods: !!set {cmc, l3}}\n",
                r": line 3, column \d+: a value tagged !!set is not JSON data"),
    "python_tag": (BASE + "    parameters: {render_size: !!python/object/apply:os.system [ls]}\n",
                   r": line 3, column \d+: a value tagged !!python/object/apply:os.system is not JSON data"),
    "date": (BASE + "    parameters: {render_size: 2026-12-15}\n", r": line 3, column \d+: a value tagged !!timestamp is a date"),
    "infinite": ("stages:\n  - notebook: 02_pretraining.ipynb\n    parameters: {lr: .inf}\n",
                 r": line 3, column \d+: '\.inf' is not a finite number"),
    "key_not_text": (BASE + "    parameters: {1: 2}\n", r": line 3, column \d+: key 1 is int, not text"),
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


@pytest.mark.parametrize("name", ["../../x", "a/b", "..", "x.yaml", "", "smoke' ; touch X ; echo '"])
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

    real_write = pipeline.atomic_write_json

    def no_record(path, obj):
        if Path(path).suffix == ".json":  # the record; its ".running" marker still fits
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_write(path, obj)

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
    from cmtouch.train import EpisodeBatches, PretrainConfig

    eps = synthetic_paired_episodes(3, 12, seed=0, image_size=16)
    eps[1]["shadowhand_motor/joints_vel"] = np.array(eps[1]["shadowhand_motor/joints_vel"], dtype=np.float32)
    eps[1]["shadowhand_motor/joints_vel"][4, 2] = np.nan
    eps[1]["episode_index"] = 17
    with pytest.raises(ValueError, match=r"episode_index 17 .*NaN/Inf"):
        EpisodeBatches(eps, PretrainConfig(batch_size=2, seq_len=8, vision_steps=4))


# --------------------------------------------------------------------------
# Issue 20: nothing read, deleted or written outside a collection; nothing non-finite checkpointed;
# one line for every disk and permission fault.

ROOT = Path(__file__).resolve().parent.parent
SUBPROCESS_ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                      OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def _limit_file_size(limit: int):
    """A preexec_fn: ``ulimit -f`` in bytes (Python ignores SIGXFSZ, so a write past it fails with EFBIG)."""
    import resource

    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    return apply


def _without_root_override():
    """A preexec_fn under which a read-only directory refuses root too (CAP_DAC_OVERRIDE dropped)."""
    if os.geteuid() != 0:
        return None
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)

    def apply() -> None:
        if libc.prctl(24, 1, 0, 0, 0) != 0:  # PR_CAPBSET_DROP, CAP_DAC_OVERRIDE: gone after the exec
            os._exit(77)
    return apply


def _cli(args: list[str], preexec=None, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "cmtouch.cli", *args], cwd=ROOT, env=SUBPROCESS_ENV, text=True,
                       capture_output=True, preexec_fn=preexec, timeout=300, **kw)
    if r.returncode == 77:
        pytest.skip("cannot drop CAP_DAC_OVERRIDE here (root without CAP_SETPCAP)")
    return r


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _edit_manifest(d: Path, edit) -> None:
    data = json.loads((d / "manifest.json").read_text())
    edit(data)
    (d / "manifest.json").write_text(json.dumps(data))


@pytest.mark.parametrize("how", ["absolute", "dotdot"])
def test_a_shard_named_by_a_path_is_refused_and_nothing_outside_is_read(collection, tmp_path, how, capsys):
    from cmtouch.data import inspect as inspect_cli

    name = "props-c00-k0000001-0000003.tfrecord"
    victim = tmp_path / "victim"
    victim.mkdir()
    (collection / name).rename(victim / name)
    listed = str(victim / name) if how == "absolute" else f"../victim/{name}"

    def point_outside(data):
        entry = data["shards"].pop(name)
        entry["name"] = listed
        data["shards"][listed] = entry

    _edit_manifest(collection, point_outside)
    with pytest.raises(ds.DatasetError, match=rf"shard '{re.escape(listed)}' is a path, not a file name"):
        ds.resolve_dataset(collection)
    assert inspect_cli.main([str(collection)]) == 1
    line = _one_line(capsys.readouterr().err)
    assert "manifest.json" in line and listed in line


def test_growing_a_collection_whose_manifest_points_outside_deletes_nothing(tmp_path, capsys):
    from cmtouch.collect import cli as collect_cli

    out = tmp_path / "props"
    argv = ["--dataset", "props", "--per-class", "2", "--classes", "3", "--out", str(out), "--workers", "1",
            "--episode-steps", "6", "--no-render", "--test-per-class", "1", "--policy", "random", "--quiet"]
    assert collect_cli.main(argv) == 0
    name = "props-c03-k0000001-0000002.tfrecord"
    victim = tmp_path / "victim"
    victim.mkdir()
    (out / name).rename(victim / name)
    before = (victim / name).read_bytes()
    for listed in (f"../victim/{name}", str(victim / name)):
        def point_outside(data, listed=listed):
            entry = data["shards"].pop(next(n for n in data["shards"] if n.endswith(name)))
            entry["name"] = listed
            data["shards"][listed] = entry

        _edit_manifest(out, point_outside)
        grow = [a if a != "2" else "4" for a in argv]
        assert collect_cli.main(grow) == 1  # the runner used to unlink out / old.name: the victim
        assert f"shard '{listed}' is a path" in _one_line(capsys.readouterr().err)
        assert (victim / name).read_bytes() == before and os.listdir(victim) == [name]


def test_a_symlink_out_of_the_collection_is_neither_read_nor_replaced(tmp_path, capsys):
    from cmtouch.collect import cli as collect_cli

    out = tmp_path / "props"
    argv = ["--dataset", "props", "--per-class", "2", "--classes", "3", "--out", str(out), "--workers", "1",
            "--episode-steps", "6", "--no-render", "--test-per-class", "1", "--policy", "random", "--quiet"]
    assert collect_cli.main(argv) == 0
    name = "props-c03-k0000001-0000002.tfrecord"
    outside = tmp_path / "elsewhere" / name
    outside.parent.mkdir()
    (out / name).rename(outside)
    (out / name).symlink_to(outside)
    with pytest.raises(ds.DatasetError, match=rf"{re.escape(str(out / name))}: a symlink to {re.escape(str(outside))}"):
        ds.resolve_dataset(out)
    before = outside.read_bytes()
    assert collect_cli.main([a if a != "2" else "4" for a in argv]) == 1
    assert "outside the collection directory" in _one_line(capsys.readouterr().err)
    assert outside.read_bytes() == before and (out / name).is_symlink()
    # A lock file planted as a symlink is not followed either: nothing is created outside.
    (out / name).unlink()
    (out / name).symlink_to(out / "props-c03-k0000000-0000001-test.tfrecord")  # inside: not the fault here
    (out / ".collect.lock").unlink()
    (out / ".collect.lock").symlink_to(tmp_path / "elsewhere" / "planted")
    assert collect_cli.main(argv) == 1
    assert ".collect.lock" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "elsewhere" / "planted").exists()


def test_overlapping_shard_ranges_are_refused_naming_both(tmp_path):
    d = tmp_path / "props"
    m = make_collection(d, classes=(0,), per_class=4, shard_size=4)  # k0 (test), k1-4
    name = layout.shard_name("props", 0, 2, 4)  # repeats k2, k3 of props-c00-k0000001-0000004
    eps = [schema.random_episode(seed=k, length=4, object_id=0, episode_index=layout.index_of("props", 0, k))
           for k in (2, 3)]
    sha = tfr.write_episodes(d / name, eps)  # a valid shard, with a valid sha256
    m.shards[name] = ShardRecord(name=name, class_id=0, start=2, end=4, sha256=sha, bytes=(d / name).stat().st_size,
                                 poses={-1: 2})
    m.write(d)
    with pytest.raises(ds.DatasetError, match=r"shards props-c00-k0000001-0000004\.tfrecord and "
                                              r"props-c00-k0000002-0000004\.tfrecord overlap \(class 0, k 2–3"):
        ds.resolve_dataset(d)


def test_a_shard_with_records_past_its_range_is_refused(tmp_path):
    d = tmp_path / "props"
    m = make_collection(d, classes=(0,), per_class=4, shard_size=4)
    name = "props-c00-k0000001-0000004.tfrecord"
    eps = [schema.random_episode(seed=k, length=4, object_id=0, episode_index=layout.index_of("props", 0, k))
           for k in range(1, 6)]  # k1..k5: two past the range, the ids of the next shard's episodes
    m.shards[name].sha256 = tfr.write_episodes(d / name, eps)
    m.shards[name].bytes = (d / name).stat().st_size
    m.write(d)
    f = ds.resolve_dataset(d)
    with pytest.raises(ds.DatasetError, match=rf"{name}: record 3 lies past the manifest's range k 1–3"):
        ids(f, "all")


def test_complete_true_is_checked_against_the_requested_counts(tmp_path):
    d = tmp_path / "props"
    make_collection(d, per_class=4)
    _edit_manifest(d, lambda data: data["requested"].update({"1": 6}))
    with pytest.raises(ds.DatasetError, match=r"says complete: true, but class 1 has only its first 4 of 6 requested"):
        ds.resolve_dataset(d)

    def gap(data):  # k1-3 of class 0 gone: 1 + 0 of 4 contiguous, though 2 shards remain
        del data["shards"]["props-c00-k0000001-0000003.tfrecord"]

    make_collection(d, per_class=4)
    _edit_manifest(d, gap)
    with pytest.raises(ds.DatasetError, match=r"class 0 has only its first 1 of 4"):
        ds.resolve_dataset(d)


def test_collect_into_a_read_only_directory_is_one_line(tmp_path):
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        r = _cli(["collect", "--dataset", "props", "--per-class", "2", "--classes", "3", "--out", str(out),
                  "--workers", "1", "--episode-steps", "6", "--no-render", "--test-per-class", "1",
                  "--policy", "random", "--quiet"], preexec=_without_root_override())
    finally:
        out.chmod(0o755)
    assert r.returncode == 1
    line = _one_line(r.stderr)
    assert line.startswith(f"cmtouch collect: error: cannot write {out / '.collect.lock'}: Permission denied")
    assert "make it writable or choose another directory" in line
    assert os.listdir(out) == []


def test_collect_on_a_full_disk_is_one_line_and_keeps_the_data(tmp_path):
    from cmtouch.collect import cli as collect_cli

    out = tmp_path / "props"
    argv = ["--dataset", "props", "--per-class", "2", "--classes", "3", "--out", str(out), "--workers", "1",
            "--episode-steps", "6", "--no-render", "--test-per-class", "1", "--policy", "random", "--quiet"]
    assert collect_cli.main(argv) == 0
    before = snapshot(out)
    grow = ["collect"] + [a if a != "2" else "4" for a in argv]
    limit = (out / "manifest.json").stat().st_size + 2048  # the manifest fits, the grown shard does not
    r = _cli(grow, preexec=_limit_file_size(limit))
    assert r.returncode == 1, r.stderr
    line = _one_line(r.stderr)
    assert re.match(rf"cmtouch collect: error: cannot write {re.escape(str(out))}/props-c03-k\d+-\d+\.tfrecord: "
                    r"File too large \(the disk is full or a file-size limit is reached\); free space or raise the "
                    r"limit, then rerun the same command to resume$", line), line
    after = snapshot(out)
    assert {k: v for k, v in after.items() if k.endswith(".tfrecord")} == \
        {k: v for k, v in before.items() if k.endswith(".tfrecord")}  # every listed shard intact
    assert not [n for n in os.listdir(out) if ".tmp-" in n]
    assert ds.resolve_dataset(out, allow_incomplete=True).episodes == 2
    assert collect_cli.main(grow[1:]) == 0 and ds.resolve_dataset(out).episodes == 4  # and it resumes


@pytest.mark.parametrize("lr", ["inf", "nan", "-1e-3"])
def test_a_non_finite_learning_rate_is_refused_before_anything(tmp_path, lr, capsys):
    from cmtouch import train

    out = tmp_path / "run"
    assert train.main(["--objective", "cmc", "--synthetic", "4", "--steps", "1", "--ckpt-every", "0", f"--lr={lr}",
                       "--out", str(out), "--no-progress"]) == 2
    assert f"lr must be a finite positive number, got {float(lr)}" in _one_line(capsys.readouterr().err)
    assert not out.exists()


TINY_PRETRAIN = ["--objective", "cmc", "--synthetic", "4", "--batch", "2", "--seq-len", "8", "--vision-steps", "2",
                 "--no-progress"]


def test_an_overflowing_learning_rate_ends_in_one_line(tmp_path, capsys):
    from cmtouch import train

    out = tmp_path / "run"
    # Finite, but Adam's first step (10 × lr) does not fit the float32 weights.
    assert train.main([*TINY_PRETRAIN, "--steps", "1", "--ckpt-every", "0", "--lr", "1e39", "--out", str(out)]) == 1
    line = _one_line(capsys.readouterr().err)
    assert "training diverged (cmc, lr 1e+39): the optimizer step overflowed the weights' float32 at step 1" in line
    assert "no checkpoint was written, so a rerun starts from step 0" in line
    assert not out.exists()  # nothing but the lock was there: removed with it


def test_weights_that_are_not_finite_never_become_a_checkpoint(tmp_path):
    import torch

    from cmtouch import train
    from cmtouch.data.synthetic import synthetic_paired_episodes

    config = train.PretrainConfig(objective="cmc", out_dir=str(tmp_path), steps=1, batch_size=2, seq_len=8,
                                  vision_steps=2, prefetch=0)
    source = train.EpisodeBatches(synthetic_paired_episodes(4, 8, 0), config)
    run = train.Run(config, tmp_path, {}, torch.device("cpu"), train.DistInfo())
    state = run.restore(source, None)
    run.save(state, 0)  # finite: written
    with torch.no_grad():  # a finite loss whose gradient was not (sqrt at 0, say): NaN weights
        next(state.model.parameters()).view(-1)[0] = float("nan")
    state.history.append((1, 0.5, 0.1))
    with pytest.raises(train.DivergedError, match=r"the weights are not finite after step 1 \(loss 0\.5\).*"
                                                  r"the last good checkpoint .*ckpt-00000000\.pt stays"):
        run.save(state, 1)
    assert [s for s, _ in train.list_checkpoints(tmp_path)] == [0]


def test_divergence_names_the_step_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    from cmtouch import train

    out = tmp_path / "run"
    argv = [*TINY_PRETRAIN, "--steps", "12", "--ckpt-every", "1", "--lr", "1e30", "--out", str(out)]
    assert train.main(argv) == 1
    line = _one_line(capsys.readouterr().err)
    good = out / "ckpt-00000001.pt"
    assert (f"training diverged (cmc, lr 1e+30): loss is nan at step 2; nothing of it was checkpointed; the last "
            f"good checkpoint {good} stays the resume point") in line
    assert [p.name for _, p in train.list_checkpoints(out)] == [good.name]
    ckpt = train.load_checkpoint(good)
    assert all(torch_finite(t) for t in ckpt["model"].values()) and ckpt["history"][:, 1].isfinite().all()
    data = good.read_bytes()
    assert train.main(argv) == 1  # the rerun resumes there and ends the same way, the checkpoint untouched
    assert _one_line(capsys.readouterr().err) == line and good.read_bytes() == data
    assert not [n for n in os.listdir(out) if ".tmp-" in n]


def torch_finite(t) -> bool:
    return bool(t.isfinite().all()) if t.is_floating_point() else True


@pytest.mark.slow  # a pretraining subprocess under `ulimit -f` (~10 s: torch starts)
def test_pretraining_on_a_full_disk_is_one_line_and_keeps_the_last_checkpoint(tmp_path):
    from cmtouch import train

    out = tmp_path / "run"
    assert train.main([*TINY_PRETRAIN, "--steps", "2", "--ckpt-every", "1", "--out", str(out)]) == 0
    before = snapshot(out)
    limit = max(p.stat().st_size for p in out.iterdir()) // 2  # loss.csv fits, a checkpoint does not
    r = _cli(["pretrain", *TINY_PRETRAIN, "--steps", "4", "--ckpt-every", "1", "--out", str(out)],
             preexec=_limit_file_size(limit))
    assert r.returncode == 1, r.stderr
    line = _one_line(r.stderr)
    assert line == (f"cmtouch pretrain: error: cannot write {out / 'ckpt-00000003.pt'}: File too large (the disk is "
                    "full or a file-size limit is reached); free space or raise the limit, then rerun the same "
                    "command to resume")
    after = snapshot(out)
    assert set(after) == set(before)  # no partial checkpoint, no temporary left
    del after[".pretrain.lock"], before[".pretrain.lock"]  # its holder's pid note aside
    assert after == before  # the checkpoints and the loss curve as they were


def test_pretraining_whose_data_fails_when_decoded_leaves_no_directory(tmp_path):
    from cmtouch.train import PretrainConfig, pretrain

    d = tmp_path / "props"
    m = make_collection(d)
    name = "props-c00-k0000001-0000003.tfrecord"
    eps = [schema.random_episode(seed=k, length=4, object_id=0, episode_index=999) for k in range(2)]
    m.shards[name].sha256 = tfr.write_episodes(d / name, eps)  # sha256 right: only decoding finds it
    m.shards[name].bytes = (d / name).stat().st_size
    m.write(d)
    out = tmp_path / "run"
    with pytest.raises(ds.DatasetError, match="record 0 holds episode 999"):
        pretrain(PretrainConfig(objective="cmc", out_dir=str(out), data_dir=str(d), steps=1, seq_len=2,
                                batch_size=1), progress=False)
    assert not out.exists()  # was: an empty directory holding .pretrain.lock
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ds.DatasetError):
        pretrain(PretrainConfig(objective="cmc", out_dir=str(out), data_dir=str(d), steps=1, seq_len=2,
                                batch_size=1), progress=False)
    assert (out / "notes.txt").read_text() == "mine"  # a directory it did not create stays


@pytest.mark.parametrize("command", ["pipeline", "verify"])
def test_the_pipeline_and_verify_on_a_full_disk_end_in_one_line(tmp_path, command):
    # `ulimit -f 0`-like: every write of a byte fails (EFBIG), from the first stage's ".running" marker on.
    work = tmp_path / "w"
    if command == "pipeline":
        args = ["-m", "cmtouch.pipeline", "--preset", "smoke", "--runs-dir", str(work / "runs"),
                "--figures-dir", str(work / "figures"), "--artifacts-dir", str(work / "artifacts")]
    else:
        args = ["-m", "cmtouch.report.verify", "--preset", "smoke", "--work", str(work)]
    r = subprocess.run([sys.executable, *args], cwd=ROOT, env=SUBPROCESS_ENV, text=True, capture_output=True,
                       preexec_fn=_limit_file_size(1), timeout=600)
    assert r.returncode == 1, r.stderr
    # Stages that started side by side say so in a progress line ("[smoke 1/17] ...: failed; waiting for ...").
    line = _one_line("\n".join(ln for ln in r.stderr.splitlines() if not ln.startswith("[smoke ")))
    # The environment and the props collection start together (one core each): either may fail first.
    expected = []
    for stage in ("00_environment", "01_collection-props"):
        marker = work / "runs" / ".stages" / f"{stage}.running"
        what = (f"stage {stage}: cannot write {marker}: File too large (the disk is full or a file-size limit is "
                "reached); free space or raise the limit, then rerun to resume")
        expected.append(f"error: {what}" if command == "pipeline" else
                        f"verify: the rerun failed: {what}; its notebooks are in {work / 'runs'}; rerun with --work "
                        f"{work} to resume")
    assert line in expected, line
    assert not list((work / "runs" / ".stages").glob("*.json"))  # no stage is recorded as done


def test_the_committed_notebook_record_names_no_path_of_the_writing_machine(tmp_path):
    import nbformat

    from cmtouch.report import notebook_record as rec

    other = "/srv/bob/cmtouch-clone"  # the checkout that ran the stage, not this one
    params = {"preset": "small", "steps": 3, "artifacts_dir": f"{other}/artifacts/small",
              "out_dir": str(ROOT / "figures" / "small")}
    nb = nbformat.v4.new_notebook(metadata={"papermill": {"parameters": params, "input_path": "x", "output_path": "y"}})
    injected = "".join(f"{k} = {json.dumps(v)}\n" for k, v in params.items())
    nb.cells = [nbformat.v4.new_code_cell(injected, metadata={"tags": ["injected-parameters"]}),
                nbformat.v4.new_code_cell("print(files.describe())", outputs=[nbformat.v4.new_output(
                    "stream", name="stdout", text=f"{other}/artifacts/small/data/props: manifest; wrote "
                                                  f"{ROOT}/figures/small/x.png and {other}/runs/small/a.ipynb\n")])]
    runs = tmp_path / "runs"
    runs.mkdir()
    nbformat.write(nb, runs / "01_collection-props.ipynb")
    rec.export_record("small", runs, tmp_path / "record")
    text = (tmp_path / "record" / "01_collection-props.ipynb").read_text()
    assert other not in text and str(ROOT) not in text
    out = json.loads(text)
    assert out["metadata"]["papermill"]["parameters"] == {**params, "artifacts_dir": "artifacts/small",
                                                          "out_dir": "figures/small"}
    assert 'artifacts_dir = "artifacts/small"' in "".join(out["cells"][0]["source"])
    assert "".join(out["cells"][1]["outputs"][0]["text"]) == (
        "artifacts/small/data/props: manifest; wrote figures/small/x.png and runs/small/a.ipynb\n")


def test_an_os_error_no_subcommand_names_is_one_line_from_the_dispatcher(monkeypatch, tmp_path, capsys):
    import errno
    import types

    from cmtouch import cli

    def main(argv):
        with open(tmp_path / "full", "wb") as f:  # as a subcommand writing without cmtouch.files would
            raise OSError(errno.ENOSPC, "No space left on device", f.name)

    monkeypatch.setitem(sys.modules, "fake_subcommand", types.SimpleNamespace(main=main))
    monkeypatch.setitem(cli.SUBCOMMANDS, "fake", ("fake_subcommand", "a subcommand that hits a full disk"))
    assert cli.main(["fake"]) == 1
    assert _one_line(capsys.readouterr().err) == (
        f"cmtouch fake: error: cannot write {tmp_path / 'full'}: No space left on device (the disk is full or a "
        "file-size limit is reached); free space or raise the limit, then rerun to resume")


def test_fewshot_on_a_full_disk_names_the_file_and_what_to_do(monkeypatch, capsys):
    import errno

    from cmtouch.evaluate import cli as fewshot_cli

    def full(*_args, **_kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", "/out/within.csv")

    monkeypatch.setattr(fewshot_cli, "run_experiment", full)
    assert fewshot_cli.main(["--experiment", "within", "--objective", "raw", "--out", "/out", "--data", "/data"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "/out/within.csv" in err and "disk is full" in err and "rerun" in err
