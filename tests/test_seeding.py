"""Tests of cmtouch.seeding: every form equals the plain numpy expression it replaced, for many inputs."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from cmtouch import seeding

# Roots below and above 2**32 (one, two and three 32-bit words) and at the collector's limit (< 2**63).
ROOTS = [0, 1, 7, 2**31 - 1, 2**32 - 1, 2**32, 2**32 + 5, 2**40 + 3, 2**63 - 1, 2**64 + 11, 3**50]
KEYS = [(), (0,), (1, 0), (2, 17, 3), (1, 2**24 - 1, 0), (5, 2**32 - 1, 2**31), (0, 0, 0, 0), (9, 2**32, 2**40)]


def _cases():
    rng = np.random.default_rng(0)
    cases = [(r, k) for r in ROOTS for k in KEYS]
    for _ in range(200):  # random roots of 1..100 bits and 0..5 keys of 1..40 bits
        root = int(rng.integers(0, 2**62)) >> int(rng.integers(0, 62))
        keys = tuple(int(rng.integers(0, 2**40)) >> int(rng.integers(0, 40)) for _ in range(int(rng.integers(0, 6))))
        cases.append((root * int(rng.integers(1, 2**38)), keys))
    return cases


CASES = _cases()


def test_spawn_form_is_numpys_spawn_key():
    for root, keys in CASES:
        want = np.random.SeedSequence(root, spawn_key=keys)
        got = seeding.seed_sequence(root, *keys)
        assert got.generate_state(8).tolist() == want.generate_state(8).tolist(), (root, keys)
        assert seeding.derive_seeds(root, *keys, n=2, bits=64) == tuple(int(x) for x in want.generate_state(2, np.uint64))
        assert seeding.derive_seed(root, *keys) == int(want.generate_state(1)[0])
        assert seeding.derive_rng(root, *keys).integers(0, 2**63, 4).tolist() == \
            np.random.default_rng(np.random.SeedSequence(root, spawn_key=keys)).integers(0, 2**63, 4).tolist()


def test_flat_form_is_numpys_entropy_list():
    for root, keys in CASES:
        want = np.random.SeedSequence([root, *keys])
        got = seeding.seed_sequence(root, *keys, form="flat")
        assert got.generate_state(8).tolist() == want.generate_state(8).tolist(), (root, keys)
        assert seeding.derive_seeds(root, *keys, n=2, form="flat") == tuple(int(x) for x in want.generate_state(2))
        assert seeding.derive_seed(root, *keys, bits=64, form="flat") == int(want.generate_state(1, np.uint64)[0])
        assert seeding.derive_rng(root, *keys, form="flat").random(3).tolist() == \
            np.random.default_rng([root, *keys]).random(3).tolist()


def test_the_two_forms_differ_unless_there_are_no_keys():
    for root, keys in CASES:
        same = seeding.derive_seeds(root, *keys, n=4) == seeding.derive_seeds(root, *keys, n=4, form="flat")
        # With keys, the spawn form pads the root to numpy's 4-word pool; the flat form does not
        # (equal only when the root already fills the pool, i.e. root >= 2**96).
        assert same == (not keys or root >= 2**96), (root, keys)


def test_names_are_hashed_text_as_the_evaluation_always_did():
    def old(root_seed, *parts):  # evaluate/experiments.py before the move
        keys = [int.from_bytes(hashlib.sha256(str(p).encode()).digest()[:4], "little") for p in parts]
        return int(np.random.SeedSequence(entropy=int(root_seed), spawn_key=keys).generate_state(1)[0])

    for root in (0, 3, 2**33 + 1):
        for parts in [("subset", "ycb:all", "", 0), ("init", "props:set2", "mug", 4, 100), ("random-encoder",),
                      ("feature-choice", "ycb")]:
            assert seeding.derive_seed(root, *(str(p) for p in parts)) == old(root, *parts)
    assert seeding.key_word("subset") == int.from_bytes(hashlib.sha256(b"subset").digest()[:4], "little")
    assert seeding.derive_seed(3, "0") != seeding.derive_seed(3, 0)  # a name is not its number


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="form"):
        seeding.seed_sequence(0, 1, form="nested")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="bits"):
        seeding.derive_seed(0, bits=16)  # type: ignore[arg-type]
    for bad in (1.5, True, None):
        with pytest.raises(TypeError):
            seeding.derive_seed(0, bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        seeding.derive_seed(0, -1)
    with pytest.raises(ValueError):
        seeding.derive_seed(-1, 0)
