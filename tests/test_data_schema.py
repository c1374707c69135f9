"""Tests of cmtouch.data.schema: the official Example encoding and decoding."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from cmtouch.data import protobuf, schema
from cmtouch.data.schema import CorruptRecordError, SchemaError

example_pb2 = pytest.importorskip("tfrecord.example_pb2")


def _episode(seed=0, length=5, **kw):
    return schema.random_episode(seed, length, **kw)


def _assert_same(a, b):
    assert set(a) == set(b)
    for k in a:
        assert np.array_equal(np.asarray(a[k]), np.asarray(b[k])), k


def test_round_trip_all_keys():
    ep = _episode(1, 7, object_id=9, orientation_id=59, extras=True, episode_index=123)
    out = schema.decode_episode(schema.encode_episode(ep))
    _assert_same(ep, out)
    assert out[schema.CAMERA].dtype == np.uint8 and out[schema.CAMERA].shape == (7, 64, 64, 3)
    assert out[schema.JOINTS_POS].dtype == np.float32
    assert out[schema.CONTACTS].dtype == np.uint8
    assert isinstance(out[schema.OBJECT_ID], int)


def test_props_episode_has_no_orientation_and_decodes_minus_one():
    ep = _episode(2, 3, object_id=47)
    data = schema.encode_episode(ep)
    assert schema.ORIENTATION_ID not in schema.decode_example(data)
    out = schema.decode_episode(data)
    assert out[schema.ORIENTATION_ID] == -1 and out[schema.OBJECT_ID] == 47
    # An explicit -1 means "no pose" too and is not written.
    ep[schema.ORIENTATION_ID] = -1
    assert schema.encode_episode(ep) == data


def test_encoding_is_deterministic_and_float64_is_cast():
    ep = _episode(3)
    ep64 = dict(ep, **{schema.ACTIONS: ep[schema.ACTIONS].astype(np.float64)})
    assert schema.encode_episode(ep) == schema.encode_episode(dict(ep)) == schema.encode_episode(ep64)


def test_our_bytes_parse_with_protobuf_in_the_official_layout():
    ep = _episode(4, 6, object_id=3, orientation_id=17)
    msg = example_pb2.Example()
    msg.ParseFromString(schema.encode_episode(ep))
    f = msg.features.feature
    assert f["sequence_length"].int64_list.value == [6]
    assert [f[f"camera/{n}"].int64_list.value[0] for n in ("height", "width", "channel")] == [64, 64, 3]
    cam = np.frombuffer(f["camera"].bytes_list.value[0], np.uint8).reshape(6, 64, 64, 3)
    assert np.array_equal(cam, ep["camera"])
    for key in schema.REQUIRED_ARRAYS:
        dim = f[f"{key}/dim"].int64_list.value[0]
        arr = np.frombuffer(f[key].bytes_list.value[0], "<f4").reshape(-1, dim)
        assert np.array_equal(arr, ep[key]), key
    # The release's Colab: float32 reshaped to [-1, dim]; we write the scalar form.
    assert f["object_id/dim"].int64_list.value == [1]
    assert np.frombuffer(f["object_id"].bytes_list.value[0], "<f4").tolist() == [3.0]
    assert np.frombuffer(f["orientation_id"].bytes_list.value[0], "<f4").tolist() == [17.0]


def _release_example(ep, *, one_hot_classes=None, per_step_label=False):
    """Builds a release-style Example with protobuf's own encoder (independent of ours)."""
    t = len(ep["actions"])
    msg = example_pb2.Example()
    f = msg.features.feature
    f["sequence_length"].int64_list.value.append(t)
    f["camera"].bytes_list.value.append(ep["camera"].tobytes())
    for n, v in zip(("height", "width", "channel"), ep["camera"].shape[1:]):
        f[f"camera/{n}"].int64_list.value.append(v)
    for key in schema.REQUIRED_ARRAYS:
        f[key].bytes_list.value.append(ep[key].astype("<f4").tobytes())
        f[f"{key}/dim"].int64_list.value.append(ep[key].shape[1])
    rows = t if per_step_label else 1
    if one_hot_classes:
        label = np.zeros((rows, one_hot_classes), "<f4")
        label[:, ep["object_id"]] = 1
    else:
        label = np.full((rows, 1), ep["object_id"], "<f4")
    f["object_id"].bytes_list.value.append(label.tobytes())
    f["object_id/dim"].int64_list.value.append(label.shape[1])
    f["unrelated/extra"].float_list.value.extend([1.5, 2.5])  # Unknown keys are ignored.
    return msg.SerializeToString()


@pytest.mark.parametrize("one_hot", [None, 48])
@pytest.mark.parametrize("per_step", [False, True])
def test_decodes_release_examples_built_by_protobuf(one_hot, per_step):
    ep = _episode(5, 4, object_id=30)
    out = schema.decode_episode(_release_example(ep, one_hot_classes=one_hot, per_step_label=per_step))
    _assert_same(dict(ep, orientation_id=-1), out)


