"""Tests of cmtouch.data.tfrecord: framing, checksums, atomic writes, robust reading."""

from __future__ import annotations

import gzip
import hashlib
import os
import struct
import tracemalloc

import numpy as np
import pytest

from cmtouch.data import schema
from cmtouch.data import tfrecord as tfr
from cmtouch.data.schema import CorruptRecordError, SchemaError
from cmtouch.data.tfrecord import ChecksumError, TruncatedRecordError


def _episodes(n, length=3, start=0):
    return [
        schema.random_episode(start + i, length, object_id=(start + i) % 7, episode_index=start + i)
        for i in range(n)
    ]


def _write(tmp_path, name="a.tfrecord", n=3, length=3):
    path = tmp_path / name
    eps = _episodes(n, length)
    tfr.write_episodes(path, eps)
    return str(path), eps


def _offsets(path):
    """Start byte of every record (parsed without our reader)."""
    data = open(path, "rb").read()
    out, pos = [], 0
    while pos < len(data):
        out.append(pos)
        (length,) = struct.unpack_from("<Q", data, pos)
        pos += 12 + length + 4
    return out


def _mutate(path, offset, fn=lambda b: b ^ 0xFF):
    data = bytearray(open(path, "rb").read())
    data[offset] = fn(data[offset])
    open(path, "wb").write(bytes(data))


def test_crc32c_known_value_and_fallback_agree():
    assert tfr.crc32c(b"123456789") == 0xE3069283  # The standard CRC-32C check value.
    assert tfr.crc32c_python(b"123456789") == 0xE3069283
    rng = np.random.default_rng(0)
    for n in (0, 1, 7, 100, 1000):
        data = rng.bytes(n)
        assert tfr.crc32c(data) == tfr.crc32c_python(data)
    assert tfr.CRC32C_BACKEND in ("crc32c", "python")


def test_round_trip_and_sha256(tmp_path):
    path = tmp_path / "a.tfrecord"
    eps = _episodes(4)
    sha = tfr.write_episodes(path, eps)
    assert sha == hashlib.sha256(path.read_bytes()).hexdigest()
    assert sorted(os.listdir(tmp_path)) == ["a.tfrecord"]  # No temp file left behind.
    out = tfr.read_episodes(path)
    assert len(out) == 4
    for a, b in zip(eps, out):
        for k in a:
            assert np.array_equal(np.asarray(a[k]), np.asarray(b[k]))
    # Same input → same bytes.
    assert tfr.write_episodes(tmp_path / "b.tfrecord", eps) == sha


def test_iter_episodes_over_several_files_and_directories(tmp_path):
    tfr.write_episodes(tmp_path / "s0.tfrecord", _episodes(2, start=0))
    tfr.write_episodes(tmp_path / "s1.tfrecord", _episodes(3, start=2))
    (tmp_path / "notes.txt").write_text("not a shard")
    stats = tfr.ReadStats()
    got = [e["episode_index"] for e in tfr.iter_episodes(tmp_path, stats=stats)]
    assert got == [0, 1, 2, 3, 4]
    assert stats.records == 5 and stats.skipped == 0
    assert [f.records for f in stats.files.values()] == [2, 3]
    located = list(tfr.iter_episodes([tmp_path / "s1.tfrecord"], with_location=True))
    assert [(os.path.basename(p), i) for p, i, _ in located] == [("s1.tfrecord", i) for i in range(3)]
    no_cam = tfr.read_episodes(tmp_path / "s0.tfrecord", keys=[schema.JOINTS_POS])
    assert set(no_cam[0]) == {schema.JOINTS_POS, "object_id", "orientation_id", "episode_index"}
    picked = tfr.read_episodes(tmp_path, select=lambda p, i: i == 1)
    assert [e["episode_index"] for e in picked] == [1, 3]


