"""Seeds derived from a root seed and keys: the one place the package turns (root, keys) into randomness.

Every random stream is ``numpy.random.SeedSequence`` of a root seed and a few
keys (a dataset code, an episode id, a purpose, a step), never of time or
worker identity, so a stream is a pure function of its name. A key is an int
(≥ 0; numpy takes it as its 32-bit words, low word first) or a string (the
first 4 bytes of its sha256, little-endian: a name such as ``"subset"``).

Two forms, kept apart because existing data and results depend on each
(shard bytes, split draws, smoke tables):

- ``form="spawn"`` — ``SeedSequence(root, spawn_key=keys)``. numpy pads the
  root's words with zeros to its 4-word pool before appending the keys, so a
  key can never stand in for a root's high word. The collector's episodes,
  the train/test splits and N-shot subsets, and the evaluation's draws.
- ``form="flat"`` — ``SeedSequence([root, *keys])``: root and keys as one
  entropy list, unpadded. The exploration study's episodes, synthetic test
  episodes, the pretraining batches and pair draws, the MPO replay batches.

The two never give the same stream for the same (root, keys) unless there
are no keys, so a stream keeps its form.
"""

from __future__ import annotations

import hashlib
import operator
from typing import Literal

import numpy as np

SeedForm = Literal["spawn", "flat"]
SEED_FORMS: tuple[SeedForm, ...] = ("spawn", "flat")


def key_word(key: int | str) -> int:
    """The entropy a key contributes: an int as it is, a string as a 32-bit word of its sha256.

    Args:
      key: a non-negative int, or a name.

    Returns:
      The int (numpy splits it into 32-bit words).

    Raises:
      TypeError: neither an int nor a string (floats and bools are refused).
    """
    if isinstance(key, str):
        return int.from_bytes(hashlib.sha256(key.encode()).digest()[:4], "little")
    if isinstance(key, (bool, np.bool_)):
        raise TypeError(f"a seed key must be an int or a string, got {key!r}")
    return operator.index(key)


def seed_sequence(root: int, *keys: int | str, form: SeedForm = "spawn") -> np.random.SeedSequence:
    """The SeedSequence of a root seed and keys.

    Args:
      root: the root seed (≥ 0, any size).
      *keys: ints (≥ 0) and names (see :func:`key_word`), in order.
      form: ``"spawn"`` (keys as numpy's spawn key) or ``"flat"`` (one
        entropy list); see the module doc.

    Returns:
      The seed sequence.

    Raises:
      ValueError: an unknown form, or a negative root or key (numpy's check).
    """
    words = [key_word(k) for k in keys]
    if form == "spawn":
        return np.random.SeedSequence(operator.index(root), spawn_key=tuple(words))
    if form == "flat":
        return np.random.SeedSequence([operator.index(root), *words])
    raise ValueError(f"unknown seed form {form!r}; valid: {', '.join(SEED_FORMS)}")


def derive_seeds(root: int, *keys: int | str, n: int, bits: Literal[32, 64] = 32,
                 form: SeedForm = "spawn") -> tuple[int, ...]:
    """``n`` integer seeds of a root seed and keys (``generate_state(n, uint32 or uint64)``).

    Args:
      root: the root seed.
      *keys: see :func:`seed_sequence`.
      n: how many seeds.
      bits: 32 or 64: the width of each seed.
      form: see :func:`seed_sequence`.

    Returns:
      ``n`` Python ints in ``[0, 2**bits)``.
    """
    if bits not in (32, 64):
        raise ValueError(f"bits must be 32 or 64, got {bits!r}")
    state = seed_sequence(root, *keys, form=form).generate_state(n, np.uint64 if bits == 64 else np.uint32)
    return tuple(int(x) for x in state)


def derive_seed(root: int, *keys: int | str, bits: Literal[32, 64] = 32, form: SeedForm = "spawn") -> int:
    """One integer seed of a root seed and keys (the first of :func:`derive_seeds`).

    Args:
      root: the root seed.
      *keys: see :func:`seed_sequence`.
      bits: 32 or 64.
      form: see :func:`seed_sequence`.

    Returns:
      An int in ``[0, 2**bits)``.
    """
    return derive_seeds(root, *keys, n=1, bits=bits, form=form)[0]


def derive_rng(root: int, *keys: int | str, form: SeedForm = "spawn") -> np.random.Generator:
    """A numpy Generator (PCG64) seeded by the SeedSequence of a root seed and keys.

    Args:
      root: the root seed.
      *keys: see :func:`seed_sequence`.
      form: see :func:`seed_sequence`.

    Returns:
      ``numpy.random.default_rng(seed_sequence(root, *keys, form=form))``.
    """
    return np.random.default_rng(seed_sequence(root, *keys, form=form))