def test_decode_example_generic_values():
    data = schema.encode_example({"i": [-5, 0, 2**62], "f": np.array([1.5, -2.0], np.float32), "b": [b"x", b"yz"]})
    msg = example_pb2.Example()
    msg.ParseFromString(data)
    assert list(msg.features.feature["i"].int64_list.value) == [-5, 0, 2**62]
    feats = schema.decode_example(data)
    assert feats["i"].kind == "int64" and feats["i"].values() == [-5, 0, 2**62]
    assert feats["f"].values().tolist() == [1.5, -2.0]
    assert [bytes(v) for v in feats["b"].values()] == [b"x", b"yz"]


def _varint(n):
    return protobuf._encode_varint(n)


def _len_field(field, payload):
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def test_decodes_unpacked_repeated_scalars_and_unknown_fields():
    # Hand-built wire bytes: unpacked int64 (wire type 0) and float (wire type 5) values,
    # plus an unknown varint field in the Example, as other writers may emit.
    int_list = _varint(1 << 3 | 0) + _varint(7) + _varint(1 << 3 | 0) + _varint(8)
    float_list = (_varint(1 << 3 | 5) + struct.pack("<f", 0.25)) * 2
    feats = _len_field(1, _len_field(1, b"a") + _len_field(2, _len_field(3, int_list)))
    feats += _len_field(1, _len_field(1, b"b") + _len_field(2, _len_field(2, float_list)))
    data = _varint(9 << 3 | 0) + _varint(1) + _len_field(1, feats)
    out = schema.decode_example(data)
    assert out["a"].values() == [7, 8]
    assert out["b"].values().tolist() == [0.25, 0.25]
    assert out["a"].values(limit=0) == [7]


def _features(ep):
    return schema.episode_to_features(ep)


def test_missing_key_is_named():
    for key in ["sequence_length", "camera", "object_id", schema.JOINTS_VEL, f"{schema.ACTIONS}/dim", "camera/width"]:
        feats = _features(_episode(6))
        del feats[key]
        with pytest.raises(SchemaError, match="missing key") as e:
            schema.decode_episode(schema.encode_example(feats))
        assert repr(key) in str(e.value)


def test_wrong_dim_is_rejected_unless_any_dims():
    ep = _episode(7, 3)
    ep[schema.JOINTS_POS] = np.zeros((3, 23), np.float32)
    data = schema.encode_episode(ep, check_dims=False)
    with pytest.raises(SchemaError, match="dim 23, expected 24"):
        schema.decode_episode(data)
    assert schema.decode_episode(data, check_dims=False)[schema.JOINTS_POS].shape == (3, 23)


def test_byte_count_mismatch_is_rejected():
    feats = _features(_episode(8, 3))
    feats[schema.SPATIAL_TOUCH] = feats[schema.SPATIAL_TOUCH][:-2]
    with pytest.raises(SchemaError, match=r"holds 178 bytes; sequence_length 3 × dim 15 × 4 \(float32\) = 180"):
        schema.decode_episode(schema.encode_example(feats))
    feats = _features(_episode(8, 3))
    feats["camera"] = feats["camera"] + b"\0"
    with pytest.raises(SchemaError, match="'camera' holds"):
        schema.decode_episode(schema.encode_example(feats))
    # Not decoding the camera also skips its validation.
    out = schema.decode_episode(schema.encode_example(feats), keys=[schema.JOINTS_POS])
    assert set(out) == {schema.JOINTS_POS, schema.OBJECT_ID, schema.ORIENTATION_ID}


@pytest.mark.parametrize(
    "key,value,match",
    [
        ("sequence_length", [0], "not a positive length"),
        ("sequence_length", [3, 4], "more than one int64"),
        ("sequence_length", b"3", "a bytes feature"),
        ("camera/height", [-64], "not a positive dimension"),
        ("object_id", np.array([1.5], "<f4").tobytes(), "not a non-negative integer"),
        ("object_id", np.array([-1.0], "<f4").tobytes(), "not a non-negative integer"),
        ("object_id", np.array([np.nan], "<f4").tobytes(), "non-finite"),
        ("object_id", b"\0\0\0", "not a multiple"),
        ("object_id", [b"a", b"b"], "more than one bytes"),
    ],
)
def test_bad_scalars(key, value, match):
    feats = _features(_episode(9, 3))
    feats[key] = value
    with pytest.raises(SchemaError, match=match):
        schema.decode_episode(schema.encode_example(feats))


def test_bad_one_hot_and_inconsistent_rows():
    feats = _features(_episode(10, 3))
    feats["object_id/dim"] = [4]
    feats["object_id"] = np.array([0, 1, 1, 0], "<f4").tobytes()
    with pytest.raises(SchemaError, match="not a one-hot row"):
        schema.decode_episode(schema.encode_example(feats))
    feats["object_id"] = np.array([[0, 1, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0]], "<f4").tobytes()
    with pytest.raises(SchemaError, match="changes within the episode"):
        schema.decode_episode(schema.encode_example(feats))
    feats["object_id"] = np.array([[0, 1, 0, 0]] * 2, "<f4").tobytes()
    with pytest.raises(SchemaError, match="expected 1 or sequence_length 3"):
        schema.decode_episode(schema.encode_example(feats))


