"""The official CMTouch record schema, and Example encoding/decoding.

The authors released their data as TFRecords of ``tf.train.Example``, one
episode per record (SPEC §2, "The official release"). Every array is stored
as raw little-endian bytes in a one-element ``bytes_list`` beside an int64
``<key>/dim`` (the camera has ``camera/height``, ``camera/width`` and
``camera/channel``), and ``sequence_length`` holds T. This module keeps those
keys, dtypes and dims in one place and converts an in-memory episode (the
data contract: a dict of numpy arrays with the official key names) to and
from serialized ``tf.train.Example`` bytes.

The protobuf wire format lives in :mod:`cmtouch.data.protobuf` (by hand: no
TensorFlow, no protobuf runtime; any byte string decodes or raises a
:class:`CorruptRecordError`); random test episodes in
:func:`cmtouch.data.synthetic.random_episode`.

Labels. ``object_id`` and ``orientation_id`` are float32 bytes with a
``/dim``. The release README calls them "a scalar" while its Colab reshapes
them to ``[-1, dim]``, so on read both forms are accepted: ``dim == 1`` is a
scalar class id, ``dim > 1`` is a one-hot row (its argmax is the id); one row,
or one row per step that all agree. We always write the scalar form
(``dim == 1``, one value). ``orientation_id`` exists only for YCB: it is
written only when it is ``>= 0`` and decodes to ``-1`` when absent.

The key names here are the one definition the whole package uses (the
simulator's observations included): this module imports nothing from cmtouch.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from cmtouch.data.protobuf import (  # noqa: F401  (re-exported: the schema's public codec names)
    MAX_FEATURES,
    CorruptRecordError,
    Feature,
    decode_example,
    encode_example,
    encode_feature,
)

# --------------------------------------------------------------------------
# Errors.


class SchemaError(CorruptRecordError):
    """A well-formed Example that violates the CMTouch schema.

    Missing key, wrong dim, a byte count that does not match its dtype and
    shape, an episode dict with unknown keys or wrong shapes on write.
    """


# --------------------------------------------------------------------------
# The schema.

SEQUENCE_LENGTH = "sequence_length"
CAMERA = "camera"
JOINTS_POS = "shadowhand_motor/joints_pos"
JOINTS_VEL = "shadowhand_motor/joints_vel"
SPATIAL_TOUCH = "shadowhand_motor/spatial_touch"
ACTIONS = "actions"
OBJECT_ID = "object_id"
ORIENTATION_ID = "orientation_id"
# Our optional extras (not in the release; allowed by the data contract).
SPATIAL_TOUCH_GRID = "spatial_touch_grid"
CONTACTS = "contacts"
EPISODE_INDEX = "episode_index"

NUM_FINGERS = 5
TAXEL_GRID = (4, 4)
TOUCH_CHANNELS = 3

# Camera shape of the release files (``im64``) and of our collection.
CAMERA_SHAPE: tuple[int, int, int] = (64, 64, 3)


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    """One per-step array of an episode: stored as bytes + ``<key>/dim``.

    Attributes:
      key: the feature key.
      dtype: the in-memory numpy dtype (stored little-endian).
      dim: the expected width of one step (the contract's value).
      official: whether the key is part of the released format.
    """

    key: str
    dtype: np.dtype
    dim: int
    official: bool


ARRAY_SPECS: dict[str, ArraySpec] = {
    s.key: s
    for s in (
        ArraySpec(JOINTS_POS, np.dtype(np.float32), 24, True),
        ArraySpec(JOINTS_VEL, np.dtype(np.float32), 24, True),
        ArraySpec(SPATIAL_TOUCH, np.dtype(np.float32), NUM_FINGERS * TOUCH_CHANNELS, True),
        ArraySpec(ACTIONS, np.dtype(np.float32), 20, True),
        ArraySpec(
            SPATIAL_TOUCH_GRID,
            np.dtype(np.float32),
            NUM_FINGERS * TAXEL_GRID[0] * TAXEL_GRID[1] * TOUCH_CHANNELS,
            False,
        ),
        ArraySpec(CONTACTS, np.dtype(np.uint8), NUM_FINGERS, False),
    )
}

# Keys that must be present in every record (camera may be skipped on read).
REQUIRED_ARRAYS: tuple[str, ...] = (JOINTS_POS, JOINTS_VEL, SPATIAL_TOUCH, ACTIONS)
OPTIONAL_ARRAYS: tuple[str, ...] = (SPATIAL_TOUCH_GRID, CONTACTS)
TOUCH_INPUT_KEYS: tuple[str, ...] = (JOINTS_POS, JOINTS_VEL, SPATIAL_TOUCH)
# Every key an in-memory episode may have.
EPISODE_KEYS: tuple[str, ...] = (
    (CAMERA,) + REQUIRED_ARRAYS + OPTIONAL_ARRAYS + (OBJECT_ID, ORIENTATION_ID, EPISODE_INDEX)
)
# Keys ``decode_episode(keys=...)`` can be asked for (labels are always decoded).
SELECTABLE_KEYS: tuple[str, ...] = (CAMERA,) + REQUIRED_ARRAYS + OPTIONAL_ARRAYS

# A 32-bit float represents every integer up to 2**24 exactly.
_MAX_LABEL = 2**24


def touch_input_dim(dims: Mapping[str, int] | None = None) -> int:
    """Width of the touch encoder's per-step input (63 with the contract's dims).

    Args:
      dims: optional per-key widths (defaults to the contract's).

    Returns:
      dim(joints_pos) + dim(joints_vel) + dim(spatial_touch).
    """
    dims = dims or {}
    return sum(dims.get(k, ARRAY_SPECS[k].dim) for k in TOUCH_INPUT_KEYS)


# --------------------------------------------------------------------------
# Episode <-> Example.


def _label_value(episode: Mapping[str, Any], key: str) -> int | None:
    if key not in episode or episode[key] is None:
        return None
    arr = np.asarray(episode[key])
    if arr.size != 1 or arr.dtype.kind not in "iuf" or not float(arr.reshape(-1)[0]).is_integer():
        raise SchemaError(f"{key} must be one integer, got {episode[key]!r}")
    value = int(arr.reshape(-1)[0])
    if not -1 <= value < _MAX_LABEL:
        raise SchemaError(f"{key} = {value} outside [-1, {_MAX_LABEL})")
    return value


def validate_episode(episode: Mapping[str, Any], *, check_dims: bool = True) -> int:
    """Checks an in-memory episode against the data contract.

    Args:
      episode: the episode dict.
      check_dims: also require the contract's widths (24/24/15/20, camera
        64×64×3); with False any positive width is accepted.

    Returns:
      T, the sequence length.

    Raises:
      SchemaError: unknown or missing key, wrong dtype or shape, bad label.
    """
    unknown = sorted(set(episode) - set(EPISODE_KEYS))
    if unknown:
        raise SchemaError(f"unknown episode key(s) {unknown}; allowed: {list(EPISODE_KEYS)}")
    missing = [k for k in (CAMERA, *REQUIRED_ARRAYS, OBJECT_ID) if k not in episode]
    if missing:
        raise SchemaError(f"episode lacks required key(s) {missing}")
    cam = np.asarray(episode[CAMERA])
    if cam.dtype != np.uint8 or cam.ndim != 4:
        raise SchemaError(f"{CAMERA} must be uint8 [T, H, W, C], got {cam.dtype} {list(cam.shape)}")
    t = cam.shape[0]
    if t < 1 or min(cam.shape) < 1:
        raise SchemaError(f"{CAMERA} has an empty axis: {list(cam.shape)}")
    if check_dims and cam.shape[1:] != CAMERA_SHAPE:
        raise SchemaError(f"{CAMERA} frames are {list(cam.shape[1:])}, expected {list(CAMERA_SHAPE)}")
    for key, spec in ARRAY_SPECS.items():
        if key not in episode:
            continue
        arr = np.asarray(episode[key])
        if arr.ndim != 2 or arr.shape[0] != t or arr.shape[1] < 1:
            raise SchemaError(f"{key} must be [T={t}, dim], got {list(arr.shape)}")
        if check_dims and arr.shape[1] != spec.dim:
            raise SchemaError(f"{key} has dim {arr.shape[1]}, expected {spec.dim}")
        if spec.dtype.kind == "f" and arr.dtype.kind not in "fiu":
            raise SchemaError(f"{key} must be numeric, got {arr.dtype}")
        if spec.dtype == np.uint8 and arr.dtype != np.uint8:
            raise SchemaError(f"{key} must be uint8, got {arr.dtype}")
    object_id = _label_value(episode, OBJECT_ID)
    if object_id is None or object_id < 0:
        raise SchemaError(f"{OBJECT_ID} must be >= 0, got {episode[OBJECT_ID]!r}")
    _label_value(episode, ORIENTATION_ID)
    if EPISODE_INDEX in episode:
        _label_value(episode, EPISODE_INDEX)
    return t


def episode_to_features(episode: Mapping[str, Any], *, check_dims: bool = True) -> dict[str, Any]:
    """Maps an episode dict to the official feature dict (see module doc).

    Args:
      episode: the episode (data contract).
      check_dims: passed to :func:`validate_episode`.

    Returns:
      Feature key → value, ready for :func:`encode_example`.
    """
    t = validate_episode(episode, check_dims=check_dims)
    cam = np.ascontiguousarray(episode[CAMERA], dtype=np.uint8)
    feats: dict[str, Any] = {
        SEQUENCE_LENGTH: [t],
        CAMERA: cam.tobytes(),
        f"{CAMERA}/height": [cam.shape[1]],
        f"{CAMERA}/width": [cam.shape[2]],
        f"{CAMERA}/channel": [cam.shape[3]],
    }
    for key, spec in ARRAY_SPECS.items():
        if key in episode:
            arr = np.ascontiguousarray(episode[key], dtype=spec.dtype.newbyteorder("<"))
            feats[key] = arr.tobytes()
            feats[f"{key}/dim"] = [arr.shape[1]]
    for key in (OBJECT_ID, ORIENTATION_ID):
        value = _label_value(episode, key)
        if value is not None and value >= 0:  # Scalar form (dim 1); no orientation for props.
            feats[key] = np.array([value], "<f4").tobytes()
            feats[f"{key}/dim"] = [1]
    if EPISODE_INDEX in episode:
        feats[EPISODE_INDEX] = [_label_value(episode, EPISODE_INDEX)]
    return feats


def encode_episode(episode: Mapping[str, Any], *, check_dims: bool = True) -> bytes:
    """Serializes an episode as a ``tf.train.Example`` in the official format.

    Args:
      episode: the episode (data contract).
      check_dims: require the contract's widths (default) or accept any.

    Returns:
      The serialized Example.

    Raises:
      SchemaError: the episode violates the contract.
    """
    return encode_example(episode_to_features(episode, check_dims=check_dims))


def _int_scalar(feats: Mapping[str, Feature], key: str, *, required: bool = True) -> int | None:
    f = feats.get(key)
    if f is None:
        if required:
            raise SchemaError(f"missing key {key!r}")
        return None
    values = f.values(limit=1) if f.kind == "int64" else []
    if len(values) != 1:
        raise SchemaError(f"{key!r} must be one int64, got {_describe(f, values, 'int64')}")
    return values[0]


def _blob(feats: Mapping[str, Feature], key: str) -> memoryview:
    f = feats.get(key)
    if f is None:
        raise SchemaError(f"missing key {key!r}")
    values = f.values(limit=1) if f.kind == "bytes" else []
    if len(values) != 1:
        raise SchemaError(f"{key!r} must be one bytes value, got {_describe(f, values, 'bytes')}")
    return values[0]


def _describe(f: Feature, values: list[Any], expected: str) -> str:
    if f.kind != expected:
        return f"a {f.kind} feature"
    return f"{'more than one' if len(values) > 1 else 'no'} {f.kind} value"


def _dim(feats: Mapping[str, Feature], key: str) -> int:
    d = _int_scalar(feats, key)
    if not 1 <= d < 2**31:
        raise SchemaError(f"{key!r} = {d} is not a positive dimension")
    return d


def _decode_label(feats: Mapping[str, Feature], key: str, t: int) -> int | None:
    """Reads object_id / orientation_id: a scalar id or a one-hot row."""
    if key not in feats:
        return None
    blob = _blob(feats, key)
    dim = _dim(feats, f"{key}/dim")
    if len(blob) == 0 or len(blob) % (4 * dim):
        raise SchemaError(f"{key!r} holds {len(blob)} bytes, not a multiple of float32 × dim {dim}")
    rows = np.frombuffer(blob, "<f4").reshape(-1, dim)
    if rows.shape[0] not in (1, t):
        raise SchemaError(f"{key!r} has {rows.shape[0]} rows; expected 1 or sequence_length {t}")
    if not np.isfinite(rows).all():
        raise SchemaError(f"{key!r} holds non-finite values")
    if dim == 1:
        ids = rows[:, 0]
        if not (ids == np.round(ids)).all() or ids.min() < 0 or ids.max() >= _MAX_LABEL:
            raise SchemaError(f"{key!r} scalar {ids[0]!r} is not a non-negative integer id")
    else:
        if not (((rows == 0) | (rows == 1)).all() and (rows.sum(axis=1) == 1).all()):
            raise SchemaError(f"{key!r} with dim {dim} is not a one-hot row")
        ids = rows.argmax(axis=1)
    if (ids != ids[0]).any():
        raise SchemaError(f"{key!r} changes within the episode")
    return int(ids[0])


def _decode_array(feats: Mapping[str, Feature], key: str, dtype: np.dtype, t: int) -> np.ndarray:
    blob = _blob(feats, key)
    dim = _dim(feats, f"{key}/dim")
    expected = t * dim * dtype.itemsize
    if len(blob) != expected:
        raise SchemaError(
            f"{key!r} holds {len(blob)} bytes; sequence_length {t} × dim {dim} × "
            f"{dtype.itemsize} ({dtype.name}) = {expected}"
        )
    # astype copies into an aligned native array, so the record buffer can be freed.
    return np.frombuffer(blob, dtype.newbyteorder("<")).reshape(t, dim).astype(dtype)


def decode_episode(
    data: bytes | bytearray | memoryview,
    *,
    keys: Iterable[str] | None = None,
    check_dims: bool = True,
) -> dict[str, Any]:
    """Decodes one serialized Example into an episode dict (data contract).

    Args:
      data: the serialized Example. Pass a ``bytearray`` to get a writable
        camera array that shares its memory (no copy).
      keys: which arrays to decode (subset of :data:`SELECTABLE_KEYS`); None
        for all present. Labels (``object_id``, ``orientation_id``, and
        ``episode_index`` when stored) are always decoded. Keys left out are
        not validated.
      check_dims: require the contract's widths (24/24/15/20, camera
        64×64×3); with False any consistent widths are accepted.

    Returns:
      The episode: arrays [T, ...] plus ``object_id`` (int) and
      ``orientation_id`` (int, -1 when the record has none).

    Raises:
      CorruptRecordError: not a valid Example.
      SchemaError: missing key, wrong dim, byte count not matching dtype × shape.
    """
    if keys is None:
        wanted = set(SELECTABLE_KEYS)
        optional = set(OPTIONAL_ARRAYS)
    else:
        wanted = set(keys)
        bad = sorted(wanted - set(SELECTABLE_KEYS) - {OBJECT_ID, ORIENTATION_ID, EPISODE_INDEX})
        if bad:
            raise ValueError(f"unknown episode key(s) {bad}; selectable: {list(SELECTABLE_KEYS)}")
        optional = set()
    feats = decode_example(data)
    t = _int_scalar(feats, SEQUENCE_LENGTH)
    if not 1 <= t < 2**31:
        raise SchemaError(f"sequence_length = {t} is not a positive length")
    out: dict[str, Any] = {}
    if CAMERA in wanted:
        blob = _blob(feats, CAMERA)
        shape = tuple(_dim(feats, f"{CAMERA}/{n}") for n in ("height", "width", "channel"))
        if check_dims and shape != CAMERA_SHAPE:
            raise SchemaError(f"camera frames are {list(shape)}, expected {list(CAMERA_SHAPE)}")
        expected = t * math.prod(shape)
        if len(blob) != expected:
            raise SchemaError(
                f"'camera' holds {len(blob)} bytes; sequence_length {t} × {shape[0]}×{shape[1]}×{shape[2]} "
                f"(uint8) = {expected}"
            )
        out[CAMERA] = np.frombuffer(blob, np.uint8).reshape((t, *shape))
    for key, spec in ARRAY_SPECS.items():
        if key not in wanted or (key in optional and key not in feats):
            continue
        arr = _decode_array(feats, key, spec.dtype, t)
        if check_dims and arr.shape[1] != spec.dim:
            raise SchemaError(f"{key!r} has dim {arr.shape[1]}, expected {spec.dim}")
        out[key] = arr
    object_id = _decode_label(feats, OBJECT_ID, t)
    if object_id is None:
        raise SchemaError(f"missing key {OBJECT_ID!r}")
    out[OBJECT_ID] = object_id
    orientation = _decode_label(feats, ORIENTATION_ID, t)
    out[ORIENTATION_ID] = -1 if orientation is None else orientation
    index = _int_scalar(feats, EPISODE_INDEX, required=False)
    if index is not None:
        out[EPISODE_INDEX] = index
    return out


def touch_input(episode: Mapping[str, Any], keys: Sequence[str] = TOUCH_INPUT_KEYS) -> np.ndarray:
    """The touch encoder's per-step input: concat(joints_pos, joints_vel, spatial_touch).

    Args:
      episode: an episode dict (the data contract) or a stack of observations.
      keys: the arrays to concatenate along the feature axis, in order
        (default :data:`TOUCH_INPUT_KEYS`).

    Returns:
      float32 [T, sum of dims] ([T, 63] with the default keys and the contract's dims).

    Raises:
      SchemaError: a key is missing, an array is not [T, dim], or the arrays disagree on T.
    """
    missing = [k for k in keys if k not in episode]
    if missing:
        raise SchemaError(f"touch_input: episode has no key(s) {missing} (has {sorted(episode)})")
    parts = [np.asarray(episode[k], np.float32) for k in keys]
    if any(p.ndim != 2 or p.shape[0] != parts[0].shape[0] for p in parts):
        raise SchemaError(f"touch_input: keys {list(keys)} must be [T, dim] with one T, "
                          f"got {[list(p.shape) for p in parts]}")
    return np.concatenate(parts, axis=1)


def random_episode(*args: Any, **kwargs: Any) -> dict[str, Any]:
    """:func:`cmtouch.data.synthetic.random_episode` (kept here for importers of the schema)."""
    from cmtouch.data.synthetic import random_episode as make

    return make(*args, **kwargs)
