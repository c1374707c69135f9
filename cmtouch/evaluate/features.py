"""Episode features from a frozen touch encoder, cached per checkpoint.

The encoder is any ``nn.Module`` mapping touch input ``[B, T, 63]`` (concat of
joint positions, joint velocities and summed fingertip forces, SPEC §1) to
per-step features ``[B, T, F]``; this module never needs the concrete class.

Pooling turns ``[T, F]`` into one vector per episode (SPEC §7, revised):
* ``"last"``: the output at the last step (the paper's reading);
* ``"mean"``: the mean over time;
* ``"last+mean"``: their concatenation.
All three are reported for every method; the headline is chosen once on a
validation split of the training episodes (``cmtouch.evaluate.feature_choice``).

Raw baselines (``RAW_FEATURES``): the mean and the max over time of the raw
63 inputs (126 numbers), and the raw last step (63).

Cache: one ``.npz`` per (checkpoint sha256, data fingerprint, pooling) under a
cache directory; the key is also stored inside the file and checked on load,
and files are written atomically (temp file + fsync + ``os.replace``).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cmtouch.data.schema import touch_input
from cmtouch.files import atomic_write_npz, sha256_file
from cmtouch.models.touch import TOUCH_INPUT_DIM

POOLINGS: tuple[str, ...] = ("last", "mean", "last+mean")
RAW_FEATURES: tuple[str, ...] = ("mean+max", "last")
_CACHE_VERSION = 1


def stack_touch_inputs(episodes: list[Mapping[str, Any]]) -> np.ndarray:
    """Stacks the touch inputs of equally long episodes into ``[N, T, 63]``.

    Args:
      episodes: episodes with the official keys.

    Returns:
      float32 ``[N, T, 63]``: each episode's ``cmtouch.data.schema.touch_input``.

    Raises:
      ValueError: no episodes, a key missing, an input not 63 wide, or episodes of different lengths.
    """
    if not episodes:
        raise ValueError("no episodes to stack")
    arrays = [touch_input(e) for e in episodes]
    widths = {a.shape[1] for a in arrays}
    if widths != {TOUCH_INPUT_DIM}:
        raise ValueError(f"touch input has {sorted(widths)} dims, expected {TOUCH_INPUT_DIM}")
    if len({a.shape for a in arrays}) != 1:
        raise ValueError(f"episodes differ in length: {sorted({a.shape[0] for a in arrays})}")
    return np.stack(arrays)


def _check_inputs(inputs: np.ndarray) -> np.ndarray:
    arr = np.asarray(inputs)
    if arr.ndim != 3:
        raise ValueError(f"touch inputs must be [N, T, D], got shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"touch inputs are empty: shape {arr.shape}")
    return arr


def pool(per_step: torch.Tensor, pooling: str) -> torch.Tensor:
    """Pools per-step features ``[B, T, F]`` into ``[B, F]``.

    Args:
      per_step: encoder output.
      pooling: ``"last"``, ``"mean"`` or ``"last+mean"``.

    Returns:
      ``[B, F]`` (``[B, 2F]`` for ``"last+mean"``; differentiable, so the
      scratch / fine-tune paths share it).
    """
    if per_step.ndim != 3:
        raise ValueError(f"encoder output must be [B, T, F], got shape {tuple(per_step.shape)}")
    if pooling == "last":
        return per_step[:, -1, :]
    if pooling == "mean":
        return per_step.mean(dim=1)
    if pooling == "last+mean":
        return torch.cat([per_step[:, -1, :], per_step.mean(dim=1)], dim=-1)
    raise ValueError(f"unknown pooling {pooling!r}; valid: {', '.join(POOLINGS)}")


@torch.no_grad()
def extract_features(
    encoder: nn.Module,
    inputs: np.ndarray,
    *,
    pooling: str = "last",
    batch_size: int = 256,
    device: str | torch.device = "cpu",
) -> np.ndarray:
    """Runs a frozen encoder over episodes and pools each episode.

    The encoder is put in eval mode for the call and its mode restored after.

    Args:
      encoder: module mapping ``[B, T, 63]`` → ``[B, T, F]``.
      inputs: ``[N, T, 63]`` touch inputs.
      pooling: ``"last"`` or ``"mean"``.
      batch_size: episodes per forward pass.
      device: where to run.

    Returns:
      float32 ``[N, F]``.

    Raises:
      ValueError: bad shapes, unknown pooling or non-finite features.
    """
    if pooling not in POOLINGS:
        raise ValueError(f"unknown pooling {pooling!r}; valid: {', '.join(POOLINGS)}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    arr = _check_inputs(inputs)
    was_training = encoder.training
    encoder.eval()
    try:
        encoder.to(device)
        chunks = []
        for start in range(0, arr.shape[0], batch_size):
            x = torch.as_tensor(np.ascontiguousarray(arr[start : start + batch_size]), dtype=torch.float32, device=device)
            chunks.append(pool(encoder(x), pooling).float().cpu().numpy())
    finally:
        encoder.train(was_training)
    feats = np.concatenate(chunks, axis=0).astype(np.float32, copy=False)
    if not np.all(np.isfinite(feats)):
        raise ValueError("encoder produced non-finite features")
    return feats


def raw_features(inputs: np.ndarray, kind: str = "mean+max") -> np.ndarray:
    """Raw baselines from the raw inputs, no encoder.

    Args:
      inputs: ``[N, T, D]`` touch inputs.
      kind: ``"mean+max"`` (concat of the mean and the max over time) or
        ``"last"`` (the last step's inputs, matching the encoders' last step).

    Returns:
      float32 ``[N, 2D]`` or ``[N, D]``.
    """
    arr = _check_inputs(inputs).astype(np.float32, copy=False)
    if kind == "last":
        return np.ascontiguousarray(arr[:, -1, :])
    if kind != "mean+max":
        raise ValueError(f"unknown raw feature {kind!r}; valid: {', '.join(RAW_FEATURES)}")
    return np.concatenate([arr.mean(axis=1), arr.max(axis=1)], axis=1).astype(np.float32)


def data_fingerprint(inputs: np.ndarray, *extra: np.ndarray) -> str:
    """Hex sha256 of the inputs (shape, dtype and bytes), plus optional arrays.

    Args:
      inputs: the touch inputs features are computed from.
      *extra: more arrays that define the data (e.g. episode indices).

    Returns:
      A hex digest that changes whenever any byte of the data changes.
    """
    h = hashlib.sha256()
    for arr in (inputs, *extra):
        a = np.ascontiguousarray(arr)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def cache_path(cache_dir: str | os.PathLike[str], checkpoint_sha256: str, fingerprint: str, pooling: str) -> Path:
    """Where the features of (checkpoint, data, pooling) are cached."""
    if pooling not in POOLINGS:
        raise ValueError(f"unknown pooling {pooling!r}; valid: {', '.join(POOLINGS)}")
    return Path(cache_dir) / f"{checkpoint_sha256[:16]}-{fingerprint[:16]}-{pooling}.npz"


def cached_features(
    encoder: nn.Module,
    checkpoint: str | os.PathLike[str],
    inputs: np.ndarray,
    cache_dir: str | os.PathLike[str],
    *,
    pooling: str = "last",
    fingerprint: str | None = None,
    batch_size: int = 256,
    device: str | torch.device = "cpu",
) -> np.ndarray:
    """Features of ``inputs`` under ``encoder``, reusing a cache keyed by checkpoint.

    The caller guarantees ``encoder`` holds the weights of ``checkpoint``; the
    checkpoint file's sha256 (not its name) keys the cache, so retraining into
    the same path invalidates it.

    Args:
      encoder: the frozen encoder loaded from ``checkpoint``.
      checkpoint: the checkpoint file.
      inputs: ``[N, T, 63]`` touch inputs.
      cache_dir: directory of ``.npz`` cache files.
      pooling: ``"last"`` or ``"mean"``.
      fingerprint: data fingerprint; default ``data_fingerprint(inputs)``.
      batch_size: episodes per forward pass on a miss.
      device: where to run on a miss.

    Returns:
      float32 ``[N, F]``.

    Raises:
      ValueError: a cache file whose stored key or row count disagrees (it is
        not silently overwritten: something else wrote it).
    """
    ckpt_sha = sha256_file(checkpoint)
    fp = fingerprint if fingerprint is not None else data_fingerprint(inputs)
    path = cache_path(cache_dir, ckpt_sha, fp, pooling)
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            stored = (str(z["checkpoint_sha256"]), str(z["fingerprint"]), str(z["pooling"]), int(z["version"]))
            feats = np.asarray(z["features"])
        if stored != (ckpt_sha, fp, pooling, _CACHE_VERSION):
            raise ValueError(f"feature cache {path} holds key {stored}, expected {(ckpt_sha, fp, pooling, _CACHE_VERSION)}")
        if feats.shape[0] != np.asarray(inputs).shape[0]:
            raise ValueError(f"feature cache {path} has {feats.shape[0]} rows, data has {np.asarray(inputs).shape[0]}")
        return feats
    feats = extract_features(encoder, inputs, pooling=pooling, batch_size=batch_size, device=device)
    atomic_write_npz(
        path,
        {
            "features": feats,
            "checkpoint_sha256": np.array(ckpt_sha),
            "fingerprint": np.array(fp),
            "pooling": np.array(pooling),
            "version": np.array(_CACHE_VERSION),
        },
    )
    return feats