@pytest.mark.parametrize(
    "change,match",
    [
        (lambda e: e.update(speed=np.zeros(3)), "unknown episode key"),
        (lambda e: e.pop(schema.ACTIONS), "lacks required key"),
        (lambda e: e.update(camera=e["camera"].astype(np.float32)), "must be uint8"),
        (lambda e: e.update(camera=e["camera"][:, :32]), "expected \\[64, 64, 3\\]"),
        (lambda e: e.update({schema.ACTIONS: np.zeros((4, 20), np.float32)}), "must be \\[T=5, dim\\]"),
        (lambda e: e.update({schema.ACTIONS: np.zeros((5, 19), np.float32)}), "has dim 19, expected 20"),
        (lambda e: e.update(object_id=-1), "must be >= 0"),
        (lambda e: e.update(object_id=2.5), "must be one integer"),
        (lambda e: e.update(orientation_id=[1, 2]), "must be one integer"),
        (lambda e: e.update(contacts=np.zeros((5, 5), np.float32)), "must be uint8"),
    ],
)
def test_encode_rejects_contract_violations(change, match):
    ep = _episode(11, 5)
    change(ep)
    with pytest.raises(SchemaError, match=match):
        schema.encode_episode(ep)


def test_keys_selection():
    ep = _episode(12, 4, extras=True, orientation_id=3)
    data = schema.encode_episode(ep)
    out = schema.decode_episode(data, keys=[k for k in schema.SELECTABLE_KEYS if k != schema.CAMERA])
    assert schema.CAMERA not in out and out[schema.ORIENTATION_ID] == 3
    assert np.array_equal(out[schema.SPATIAL_TOUCH_GRID], ep[schema.SPATIAL_TOUCH_GRID])
    with pytest.raises(ValueError, match="unknown episode key"):
        schema.decode_episode(data, keys=["nope"])
    # Asking for an optional array the record lacks is a schema error.
    with pytest.raises(SchemaError, match="missing key 'contacts'"):
        schema.decode_episode(schema.encode_episode(_episode(12, 4)), keys=[schema.CONTACTS])


def test_bytearray_input_gives_writable_camera_without_copy():
    buf = bytearray(schema.encode_episode(_episode(13, 2)))
    out = schema.decode_episode(buf)
    assert out[schema.CAMERA].flags.writeable
    assert out[schema.JOINTS_POS].flags.aligned and out[schema.JOINTS_POS].flags.owndata


def test_touch_input():
    ep = _episode(14, 3)
    x = schema.touch_input(ep)
    assert x.shape == (3, schema.touch_input_dim()) == (3, 63)
    assert np.array_equal(x[:, 24:48], ep[schema.JOINTS_VEL])
    with pytest.raises(SchemaError, match="has no key"):
        schema.touch_input({schema.JOINTS_POS: x})


def test_error_location_and_pickling():
    import pickle

    err = SchemaError("missing key 'x'").located("/d/f.tfrecord", 4)
    assert type(err) is SchemaError and str(err) == "/d/f.tfrecord: record 4: missing key 'x'"
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is SchemaError and (back.path, back.index, str(back)) == (err.path, 4, str(err))


def test_fuzz_decoder_raises_only_corrupt_record_error():
    rng = np.random.default_rng(1234)
    valid = schema.encode_episode(_episode(15, 2, extras=True, orientation_id=5, episode_index=1))
    small = schema.encode_example({"a": [1], "b": b"xy", "c": np.ones(2, np.float32)})
    outcomes = {"ok": 0, "error": 0}
    for case in range(400):
        kind = case % 4
        if kind == 0:
            data = rng.bytes(int(rng.integers(0, 64)))
        else:
            data = bytearray(valid if kind < 3 else small)
            for _ in range(int(rng.integers(1, 6))):
                op = int(rng.integers(4))
                pos = int(rng.integers(len(data))) if data else 0
                if op == 0 and data:
                    data[pos] ^= 1 << int(rng.integers(8))
                elif op == 1:
                    data = data[:pos]
                elif op == 2:
                    data[pos:pos] = rng.bytes(int(rng.integers(1, 12)))
                elif data:
                    data[pos] = int(rng.integers(256))
            data = bytes(data)
        try:
            schema.decode_episode(data)
            feats = schema.decode_example(data)
            for f in feats.values():
                f.values()
            outcomes["ok"] += 1
        except CorruptRecordError:
            outcomes["error"] += 1
    assert outcomes["error"] > 100  # The mutations do break records...
    assert outcomes["ok"] > 0  # ...and flips inside the camera blob stay valid episodes.
