"""Tests of cmtouch.files' digest helper (the atomic writes are covered by test_reliability.py)."""

from __future__ import annotations

import hashlib

from cmtouch.files import sha256_file


def test_sha256_file_streams_the_whole_file(tmp_path):
    data = bytes(range(256)) * (5 * 2**14 + 3)  # > one 4 MiB block, not a multiple of it
    path = tmp_path / "blob.bin"
    path.write_bytes(data)
    assert sha256_file(path) == hashlib.sha256(data).hexdigest()
    empty = tmp_path / "empty"
    empty.write_bytes(b"")
    assert sha256_file(str(empty)) == hashlib.sha256(b"").hexdigest()