def test_missing_paths(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope"):
        list(tfr.iter_records(tmp_path / "nope.tfrecord"))
    with pytest.raises(FileNotFoundError, match="no \\*.tfrecord\\* file"):
        tfr.expand_paths(tmp_path)


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "a.tfrecord"
    sha = tfr.write_episodes(path, _episodes(2))

    def failing():
        yield _episodes(1)[0]
        raise RuntimeError("collector crashed")

    with pytest.raises(RuntimeError):
        tfr.write_episodes(path, failing())
    assert hashlib.sha256(path.read_bytes()).hexdigest() == sha  # Old file untouched.
    assert os.listdir(tmp_path) == ["a.tfrecord"]
    bad = _episodes(2)
    del bad[1][schema.ACTIONS]
    with pytest.raises(SchemaError, match=r"b.tfrecord: record 1: episode lacks required key"):
        tfr.write_episodes(tmp_path / "b.tfrecord", bad)
    assert os.listdir(tmp_path) == ["a.tfrecord"]


def test_reads_file_written_by_the_tfrecord_package(tmp_path):
    """A release-format file written independently (tfrecord's writer and protobuf encoding)."""
    tfrecord = pytest.importorskip("tfrecord")
    path = str(tmp_path / "cmtouch_touch_objects_ycb_obj3_im64_train60.tfrecords")
    eps = [schema.random_episode(i, 4, object_id=3, orientation_id=i) for i in range(3)]
    writer = tfrecord.TFRecordWriter(path)
    for ep in eps:
        datum = {
            "sequence_length": (4, "int"),
            "camera": (ep["camera"].tobytes(), "byte"),
            "camera/height": (64, "int"),
            "camera/width": (64, "int"),
            "camera/channel": (3, "int"),
            "object_id": (np.eye(10, dtype="<f4")[3].tobytes(), "byte"),  # One-hot row.
            "object_id/dim": (10, "int"),
            "orientation_id": (np.array([ep["orientation_id"]], "<f4").tobytes(), "byte"),
            "orientation_id/dim": (1, "int"),
        }
        for key in schema.REQUIRED_ARRAYS:
            datum[key] = (ep[key].astype("<f4").tobytes(), "byte")
            datum[f"{key}/dim"] = (ep[key].shape[1], "int")
        writer.write(datum)
    writer.close()
    out = tfr.read_episodes(path)
    assert [(e["object_id"], e["orientation_id"]) for e in out] == [(3, 0), (3, 1), (3, 2)]
    for a, b in zip(eps, out):
        for key in (schema.CAMERA, *schema.REQUIRED_ARRAYS):
            assert np.array_equal(a[key], b[key])


def test_our_file_reads_with_the_tfrecord_package(tmp_path):
    reader = pytest.importorskip("tfrecord.reader")
    path, eps = _write(tmp_path, n=2)
    rows = list(reader.tfrecord_loader(path, None, description={"sequence_length": "int", "object_id": "byte"}))
    assert [int(r["sequence_length"][0]) for r in rows] == [3, 3]
    assert [np.frombuffer(bytes(r["object_id"]), "<f4")[0] for r in rows] == [e["object_id"] for e in eps]


def test_gzip_files_are_read(tmp_path):
    path, eps = _write(tmp_path, n=2)
    gz = tmp_path / "a.tfrecord.gz"
    gz.write_bytes(gzip.compress(open(path, "rb").read()))
    assert [e["episode_index"] for e in tfr.read_episodes(gz)] == [0, 1]
    gz.write_bytes(gzip.compress(open(path, "rb").read())[:-30])
    with pytest.raises(CorruptRecordError, match="a.tfrecord.gz: record 1"):
        tfr.read_episodes(gz)


# Each corruption of record 1 (of 3): which byte (relative to the record's start), the error.
_CORRUPTIONS = {
    "length": (2, ChecksumError, "length checksum mismatch"),
    "length_crc": (9, ChecksumError, "length checksum mismatch"),
    "data": (12 + 40, ChecksumError, "data checksum mismatch"),
    "data_crc": (-1, ChecksumError, "data checksum mismatch"),
}


@pytest.mark.parametrize("where", sorted(_CORRUPTIONS))
def test_flipped_byte_names_file_and_record(tmp_path, where):
    path, _ = _write(tmp_path)
    rel, cls, match = _CORRUPTIONS[where]
    offsets = _offsets(path)
    _mutate(path, offsets[1] + rel if rel >= 0 else offsets[2] + rel)
    with pytest.raises(cls, match=match) as e:
        tfr.read_episodes(path)
    assert e.value.path == path and e.value.index == 1
    assert str(e.value).startswith(f"{path}: record 1: ")


@pytest.mark.parametrize("cut", [5, 12, 100, -1])
def test_truncation_is_reported(tmp_path, cut):
    path, _ = _write(tmp_path)
    offsets = _offsets(path)
    data = open(path, "rb").read()
    end = offsets[2] + cut if cut >= 0 else len(data) + cut
    open(path, "wb").write(data[:end])
    with pytest.raises(TruncatedRecordError, match="truncated|ends inside") as e:
        tfr.read_episodes(path)
    assert (e.value.path, e.value.index) == (path, 2)
    stats = tfr.ReadStats()
    got = tfr.read_episodes(path, skip_corrupt=True, stats=stats)
    assert len(got) == 2 and stats.skipped == 1 and stats.file(path).stopped_at == 2


def test_skip_corrupt_steps_over_bad_data_but_stops_at_bad_length(tmp_path):
    path, _ = _write(tmp_path, n=4)
    offsets = _offsets(path)
    _mutate(path, offsets[1] + 30)  # Data of record 1.
    stats = tfr.ReadStats()
    got = tfr.read_episodes(path, skip_corrupt=True, stats=stats)
    assert [e["episode_index"] for e in got] == [0, 2, 3]
    assert stats.skipped == 1 and stats.records == 3 and f"{path}: record 1: data checksum" in stats.errors[0]
    _mutate(path, offsets[2] + 1)  # Length of record 2: no boundary to resume from.
    stats = tfr.ReadStats()
    got = tfr.read_episodes(path, skip_corrupt=True, stats=stats)
    assert [e["episode_index"] for e in got] == [0]
    assert stats.skipped == 2 and stats.file(path).stopped_at == 2
    assert "rest of the file unreadable" in stats.errors[-1]


def _reframe(path, index, mutate_features):
    """Rewrites record ``index`` with edited features and valid checksums."""
    records = [bytes(r) for _, _, r in tfr.iter_records(path)]
    feats = schema.episode_to_features(schema.decode_episode(records[index]))
    mutate_features(feats)
    records[index] = schema.encode_example(feats)
    tfr.write_records(path, records)


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda f: f.pop(schema.SPATIAL_TOUCH), "missing key 'shadowhand_motor/spatial_touch'"),
        (
            lambda f: f.update({f"{schema.JOINTS_VEL}/dim": [12], schema.JOINTS_VEL: b"\0" * 3 * 12 * 4}),
            "dim 12, expected 24",
        ),
        (lambda f: f.update({schema.ACTIONS: b"\0" * 7}), "holds 7 bytes"),
    ],
)
def test_schema_errors_name_file_and_record(tmp_path, mutate, match):
    path, _ = _write(tmp_path)
    _reframe(path, 1, mutate)
    assert len(list(tfr.iter_records(path))) == 3  # Framing is fine...
    with pytest.raises(SchemaError, match=match) as e:
        tfr.read_episodes(path)  # ...the content is not.
    assert (e.value.path, e.value.index) == (path, 1)
    stats = tfr.ReadStats()
    assert [x["episode_index"] for x in tfr.read_episodes(path, skip_corrupt=True, stats=stats)] == [0, 2]
    assert stats.skipped == 1


