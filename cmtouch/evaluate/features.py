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

Cache: one ``.npz`` per (encoder weights digest, data fingerprint) under a
cache directory, holding every pooling from one forward pass; the key is also
stored inside the file and checked on load, and files are written atomically
(temp file + fsync + ``os.replace``). The digest is of the weights (and the
input normaliser), not of a file, so identical encoders share one entry; an
unreadable file is named in one line and recomputed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import sys
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cmtouch.data.schema import touch_input
from cmtouch.files import atomic_write_npz
from cmtouch.models.touch import TOUCH_INPUT_DIM

POOLINGS: tuple[str, ...] = ("last", "mean", "last+mean")
RAW_FEATURES: tuple[str, ...] = ("mean+max", "last")
_CACHE_VERSION = 2  # 2: keyed by the weights digest, every pooling in one file
#: Episodes per forward pass of a feature extraction unless the caller says otherwise. Measured with
#: one thread, the paper's touch encoder over 200-step episodes, every pooling: 64 ran 1.44× faster
#: than 256 on the AVX2 AMD EPYC (issue 19, docs/performance.md); on an AVX-512 + BF16 AMD EPYC
#: (2026-12-24, beside a busy pipeline, CPU time) 32–64 ran 1.55× faster than 256, 16 1.49×, 128
#: 1.33×: at 256 the LSTM's per-step work outgrows the core's cache. The features do not depend on it
#: (tests/test_evaluate_fewshot.py checks 64 and 256 against one episode at a time).
EXTRACT_BATCH_SIZE = 64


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
def extract_poolings(
    encoder: nn.Module,
    inputs: np.ndarray,
    *,
    poolings: Sequence[str] = POOLINGS,
    batch_size: int = EXTRACT_BATCH_SIZE,
    device: str | torch.device = "cpu",
    source: str | os.PathLike[str] = "",
) -> dict[str, np.ndarray]:
    """Runs a frozen encoder over episodes once and pools each episode every way asked.

    The encoder is put in eval mode for the call and its mode restored after.
    Every pooling comes from the same forward pass (``pool`` per batch), so
    the values equal one ``extract_features`` call per pooling.

    Args:
      encoder: module mapping ``[B, T, 63]`` → ``[B, T, F]``.
      inputs: ``[N, T, 63]`` touch inputs.
      poolings: episode features to return (``POOLINGS``).
      batch_size: episodes per forward pass.
      device: where to run.
      source: what the encoder is (e.g. its checkpoint path), named in errors.

    Returns:
      pooling → float32 ``[N, F]`` (``[N, 2F]`` for ``"last+mean"``).

    Raises:
      ValueError: bad shapes, unknown pooling or non-finite features (naming ``source``).
    """
    bad = [p for p in poolings if p not in POOLINGS]
    if bad or not poolings:
        raise ValueError(f"unknown pooling {bad or list(poolings)!r}; valid: {', '.join(POOLINGS)}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    arr = _check_inputs(inputs)
    was_training = encoder.training
    encoder.eval()
    chunks: dict[str, list[np.ndarray]] = {p: [] for p in poolings}
    try:
        encoder.to(device)
        for start in range(0, arr.shape[0], batch_size):
            x = torch.as_tensor(np.ascontiguousarray(arr[start : start + batch_size]), dtype=torch.float32, device=device)
            per_step = encoder(x)
            for p in poolings:
                chunks[p].append(pool(per_step, p).float().cpu().numpy())
    finally:
        encoder.train(was_training)
    out = {p: np.concatenate(c, axis=0).astype(np.float32, copy=False) for p, c in chunks.items()}
    for p, feats in out.items():
        if not np.all(np.isfinite(feats)):
            raise ValueError(f"encoder produced non-finite features ({p} pooling) from {source or 'an unnamed encoder'}")
    return out


def extract_features(
    encoder: nn.Module,
    inputs: np.ndarray,
    *,
    pooling: str = "last",
    batch_size: int = EXTRACT_BATCH_SIZE,
    device: str | torch.device = "cpu",
    source: str | os.PathLike[str] = "",
) -> np.ndarray:
    """Features of one pooling (``extract_poolings`` with one entry); float32 ``[N, F]``."""
    if pooling not in POOLINGS:
        raise ValueError(f"unknown pooling {pooling!r}; valid: {', '.join(POOLINGS)}")
    return extract_poolings(encoder, inputs, poolings=(pooling,), batch_size=batch_size, device=device,
                            source=source)[pooling]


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


def weights_digest(module: nn.Module) -> str:
    """Hex sha256 of a module's state (every parameter and buffer: name, dtype, shape, bytes).

    Two modules with the same digest compute the same function (same class
    assumed), whatever file they came from: the step-0 checkpoints of every
    objective of one pretraining seed share it, so their features are
    extracted once.
    """
    h = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        t = tensor.detach().to("cpu").contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.view(torch.int16).numpy().tobytes())
    return h.hexdigest()


