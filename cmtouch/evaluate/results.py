"""Results on disk: the tidy results CSV, pose confusions, and every result row's test-episode outcomes.

Results are a tidy ``pandas.DataFrame`` with columns ``RESULT_COLUMNS``
(``write_results`` / ``read_results``); each row's test outcomes (which
episode was classified correctly) are stored beside the CSV
(``write_episodes``, ``episodes_path``), which the verdicts resample and the
compute curve reuses (``known_cells``).
"""

from __future__ import annotations

import dataclasses
import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cmtouch.files import atomic_write_bytes

RESULT_COLUMNS: tuple[str, ...] = (
    "experiment", "source", "target", "object", "method", "shot", "seed",
    "accuracy", "n_classes", "n_train", "n_test", "steps", "note", "pretrain_seed", "pretrain_touch_steps",
)
#: Columns a results file written before they existed may lack (read as empty).
LATER_COLUMNS: tuple[str, ...] = ("pretrain_touch_steps",)


def write_results(results: pd.DataFrame, path: str | os.PathLike[str]) -> Path:
    """Writes tidy results as CSV, atomically.

    Raises:
      ValueError: columns differ from ``RESULT_COLUMNS``.
    """
    missing = [c for c in RESULT_COLUMNS if c not in results.columns]
    if missing:
        raise ValueError(f"results lack columns {missing}")
    path = Path(path)
    out = results.copy()
    for c in ("pretrain_seed", "pretrain_touch_steps"):  # integers, empty where a method has none
        out[c] = pd.to_numeric(out[c]).round().astype("Int64")
    atomic_write_bytes(path, out.to_csv(index=False).encode())
    return path


def read_results(*paths: str | os.PathLike[str]) -> pd.DataFrame:
    """Reads and concatenates results CSVs (``object``/``note`` as strings).

    Raises:
      ValueError: a file lacks a results column.
    """
    frames = []
    for p in paths:
        df = pd.read_csv(p, dtype={"object": str, "note": str}, keep_default_na=False,
                         na_values={"accuracy": [""], "pretrain_seed": [""], "pretrain_touch_steps": [""]})
        for c in LATER_COLUMNS:
            if c not in df.columns:
                df[c] = np.nan
        missing = [c for c in RESULT_COLUMNS if c not in df.columns]
        if missing:
            raise ValueError(f"{p}: not a results file, lacks columns {missing}")
        for c in ("accuracy", "pretrain_seed", "pretrain_touch_steps"):
            df[c] = pd.to_numeric(df[c], errors="raise")
        frames.append(df)
    if not frames:
        raise ValueError("no results files given")
    return pd.concat(frames, ignore_index=True)


def save_confusions(confusions: Mapping[tuple[str, str, int], np.ndarray], path: str | os.PathLike[str]) -> Path:
    """Writes confusion matrices to ``.npz`` (keys ``method|object|shot``), atomically."""
    arrays: dict[str, Any] = {}  # Any: numpy's stubs read **arrays as savez's own keywords
    for (method, obj, shot), cm in confusions.items():
        if "|" in method or "|" in obj:
            raise ValueError(f"'|' not allowed in method/object names: {method!r}, {obj!r}")
        arrays[f"{method}|{obj}|{shot}"] = np.asarray(cm, dtype=np.int64)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_confusions(path: str | os.PathLike[str]) -> dict[tuple[str, str, int], np.ndarray]:
    """Reads ``save_confusions`` output back."""
    out = {}
    with np.load(path, allow_pickle=False) as z:
        for key in z.files:
            method, obj, shot = key.split("|")
            out[(method, obj, int(shot))] = np.asarray(z[key])
    return out


# ----------------------------------------------------------------------------- per-episode outcomes

#: ``pretrain_seed`` of a method that never sees a pretrained encoder (raw, scratch) in episode keys.
NO_PRETRAIN = -1
EPISODE_KEYS: tuple[str, ...] = ("experiment", "source", "target", "object", "method", "shot", "seed", "pretrain_seed")
EpisodeKey = tuple[str, str, str, str, str, int, int, int]


def episodes_path(results_csv: str | os.PathLike[str]) -> Path:
    """The per-episode sidecar of a results CSV: ``<experiment>.csv`` → ``<experiment>_episodes.npz``."""
    p = Path(results_csv)
    return p.with_name(f"{p.stem}_episodes.npz")