def _huge_header(length):
    head = struct.pack("<Q", length)
    return head + struct.pack("<I", tfr.masked_crc32c(head))


def test_huge_declared_length_is_rejected_without_allocating(tmp_path):
    path = tmp_path / "huge.tfrecord"
    path.write_bytes(_huge_header(1 << 40) + b"\0" * 64)  # Valid length checksum, absurd length.
    tracemalloc.start()
    try:
        with pytest.raises(CorruptRecordError, match="above the limit") as e:
            tfr.read_episodes(path)
        with pytest.raises(TruncatedRecordError, match="only 64 remain"):
            tfr.read_episodes(path, max_record_bytes=1 << 62)
        gz = tmp_path / "huge.tfrecord.gz"
        gz.write_bytes(gzip.compress(_huge_header(1 << 29) + b"\0" * 64))
        with pytest.raises(TruncatedRecordError):
            tfr.read_episodes(gz)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert e.value.index == 0
    assert peak < 16 << 20


def test_fuzz_reader_raises_only_corrupt_record_error(tmp_path):
    rng = np.random.default_rng(2024)
    valid_path, _ = _write(tmp_path, "valid.tfrecord", n=2, length=1)
    valid = open(valid_path, "rb").read()
    records = [bytes(r) for _, _, r in tfr.iter_records(valid_path)]
    path = tmp_path / "fuzz.tfrecord"
    counts = {"ok": 0, "error": 0}
    tracemalloc.start()
    try:
        for case in range(300):
            kind = case % 3
            if kind == 0:  # Random bytes, sometimes behind a valid-looking header.
                data = rng.bytes(int(rng.integers(0, 80)))
                if case % 2:
                    data = _huge_header(int(rng.integers(0, 1 << 63))) + data
            elif kind == 1:  # Mutated framing and content.
                data = bytearray(valid)
                for _ in range(int(rng.integers(1, 4))):
                    pos = int(rng.integers(len(data)))
                    if rng.random() < 0.2:
                        data = data[:pos]
                    else:
                        data[pos] = int(rng.integers(256))
                data = bytes(data)
            else:  # Mutated payloads with valid checksums: reaches the protobuf decoder.
                payload = bytearray(records[case % 2])
                for _ in range(int(rng.integers(1, 6))):
                    # The features before and after the (large) camera blob.
                    pos = int(rng.integers(600)) if rng.random() < 0.5 else len(payload) - int(rng.integers(1, 1500))
                    payload[pos] = int(rng.integers(256))
                data = tfr.frame_record(bytes(payload))
            path.write_bytes(data)
            try:
                for _ in tfr.iter_episodes(path):
                    pass
                counts["ok"] += 1
            except CorruptRecordError as e:
                assert e.path == str(path) and e.index is not None
                counts["error"] += 1
            # Skipping never raises.
            list(tfr.iter_episodes(path, skip_corrupt=True))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert counts["error"] > 150 and counts["ok"] > 0
    assert peak < 64 << 20


def test_pure_python_crc_backend_reads_and_checks(tmp_path, monkeypatch):
    from cmtouch.data import tfrecord_format

    monkeypatch.setattr(tfrecord_format, "crc32c", tfr.crc32c_python)  # what masked_crc32c calls
    path, _ = _write(tmp_path, n=2, length=1)
    assert [e["episode_index"] for e in tfr.read_episodes(path)] == [0, 1]
    _mutate(path, _offsets(path)[1] + 20)
    with pytest.raises(ChecksumError, match="record 1: data checksum"):
        tfr.read_episodes(path)