def cache_path(cache_dir: str | os.PathLike[str], digest: str, fingerprint: str) -> Path:
    """Where the features of (encoder weights, data) are cached: every pooling in one file."""
    return Path(cache_dir) / f"{digest[:16]}-{fingerprint[:16]}.npz"


def _read_cache(path: Path, key: tuple[str, str, int], n_rows: int) -> dict[str, np.ndarray] | None:
    """The cached poolings, or None (after saying so in one line) when the file is unreadable.

    Raises:
      ValueError: a readable file whose stored key or row count disagrees (it is
        not silently overwritten: something else wrote it).
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            stored = (str(z["weights_sha256"]), str(z["fingerprint"]), int(z["version"]))
            last, mean = np.asarray(z["last"]), np.asarray(z["mean"])
    except (zipfile.BadZipFile, EOFError, OSError, KeyError, ValueError) as e:
        print(f"feature cache {path}: unreadable ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'empty'}); "
              "recomputing", file=sys.stderr)
        return None
    if stored != key:
        raise ValueError(f"feature cache {path} holds key {stored}, expected {key}")
    if last.shape[0] != n_rows or mean.shape[0] != n_rows:
        raise ValueError(f"feature cache {path} has {last.shape[0]} rows, data has {n_rows}")
    return {"last": last, "mean": mean, "last+mean": np.concatenate([last, mean], axis=1)}


@dataclasses.dataclass(frozen=True)
class FeatureCache:
    """A feature cache: where its files live and how a miss is computed.

    Attributes:
      directory: directory of the ``.npz`` cache files.
      batch_size: episodes per forward pass on a miss.
      device: where the forward pass of a miss runs.
    """

    directory: str | os.PathLike[str]
    batch_size: int = EXTRACT_BATCH_SIZE
    device: str | torch.device = "cpu"


def cached_feature_set(
    encoder: nn.Module,
    inputs: np.ndarray,
    cache: FeatureCache,
    *,
    source: str | os.PathLike[str] = "",
    fingerprint: str | None = None,
) -> dict[str, np.ndarray]:
    """Every pooling of ``inputs`` under ``encoder``, from one forward pass, cached by the encoder's weights.

    The key is :func:`weights_digest` of the whole module (input normaliser
    included) and the data fingerprint, never a file name: a retrained
    checkpoint gets a new key, identical weights from two files share one.
    A truncated or empty cache file is named in one line and recomputed.

    Args:
      encoder: the frozen module ``[B, T, 63] → [B, T, F]`` (normaliser + encoder).
      inputs: ``[N, T, 63]`` touch inputs.
      cache: the cache directory and the forward pass of a miss.
      source: what the encoder is (its checkpoint path), named in errors.
      fingerprint: data fingerprint; default ``data_fingerprint(inputs)``.

    Returns:
      pooling → float32 features for every pooling of ``POOLINGS``.
    """
    digest = weights_digest(encoder)
    fp = fingerprint if fingerprint is not None else data_fingerprint(inputs)
    path = cache_path(cache.directory, digest, fp)
    key = (digest, fp, _CACHE_VERSION)
    if path.exists():
        hit = _read_cache(path, key, int(np.asarray(inputs).shape[0]))
        if hit is not None:
            return hit
    feats = extract_poolings(encoder, inputs, poolings=("last", "mean"), batch_size=cache.batch_size,
                             device=cache.device, source=source)
    atomic_write_npz(path, {"last": feats["last"], "mean": feats["mean"], "weights_sha256": np.array(digest),
                            "fingerprint": np.array(fp), "version": np.array(_CACHE_VERSION)})
    return {**feats, "last+mean": np.concatenate([feats["last"], feats["mean"]], axis=1)}


def cached_features(
    encoder: nn.Module,
    checkpoint: str | os.PathLike[str],
    inputs: np.ndarray,
    cache: FeatureCache,
    *,
    pooling: str = "last",
    fingerprint: str | None = None,
) -> np.ndarray:
    """One pooling of :func:`cached_feature_set` (``checkpoint`` names the encoder in errors)."""
    if pooling not in POOLINGS:
        raise ValueError(f"unknown pooling {pooling!r}; valid: {', '.join(POOLINGS)}")
    return cached_feature_set(encoder, inputs, cache, source=checkpoint, fingerprint=fingerprint)[pooling]
