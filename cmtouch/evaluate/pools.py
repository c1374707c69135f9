"""Reading a dataset into an ``EpisodePool``, once per run, and the label-free training inputs of a task.

Input layout (``data/<props|ycb>/``, :func:`cmtouch.data.dataset.resolve_dataset`):
with a ``manifest.json`` exactly its shards and its held-out split; without one
(the release) the files whose name has ``val`` or ``test`` as a token are the
held-out test episodes (:data:`cmtouch.data.layout.HELD_OUT_RE`, the rule
pretraining uses too), and the release's few-shot subset files
(``..._train48``) and per-object pose files (``..._obj3_...``) are skipped
because they repeat the training episodes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cmtouch.evaluate.episode_pool import EpisodePool
from cmtouch.evaluate.features import stack_touch_inputs


def load_pool(data_dir: str | Path, dataset: str, *, verify: bool = True, allow_incomplete: bool = False) -> EpisodePool:
    """Reads ``data_dir/<dataset>`` into an ``EpisodePool`` (through ``cmtouch.data.dataset``).

    With a ``manifest.json`` exactly its shards are read, sha256-checked, and
    the held-out episodes are the manifest's; without one (the release) the
    ``val``/``test`` files are the test set.

    Raises:
      FileNotFoundError: no TFRecords, or no held-out episodes.
      ValueError: a bad dataset (naming the file), or NaN/Inf in an episode (naming it).
    """
    from cmtouch.data.dataset import resolve_dataset
    from cmtouch.data.schema import OBJECT_ID, ORIENTATION_ID, TOUCH_INPUT_KEYS

    root = Path(data_dir) / dataset
    files = resolve_dataset(root, verify=verify, allow_incomplete=allow_incomplete)
    if not files.paths:
        raise FileNotFoundError(f"no *.tfrecord* files for dataset {dataset!r} under {root}")
    if not files.test_paths:
        raise FileNotFoundError(f"no held-out episodes under {root} ({files.held_out_rule})")
    episodes: list[Mapping[str, Any]] = []
    is_test: list[bool] = []
    for ep, held in files.iter_labelled("all", keys=TOUCH_INPUT_KEYS):
        for key in TOUCH_INPUT_KEYS:
            if not np.all(np.isfinite(np.asarray(ep[key]))):
                raise ValueError(f"{root}: episode {ep.get('episode_index', len(episodes))} (object "
                                 f"{int(np.asarray(ep[OBJECT_ID]).ravel()[0])}) has NaN/Inf in {key!r}")
        episodes.append(ep)
        is_test.append(held)
    if not episodes:
        raise ValueError(f"no episodes under {root}")
    obj = np.array([int(np.asarray(e[OBJECT_ID]).ravel()[0]) for e in episodes], dtype=np.int64)
    ori = None
    if dataset == "ycb" and all(ORIENTATION_ID in e for e in episodes):
        ori = np.array([int(np.asarray(e[ORIENTATION_ID]).ravel()[0]) for e in episodes], dtype=np.int64)
    return EpisodePool(dataset, obj, np.array(is_test, dtype=bool), ori, stack_touch_inputs(episodes))


def train_inputs(pool: EpisodePool, classes: Sequence[int] | None = None) -> np.ndarray:
    """``pool``'s training inputs (of ``classes`` only, if given): never a test episode, no labels needed beyond the task's."""
    keep = ~np.asarray(pool.is_test)
    if classes is not None:
        keep &= np.isin(np.asarray(pool.object_id), list(classes))
    assert pool.inputs is not None
    return pool.inputs[keep]


class PoolCache:
    """Each dataset under one data root read (and verified) once: every task of a run shares its pools."""

    def __init__(self, data: Path) -> None:
        self.data = Path(data)
        self.loaded: dict[str, EpisodePool] = {}

    def __call__(self, dataset: str) -> EpisodePool:
        """The pool of ``dataset`` (``load_pool`` on first use)."""
        if dataset not in self.loaded:
            self.loaded[dataset] = load_pool(self.data, dataset)
        return self.loaded[dataset]

    def train_inputs(self, dataset: str, classes: Sequence[int] | None = None) -> np.ndarray:
        """``train_inputs`` of the pool of ``dataset``."""
        return train_inputs(self(dataset), classes)