def write_episodes(records: Sequence[Mapping], path: str | os.PathLike[str]) -> Path:
    """Writes per-episode outcomes (``run_task(episodes=...)`` records with ``pretrain_seed``) as ``.npz``, atomically.

    Layout: one entry per result row (the ``EPISODE_KEYS`` columns; ``pretrain_seed``
    ``NO_PRETRAIN`` where the method has none; its ``steps``, ``n_train`` and,
    for an MLP fit, its fit key ``cell``, "" otherwise) and, flattened with
    ``offsets``, the pool rows of its test episodes and whether each was
    classified correctly.
    """
    arrays: dict[str, Any] = {}  # Any: as in save_confusions
    for k in ("experiment", "source", "target", "object", "method"):
        arrays[k] = np.array([str(r[k]) for r in records], dtype=str)
    for k in ("shot", "seed"):
        arrays[k] = np.array([int(r[k]) for r in records], dtype=np.int64)
    for k in ("steps", "n_train"):
        arrays[k] = np.array([int(r.get(k, -1)) for r in records], dtype=np.int64)
    arrays["cell"] = np.array([str(r.get("cell", "")) for r in records], dtype=str)
    ps = [r.get("pretrain_seed") for r in records]
    arrays["pretrain_seed"] = np.array([NO_PRETRAIN if v is None or pd.isna(v) else int(v) for v in ps], dtype=np.int64)
    sizes = [len(r["rows"]) for r in records]
    arrays["offsets"] = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    arrays["rows"] = np.concatenate([np.asarray(r["rows"], np.int64) for r in records] or [np.zeros(0, np.int64)])
    arrays["correct"] = np.concatenate([np.asarray(r["correct"], bool) for r in records] or [np.zeros(0, bool)])
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


@dataclasses.dataclass(frozen=True)
class CellOutcome:
    """What a result row keeps of one fit: accuracy, steps, training episodes, and each test episode's correctness."""

    accuracy: float
    steps: int
    n_train: int
    correct: np.ndarray


@dataclasses.dataclass(frozen=True)
class EpisodeOutcomes:
    """Per-episode test outcomes of result rows: key (``EPISODE_KEYS``) → (pool rows, correct)."""

    outcomes: Mapping[EpisodeKey, tuple[np.ndarray, np.ndarray]]

    def __len__(self) -> int:
        return len(self.outcomes)

    def get(self, key: EpisodeKey) -> tuple[np.ndarray, np.ndarray] | None:
        """(rows, correct) of one result row, or None."""
        return self.outcomes.get(key)


def read_episodes(*paths: str | os.PathLike[str]) -> EpisodeOutcomes:
    """Reads ``write_episodes`` files (missing paths are skipped: a results CSV may have no episode sidecar).

    Raises:
      ValueError: a file that is not a per-episode sidecar (naming it).
    """
    out: dict[EpisodeKey, tuple[np.ndarray, np.ndarray]] = {}
    for p in paths:
        if not Path(p).is_file():
            continue
        try:
            with np.load(p, allow_pickle=False) as z:
                cols = {k: np.asarray(z[k]) for k in (*EPISODE_KEYS, "offsets", "rows", "correct")}
        except (KeyError, ValueError, OSError, EOFError) as e:
            raise ValueError(f"{p}: not a per-episode outcomes file ({type(e).__name__}: {e})") from None
        off = cols["offsets"]
        for i in range(off.size - 1):
            key = tuple(str(cols[k][i]) for k in EPISODE_KEYS[:5]) + tuple(int(cols[k][i]) for k in EPISODE_KEYS[5:])
            out[key] = (cols["rows"][off[i]:off[i + 1]], cols["correct"][off[i]:off[i + 1]])  # type: ignore[index]
    return EpisodeOutcomes(out)


def known_cells(*paths: str | os.PathLike[str]) -> dict[str, CellOutcome]:
    """MLP fit key → outcome, from ``write_episodes`` files (``run_task(known=...)`` reuses them).

    Missing paths and files written before they carried fit keys give nothing.

    Raises:
      ValueError: a file that is not a per-episode sidecar (naming it).
    """
    out: dict[str, CellOutcome] = {}
    for p in paths:
        if not Path(p).is_file():
            continue
        try:
            with np.load(p, allow_pickle=False) as z:
                if "cell" not in z.files:
                    continue
                cols = {k: np.asarray(z[k]) for k in ("cell", "steps", "n_train", "offsets", "correct")}
        except (KeyError, ValueError, OSError, EOFError) as e:
            raise ValueError(f"{p}: not a per-episode outcomes file ({type(e).__name__}: {e})") from None
        off = cols["offsets"]
        for i, key in enumerate(cols["cell"].tolist()):
            if key:
                correct = cols["correct"][off[i]:off[i + 1]]
                out[key] = CellOutcome(float(np.mean(correct)), int(cols["steps"][i]), int(cols["n_train"][i]), correct)
    return out
