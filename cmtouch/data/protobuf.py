"""The protobuf wire format of ``tf.train.Example``, by hand, and the error every bad record raises.

Example, Features, Feature, BytesList, FloatList and Int64List are six tiny
messages, so neither TensorFlow nor the ``protobuf`` runtime is needed, and
the decoder can be made robust: any byte string either decodes or raises a
:class:`CorruptRecordError` (never an ``IndexError``, a ``MemoryError`` or a
hang; fuzz-tested). The CMTouch keys and the episode mapping on top of it are
:mod:`cmtouch.data.schema`. This module imports nothing from cmtouch.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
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
