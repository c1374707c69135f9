"""Cross-modal pretraining of a touch encoder: the loop, its batches, checkpoints and ``cmtouch pretrain``.

The modules, from the bottom up: ``config`` (:class:`PretrainConfig`, the one declaration of a run),
``batches`` (episodes, in memory or with their frames in the frame cache, the batch of a step, the prefetch ring), ``model`` (what a run trains),
``checkpoint`` (format, save / load / list, RNG state, ``load_encoder``, compatibility: what
``evaluate/`` reads), ``curves`` (the loss CSV and its plot), ``rundir`` (the run directory's lock and
move-aside), ``distributed`` (device, precision, the torchrun process group), ``loop``
(:func:`pretrain`), ``arguments`` and ``cli`` (the command line generated from the config).
"""

from cmtouch.train.batches import (
    EpisodeBatches,
    HostBatch,
    cached_train_episodes,
    derangement,
    load_train_episodes,
    pair_generator,
    prefetched,
)
from cmtouch.train.checkpoint import (
    CHECKPOINT_FORMAT,
    TRAINING_CODE,
    checkpoint_path,
    list_checkpoints,
    load_checkpoint,
    load_encoder,
    run_identity,
)
from cmtouch.train.cli import main
from cmtouch.train.config import PretrainConfig
from cmtouch.train.curves import plot_loss_curve, read_loss_csv, write_loss_csv
from cmtouch.train.distributed import DistInfo, init_distributed, resolve_precision
from cmtouch.train.loop import DivergedError, ExistingRun, Run, pretrain
from cmtouch.train.model import CrossModalModel

__all__ = [
    "CHECKPOINT_FORMAT", "TRAINING_CODE", "CrossModalModel", "DistInfo", "DivergedError", "EpisodeBatches", "ExistingRun",
    "HostBatch", "PretrainConfig", "Run", "cached_train_episodes", "checkpoint_path", "derangement", "init_distributed",
    "list_checkpoints",
    "load_checkpoint", "load_encoder", "load_train_episodes", "main", "pair_generator", "plot_loss_curve",
    "prefetched", "pretrain", "read_loss_csv", "resolve_precision", "run_identity", "write_loss_csv",
]
