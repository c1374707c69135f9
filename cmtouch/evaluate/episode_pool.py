"""The labelled episodes of one dataset with a fixed test mask, and the names of the sets experiments use."""

from __future__ import annotations

import dataclasses

import numpy as np

DATASETS: tuple[str, ...] = ("props", "ycb")


def set_name(dataset: str, subset: str) -> str:
    """The name of a pretraining / target set, e.g. ``"props:set1"``, ``"ycb:all"``."""
    if dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}; valid: {', '.join(DATASETS)}")
    if subset not in ("all", "set1", "set2", "pose"):
        raise ValueError(f"unknown subset {subset!r}; valid: all, set1, set2, pose")
    return f"{dataset}:{subset}"


@dataclasses.dataclass(frozen=True)
class EpisodePool:
    """Labelled episodes of one dataset with a fixed test mask.

    Attributes:
      name: "props" or "ycb".
      object_id: ``[N]`` class ids.
      is_test: ``[N]`` bool; True rows are the held-out test episodes, never
        used for few-shot training.
      orientation_id: ``[N]`` YCB pose ids (0..59), or None.
      inputs: ``[N, T, 63]`` touch inputs; needed only by ``TrainedEncoder``.
    """

    name: str
    object_id: np.ndarray
    is_test: np.ndarray
    orientation_id: np.ndarray | None = None
    inputs: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.name not in DATASETS:
            raise ValueError(f"EpisodePool: unknown dataset {self.name!r}; valid: {', '.join(DATASETS)}")
        n = np.asarray(self.object_id).shape[0]
        if np.asarray(self.object_id).ndim != 1:
            raise ValueError("EpisodePool.object_id must be 1-d")
        for field in ("is_test", "orientation_id", "inputs"):
            value = getattr(self, field)
            if value is not None and np.asarray(value).shape[0] != n:
                raise ValueError(f"EpisodePool.{field} has {np.asarray(value).shape[0]} rows, object_id has {n}")
        if np.asarray(self.is_test).dtype != bool:
            raise ValueError("EpisodePool.is_test must be a bool array")

    def __len__(self) -> int:
        return int(np.asarray(self.object_id).shape[0])
