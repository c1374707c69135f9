"""The official CMTouch record schema, and Example encoding/decoding.

The authors released their data as TFRecords of ``tf.train.Example``, one
episode per record (SPEC §2, "The official release"). Every array is stored
as raw little-endian bytes in a one-element ``bytes_list`` beside an int64
``<key>/dim`` (the camera has ``camera/height``, ``camera/width`` and
``camera/channel``), and ``sequence_length`` holds T. This module keeps those
keys, dtypes and dims in one place and converts an in-memory episode (the
data contract: a dict of numpy arrays with the official key names) to and
from serialized ``tf.train.Example`` bytes.

The protobuf wire format is implemented here by hand (Example, Features,
Feature, BytesList, FloatList, Int64List are six tiny messages), so neither
TensorFlow nor the ``protobuf`` runtime is needed, and the decoder can be
made robust: any byte string either decodes or raises a
:class:`CorruptRecordError` (never an ``IndexError``, a ``MemoryError`` or a
hang).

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

# --------------------------------------------------------------------------
# Errors.


class CorruptRecordError(ValueError):
    """A record (or a TFRecord file) that cannot be read as a CMTouch episode.

    Attributes:
      reason: what is wrong, without location.
      path: the file the record came from, when known.
      index: the 0-based record index within ``path``, when known.
    """

    def __init__(self, reason: str, *, path: str | None = None, index: int | None = None):
        self.reason = reason
        self.path = path
        self.index = index
        super().__init__(self._message())

    def _message(self) -> str:
        where = []
        if self.path is not None:
            where.append(str(self.path))
        if self.index is not None:
            where.append(f"record {self.index}")
        return ": ".join(where + [self.reason])

    def located(self, path: str | None, index: int | None) -> CorruptRecordError:
        """Returns a copy of this error (same class) that names file and record.

        Args:
          path: the file path.
          index: the record index within that file.

        Returns:
          A new error of the same class; location already set is kept.
        """
        return type(self)(
            self.reason,
            path=self.path if self.path is not None else path,
            index=self.index if self.index is not None else index,
        )

    def __reduce__(self):  # Keeps the keyword-only fields through pickling (DataLoader workers).
        return (_rebuild_error, (type(self), self.reason, self.path, self.index))


def _rebuild_error(cls, reason, path, index):
    return cls(reason, path=path, index=index)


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
# Protobuf wire format: the six messages of tf.train.Example.
#   Example   { Features features = 1; }
#   Features  { map<string, Feature> feature = 1; }   (entry: key = 1, value = 2)
#   Feature   { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2;
#                            Int64List int64_list = 3; } }
#   BytesList { repeated bytes value = 1; }
#   FloatList { repeated float value = 1 [packed = true]; }
#   Int64List { repeated int64 value = 1 [packed = true]; }

_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5


class Feature:
    """One ``tf.train.Feature``, decoded lazily.

    Parsing an Example only locates each feature's list; the values are read
    when asked for, with an optional limit, so a hostile record holding a
    million tiny values costs nothing unless a caller wants them all.

    Attributes:
      kind: "bytes", "float", "int64" or "none" (no kind set).
    """

    def __init__(self, kind: str, buf: memoryview | None = None, spans: list[tuple[int, int]] | None = None):
        self.kind = kind
        self._buf = buf
        self._spans = spans or []

    def values(self, limit: int | None = None) -> list[Any] | np.ndarray:
        """The feature's values.

        Args:
          limit: stop after ``limit + 1`` values (enough to tell "more than
            limit"); None for all. Ignored for floats (a zero-copy view).

        Returns:
          A list of memoryviews (bytes), a float32 array (float), a list of
          ints (int64), or an empty list (none).

        Raises:
          CorruptRecordError: the list is malformed.
        """
        buf, cap = self._buf, None if limit is None else limit + 1
        if self.kind == "float":
            parts = []
            for s, e in self._spans:
                for f, w, x in _iter_fields(buf, s, e):
                    if f != 1:
                        continue
                    if w == _LEN:
                        if (x[1] - x[0]) % 4:
                            raise CorruptRecordError("protobuf: packed float list not a multiple of 4 bytes")
                        parts.append(np.frombuffer(buf[x[0] : x[1]], dtype="<f4"))
                    elif w == _I32:
                        parts.append(np.frombuffer(x, dtype="<f4"))
                    else:
                        raise CorruptRecordError(f"protobuf: float list value with wire type {w}")
            return np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)
        out: list[Any] = []
        for s, e in self._spans:
            for f, w, x in _iter_fields(buf, s, e):
                if cap is not None and len(out) >= cap:
                    return out
                if f != 1:
                    continue
                if self.kind == "bytes":
                    if w != _LEN:
                        raise CorruptRecordError(f"protobuf: bytes list value with wire type {w}")
                    out.append(buf[x[0] : x[1]])
                elif w == _VARINT:
                    out.append(_to_int64(x))
                elif w == _LEN:
                    p, end = x
                    while p < end and (cap is None or len(out) < cap):
                        n, p = _read_varint(buf, p, end)
                        out.append(_to_int64(n))
                else:
                    raise CorruptRecordError(f"protobuf: int64 list value with wire type {w}")
        return out


_KINDS = {1: "bytes", 2: "float", 3: "int64"}
# No CMTouch record has more than ~25 features; this bounds a hostile one's cost.
MAX_FEATURES = 4096


def _encode_varint(n: int) -> bytes:
    if n < 0:
        n += 1 << 64  # int64 is sent as its two's complement (10 bytes).
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _tag(field: int, wire: int) -> bytes:
    return _encode_varint((field << 3) | wire)


def _len_prefixed(field: int, chunks: list[bytes]) -> list[bytes]:
    """Wraps already-encoded chunks as a length-delimited field (no copy)."""
    size = sum(len(c) for c in chunks)
    return [_tag(field, _LEN), _encode_varint(size), *chunks]


def encode_feature(value: bytes | list[bytes] | list[int] | np.ndarray) -> list[bytes]:
    """Encodes one Feature message as chunks.

    Args:
      value: ``bytes`` or a list of ``bytes`` → bytes_list; a list of ints or an
        integer array → int64_list (packed); a float array → float_list (packed).

    Returns:
      The Feature message, as a list of byte chunks (join them).
    """
    if isinstance(value, (bytes, bytearray, memoryview)):
        value = [bytes(value)]
    if isinstance(value, list) and all(isinstance(v, (bytes, bytearray)) for v in value) and value:
        inner: list[bytes] = []
        for v in value:
            inner += _len_prefixed(1, [bytes(v)])
        return _len_prefixed(1, inner)
    arr = np.asarray(value)
    if arr.dtype.kind in "iub" or (arr.size == 0 and isinstance(value, list)):
        packed = b"".join(_encode_varint(int(v)) for v in arr.reshape(-1))
        return _len_prefixed(3, _len_prefixed(1, [packed]))
    if arr.dtype.kind == "f":
        packed = np.ascontiguousarray(arr.reshape(-1), dtype="<f4").tobytes()
        return _len_prefixed(2, _len_prefixed(1, [packed]))
    raise TypeError(f"cannot encode a feature of type {type(value).__name__} / dtype {arr.dtype}")


def encode_example(features: Mapping[str, bytes | list[bytes] | list[int] | np.ndarray]) -> bytes:
    """Serializes a ``tf.train.Example`` (keys written in sorted order).

    Args:
      features: feature key → value, as accepted by :func:`encode_feature`.

    Returns:
      The serialized Example, byte-identical for equal inputs.
    """
    entries: list[bytes] = []
    for key in sorted(features):
        entry = _len_prefixed(1, [key.encode("utf-8")]) + _len_prefixed(2, encode_feature(features[key]))
        entries += _len_prefixed(1, entry)  # Features.feature (a map entry)
    return b"".join(_len_prefixed(1, entries))  # Example.features


def _read_varint(buf: memoryview, pos: int, end: int) -> tuple[int, int]:
    result = 0
    shift = 0
    while True:
        if pos >= end:
            raise CorruptRecordError("protobuf: truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            if result >> 64:
                raise CorruptRecordError("protobuf: varint exceeds 64 bits")
            return result, pos
        shift += 7
        if shift >= 70:
            raise CorruptRecordError("protobuf: varint longer than 10 bytes")


def _iter_fields(buf: memoryview, pos: int, end: int) -> Iterable[tuple[int, int, Any]]:
    """Yields (field number, wire type, value) of one message in buf[pos:end].

    The value is an int for varints, raw bytes for fixed32/64, and a
    (start, stop) pair for length-delimited fields.
    """
    while pos < end:
        key, pos = _read_varint(buf, pos, end)
        field, wire = key >> 3, key & 7
        if field == 0:
            raise CorruptRecordError("protobuf: field number 0")
        if wire == _VARINT:
            value, pos = _read_varint(buf, pos, end)
        elif wire == _LEN:
            size, pos = _read_varint(buf, pos, end)
            if size > end - pos:
                raise CorruptRecordError(f"protobuf: field {field} declares {size} bytes, {end - pos} left")
            value = (pos, pos + size)
            pos += size
        elif wire in (_I64, _I32):
            size = 8 if wire == _I64 else 4
            if size > end - pos:
                raise CorruptRecordError("protobuf: truncated fixed-width field")
            value = bytes(buf[pos : pos + size])
            pos += size
        else:  # Groups (3, 4) are not used by Example; 6 and 7 do not exist.
            raise CorruptRecordError(f"protobuf: unsupported wire type {wire} (field {field})")
        yield field, wire, value


def _decode_feature(buf: memoryview, start: int, end: int) -> Feature:
    kind, spans = "none", []
    for field, wire, v in _iter_fields(buf, start, end):
        if field not in _KINDS or wire != _LEN:
            continue  # Unknown field: skipped, as protobuf does.
        if _KINDS[field] != kind:  # oneof: the last kind set wins...
            kind, spans = _KINDS[field], []
        spans.append(v)  # ...and repeated occurrences of one message merge.
    return Feature(kind, buf, spans)


def _to_int64(n: int) -> int:
    return n - (1 << 64) if n >= 1 << 63 else n


def decode_example(data: bytes | bytearray | memoryview) -> dict[str, Feature]:
    """Parses a serialized ``tf.train.Example``.

    Bytes features are returned as memoryviews into ``data`` (no copy), so a
    large camera blob is not duplicated. Unknown fields are skipped; repeated
    map keys keep the last value, as protobuf does.

    Args:
      data: the serialized Example.

    Returns:
      Feature key → :class:`Feature`.

    Raises:
      CorruptRecordError: the bytes are not a valid Example.
    """
    buf = memoryview(data).cast("B") if not isinstance(data, memoryview) else data.cast("B")
    out: dict[str, Feature] = {}
    end = len(buf)
    for field, wire, v in _iter_fields(buf, 0, end):
        if field != 1:
            continue
        if wire != _LEN:
            raise CorruptRecordError(f"protobuf: Example.features with wire type {wire}")
        for f, w, ev in _iter_fields(buf, *v):
            if f != 1:
                continue
            if w != _LEN:
                raise CorruptRecordError(f"protobuf: Features.feature with wire type {w}")
            key, feature = "", Feature("none")
            for ef, ew, x in _iter_fields(buf, *ev):
                if ew != _LEN:
                    continue
                if ef == 1:
                    try:
                        key = bytes(buf[x[0] : x[1]]).decode("utf-8")
                    except UnicodeDecodeError as e:
                        raise CorruptRecordError(f"protobuf: feature key is not UTF-8 ({e})") from None
                elif ef == 2:
                    feature = _decode_feature(buf, *x)
            out[key] = feature
            if len(out) > MAX_FEATURES:
                raise CorruptRecordError(f"protobuf: more than {MAX_FEATURES} features")
    return out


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


def random_episode(
    seed: int = 0,
    length: int = 8,
    *,
    object_id: int = 0,
    orientation_id: int | None = None,
    extras: bool = False,
    episode_index: int | None = None,
) -> dict[str, Any]:
    """A random episode that satisfies the contract (for tests and examples).

    Args:
      seed: numpy seed; same seed → same episode.
      length: T.
      object_id: the class id.
      orientation_id: the YCB pose id, or None (props: key absent).
      extras: add ``spatial_touch_grid`` and ``contacts``.
      episode_index: add ``episode_index`` when not None.

    Returns:
      The episode dict.
    """
    rng = np.random.default_rng(seed)
    ep: dict[str, Any] = {CAMERA: rng.integers(0, 256, (length, *CAMERA_SHAPE), dtype=np.uint8)}
    for key in REQUIRED_ARRAYS + (OPTIONAL_ARRAYS if extras else ()):
        spec = ARRAY_SPECS[key]
        if spec.dtype == np.uint8:
            ep[key] = rng.integers(0, 2, (length, spec.dim), dtype=np.uint8)
        else:
            ep[key] = rng.standard_normal((length, spec.dim)).astype(np.float32)
    ep[OBJECT_ID] = int(object_id)
    if orientation_id is not None:
        ep[ORIENTATION_ID] = int(orientation_id)
    if episode_index is not None:
        ep[EPISODE_INDEX] = int(episode_index)
    return ep
