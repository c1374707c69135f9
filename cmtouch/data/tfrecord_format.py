"""The TFRecord frame: CRC32C, TFRecord's masked checksum, and a record's framing.

A record is framed as::

    uint64 length        (little-endian)
    uint32 masked_crc32c(length bytes)
    byte   data[length]
    uint32 masked_crc32c(data)

CRC32C comes from the ``crc32c`` package (hardware accelerated, a dependency
of ``tfrecord``) when it is installed; otherwise from a pure-python table
(a few MB/s, hundreds of times slower: correct, fine for tests and small
files). :data:`CRC32C_BACKEND` says which.
"""

from __future__ import annotations

import struct

__all__ = ["CRC32C_BACKEND", "HEADER", "crc32c", "crc32c_python", "frame_parts", "frame_record", "masked_crc32c",
           "unpack_crc"]

#: A record's header: its length (uint64) and the length's masked CRC (uint32), little-endian.
HEADER = struct.Struct("<QI")
_CRC = struct.Struct("<I")
_MASK_DELTA = 0xA282EAD8




def _make_table() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _make_table()


def crc32c_python(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC32C of ``data`` in pure python (the fallback).

    Args:
      data: the bytes.
      crc: a running CRC to continue from.

    Returns:
      The CRC32C as an unsigned 32-bit int.
    """
    table = _TABLE
    crc ^= 0xFFFFFFFF
    for b in bytes(data):
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


try:
    import crc32c as _crc32c_lib

    def crc32c(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
        """CRC32C of ``data`` (``crc32c`` package).

        Args:
          data: the bytes.
          crc: a running CRC to continue from.

        Returns:
          The CRC32C as an unsigned 32-bit int.
        """
        return _crc32c_lib.crc32c(data, crc)

    CRC32C_BACKEND = "crc32c"
except ImportError:  # pragma: no cover - exercised only without the package.
    crc32c = crc32c_python
    CRC32C_BACKEND = "python"


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """TFRecord's masked CRC32C: rotate right by 15, add a constant.

    Args:
      data: the bytes.

    Returns:
      The masked checksum as an unsigned 32-bit int.
    """
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def unpack_crc(data: bytes) -> int:
    """A stored masked CRC (4 bytes, little-endian)."""
    return _CRC.unpack(data)[0]


def frame_parts(data: bytes) -> tuple[bytes, bytes, bytes, bytes]:
    # length, its CRC, the payload, its CRC: kept apart so a writer streams them without a copy.
    length = struct.pack("<Q", len(data))
    return length, _CRC.pack(masked_crc32c(length)), data, _CRC.pack(masked_crc32c(data))


def frame_record(data: bytes) -> bytes:
    """One record framed as TFRecord bytes (length, CRCs, data).

    Args:
      data: the payload.

    Returns:
      The bytes to append to a TFRecord file.
    """
    return b"".join(frame_parts(data))
