"""Few-shot classifiers: frozen features + MLP, scratch, fine-tune, random encoder.

Recipe (supplement §4): a 3-layer MLP ``[256, 256, c]`` with ReLU, Adam,
lr 1e-4, trained on the few-shot labels; accuracy on held-out episodes.

Decisions (where the paper is silent; documented in the project's deviations):
* Features are standardised with the mean/std of the few-shot *training*
  features (never the test episodes), identically for every method: raw
  inputs mix joint angles and newtons and would otherwise dominate Adam at
  lr 1e-4. Encoder paths (scratch, fine-tune) put the same standardisation,
  frozen from the encoder's initial features, between encoder and MLP.
* Early stopping uses only a validation part carved from the few-shot
  training data (``val_fraction`` per class, stratified). When a class has
  fewer than ``1 / val_fraction`` shots (1 and 3 shots at the default 0.2)
  there is no validation and the classifier trains for the fixed ``steps``.
  With validation, the step count with the lowest validation loss is chosen
  and (``refit=True``) the classifier is retrained from the same init on all
  k shots for that many steps, so k-shot means k training episodes per class.
* A seed fixes the classifier init, the minibatch order and the validation
  carve; the subset draw is seeded by the caller (see ``experiments``).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

from cmtouch.evaluate.features import EXTRACT_BATCH_SIZE, POOLINGS, extract_features, pool
from cmtouch.evaluate.fit_loop import (
    FitJob,
    FitRecipe,
    Standardize,
    check_xy,
    fit,
    generator,
    predict_logits,
    validation_split,
)
from cmtouch.evaluate.stacked import fit_many
from cmtouch.models.heads import mlp
from cmtouch.models.init import paper_init_
from cmtouch.models.runtime import configure_cpu

#: Fits trained together by default (``FewShotConfig.fit_group``), on the 2-core AMD EPYC with one thread:
#: the profile of issue 19 measured 1.43× separate fits at 9, 1.34× at 27, 0.91× at 81 (loaded machine);
#: ``benchmarks/fewshot_batching.py`` measured 2.2× at 3, 2.3× at 9, 3.3× at 27 (wall clock, 27 fits of
#: 30 steps, the process starved at load 8–14); at load 0.04–0.8 (27 fits of 100 steps) 1.73× at 3, 1.51× at
#: 9, 1.83× at 27, and on a within-like task (18 fits, early stopping, results equal) 1.47×, 1.63×, 1.70×.
#: Nine is well above separate fits in every run, below the sizes where the first measurement turned slower.
FIT_GROUP = 9


@dataclasses.dataclass(frozen=True)
class FewShotConfig:
    """Few-shot training recipe.

    Attributes:
      hidden: hidden sizes of the MLP (paper: 256, 256; the output layer is c).
      lr: Adam learning rate (paper: 1e-4).
      steps: maximum optimisation steps of the MLP on frozen features (paper: 50 000).
      batch_size: MLP minibatch size; ``None`` = full batch.
      encoder_steps: cap on steps when the encoder trains too (scratch, fine-tune).
      encoder_batch_size: minibatch size (episodes) when the encoder trains.
      val_fraction: share of each class's shots held out for early stopping.
      eval_every: steps between validation checks.
      patience: validation checks without improvement before stopping.
      refit: retrain on all shots for the chosen step count after early stopping.
      standardize: standardise features with training statistics.
      pooling: ``"last"``, ``"mean"`` or ``"last+mean"`` for the encoder paths.
      eval_batch_size: episodes per forward pass at test time.
      device: torch device.
      num_threads: CPU threads for torch (``torch.set_num_threads``, process-wide);
        0 leaves torch's setting. On a busy 2-core machine one thread avoids the
        oversubscription stalls that made two threads ~20× slower here.
      fit_group: most frozen-feature MLP fits of one shape trained together by
        ``fewshot_frozen_many`` (stacked weights, ``torch.bmm``, one Adam);
        1 fits them one by one. Each fit ends with its separate fit's weights
        within float tolerance (tested); ``FIT_GROUP`` says how the default was chosen.
    """

    hidden: tuple[int, ...] = (256, 256)
    lr: float = 1e-4
    steps: int = 2000
    batch_size: int | None = None
    encoder_steps: int = 500
    encoder_batch_size: int = 32
    val_fraction: float = 0.2
    eval_every: int = 50
    patience: int = 10
    refit: bool = True
    standardize: bool = True
    pooling: str = "last"
    eval_batch_size: int = 512
    device: str = "cpu"
    num_threads: int = 0
    fit_group: int = FIT_GROUP

    def __post_init__(self) -> None:
        if self.steps < 1 or self.encoder_steps < 1:
            raise ValueError(f"steps and encoder_steps must be >= 1, got {self.steps}, {self.encoder_steps}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {self.batch_size}")
        if self.encoder_batch_size < 1:
            raise ValueError(f"encoder_batch_size must be >= 1, got {self.encoder_batch_size}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.eval_every < 1 or self.patience < 1:
            raise ValueError("eval_every and patience must be >= 1")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.fit_group < 1:
            raise ValueError(f"fit_group must be >= 1 (1 = one fit at a time), got {self.fit_group}")
        if self.num_threads < 0:
            raise ValueError(f"num_threads must be >= 0 (0 = torch's setting), got {self.num_threads}")
        if self.pooling not in (*POOLINGS, "auto"):
            raise ValueError(f"unknown pooling {self.pooling!r}; valid: {', '.join(POOLINGS)}")


@dataclasses.dataclass(frozen=True)
class FewShotResult:
    """Outcome of one few-shot run.

    Attributes:
      accuracy: fraction of test episodes classified correctly.
      predictions: predicted class per test episode.
      steps: optimisation steps of the final fit.
      used_validation: whether early stopping chose ``steps``.
      n_train: training episodes of the final fit.
    """

    accuracy: float
    predictions: np.ndarray
    steps: int
    used_validation: bool
    n_train: int


def mlp_classifier(in_dim: int, n_classes: int, hidden: tuple[int, ...] = (256, 256)) -> nn.Sequential:
    """The few-shot MLP (:func:`cmtouch.models.heads.mlp`: Linear/ReLU per hidden size, then Linear to ``n_classes``)."""
    if in_dim < 1 or n_classes < 2:
        raise ValueError(f"need in_dim >= 1 and n_classes >= 2, got {in_dim}, {n_classes}")
    return paper_init_(mlp(in_dim, hidden, n_classes))


class EncoderClassifier(nn.Module):
    """Encoder → pooling → standardisation → MLP, trained end to end."""

    def __init__(self, encoder: nn.Module, norm: Standardize, head: nn.Module, pooling: str) -> None:
        super().__init__()
        self.encoder = encoder
        self.norm = norm
        self.head = head
        self.pooling = pooling

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        return self.head(self.norm(pool(self.encoder(x), self.pooling)))


def _recipe(config: FewShotConfig, batch_size: int | None) -> FitRecipe:
    return FitRecipe(batch_size, config.lr, config.eval_every, config.patience, config.eval_batch_size)


def _run(build: Callable[[torch.Tensor], nn.Module], task: FrozenTask, *, steps: int, batch_size: int | None,
         config: FewShotConfig) -> FewShotResult:
    """Shared driver: seeded init, optional early stopping + refit, test accuracy.

    ``task`` holds the training and test inputs (features, or touch inputs for
    the encoder paths), labels and seed. ``build(x_fit)`` must return a fresh
    model (its random init drawn from the global torch RNG, which is seeded
    here inside ``fork_rng``); ``x_fit`` is the training input used for its
    standardisation statistics.
    """
    configure_cpu(config.num_threads)
    dev, seed, train_y = torch.device(config.device), task.seed, task.train_y
    xt = torch.as_tensor(np.ascontiguousarray(task.train_x), dtype=torch.float32, device=dev)
    yt = torch.as_tensor(train_y, dtype=torch.long, device=dev)
    xs = torch.as_tensor(np.ascontiguousarray(task.test_x), dtype=torch.float32, device=dev)
    carve = validation_split(train_y, config.val_fraction, np.random.default_rng(seed)) if config.val_fraction > 0 else None

    def fresh() -> nn.Module:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return build(xt).to(dev)

    recipe = _recipe(config, batch_size)
    if carve is None:
        job = FitJob(fresh(), xt, yt, steps, generator(seed, dev), None)
        used, n_train = fit(job, recipe), train_y.size
    else:
        tr, va = (torch.as_tensor(i, device=dev) for i in carve)
        job = FitJob(fresh(), xt[tr], yt[tr], steps, generator(seed, dev), (xt[va], yt[va]))
        used, n_train = fit(job, recipe), int(tr.numel())
        if config.refit:
            job = FitJob(fresh(), xt, yt, used, generator(seed, dev), None)
            fit(job, recipe)
            n_train = train_y.size
    preds = predict_logits(job.model, xs, config.eval_batch_size).argmax(dim=1).cpu().numpy()
    acc = float(np.mean(preds == task.test_y))
    return FewShotResult(acc, preds, int(used), carve is not None, int(n_train))


def _check_frozen(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray, n_classes: int) -> None:
    check_xy(train_x, train_y, n_classes, "few-shot train")
    check_xy(test_x, test_y, n_classes, "few-shot test")
    if train_x.ndim != 2 or test_x.ndim != 2 or train_x.shape[1] != test_x.shape[1]:
        raise ValueError(f"features must be [N, F] with equal F, got {train_x.shape} and {test_x.shape}")


def _frozen_model(x: torch.Tensor, n_classes: int, config: FewShotConfig) -> nn.Sequential:
    """The frozen-feature classifier: standardisation fitted on ``x``, then the MLP (init from the global RNG)."""
    return nn.Sequential(Standardize.fit(x, config.standardize), mlp_classifier(x.shape[1], n_classes, config.hidden))


@dataclasses.dataclass(frozen=True)
class FrozenTask:
    """The data of one few-shot fit (``fewshot_frozen``, ``fewshot_encoder``) or probe (``cmtouch.evaluate.probes``).

    Attributes:
      train_x: ``[n, F]`` features of the few-shot training episodes (``[n, T, 63]`` touch inputs for ``fewshot_encoder``).
      train_y: ``[n]`` labels in ``[0, n_classes)``.
      test_x: ``[m, F]`` features of the test episodes (``[m, T, 63]`` touch inputs for ``fewshot_encoder``).
      test_y: ``[m]`` labels.
      n_classes: c.
      seed: classifier init / minibatch / validation-carve seed (the probes are deterministic and ignore it).
    """

    train_x: np.ndarray
    train_y: np.ndarray
    test_x: np.ndarray
    test_y: np.ndarray
    n_classes: int
    seed: int = 0


def fewshot_frozen(task: FrozenTask, *, config: FewShotConfig = FewShotConfig()) -> FewShotResult:
    """MLP on frozen episode features (the main tables' recipe).

    Args:
      task: the features, labels, class count and seed.
      config: recipe.

    Returns:
      The ``FewShotResult``.
    """
    task = _as_arrays(task)
    _check_frozen(task.train_x, task.train_y, task.test_x, task.test_y, task.n_classes)

    def build(x: torch.Tensor) -> nn.Module:
        return _frozen_model(x, task.n_classes, config)

    return _run(build, task, steps=config.steps, batch_size=config.batch_size, config=config)


def _as_arrays(task: FrozenTask) -> FrozenTask:
    """``task`` with its inputs as arrays and its labels as int64 arrays."""
    return FrozenTask(np.asarray(task.train_x), np.asarray(task.train_y, dtype=np.int64), np.asarray(task.test_x),
                      np.asarray(task.test_y, dtype=np.int64), task.n_classes, task.seed)


# ----------------------------------------------------------------------------- many frozen-feature fits at once


#: ``FewShotConfig`` fields a frozen-feature fit never reads (the features carry their pooling).
_UNUSED_BY_FROZEN_FITS = frozenset({"pooling", "encoder_steps", "encoder_batch_size"})


def frozen_fit_key(task: FrozenTask, config: FewShotConfig) -> str:
    """A digest of everything a ``fewshot_frozen`` fit's outcome depends on.

    The features and labels (values, shapes, dtypes), the class count, the
    seed and every recipe field the fit reads; two fits with one key do the
    same arithmetic, so one's outcome stands for the other's (the compute
    curve reuses the within experiment's cells by it).
    """
    h = hashlib.sha256(b"cmtouch frozen-feature mlp fit v1\0")
    for a in (task.train_x, task.train_y, task.test_x, task.test_y):
        arr = np.ascontiguousarray(a)
        h.update(f"{arr.dtype.str}{arr.shape}\0".encode())
        h.update(arr.tobytes())
    recipe = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name not in _UNUSED_BY_FROZEN_FITS}
    h.update(repr((int(task.n_classes), int(task.seed), sorted(recipe.items()))).encode())
    return h.hexdigest()


def fewshot_frozen_many(tasks: Sequence[FrozenTask], *, config: FewShotConfig = FewShotConfig()) -> list[FewShotResult]:
    """``fewshot_frozen`` of every task, fits of one shape trained ``config.fit_group`` at a time.

    Many small fits (feature sets × shots × seeds) leave a CPU mostly idle on
    per-step overhead; stacking up to ``fit_group`` of them into one ``bmm``
    under one Adam does the same arithmetic per model in fewer, larger calls.
    Each fit keeps its own init, minibatch stream, validation carve, early
    stopping and refit, so its result equals ``fewshot_frozen`` of that task
    within float tolerance (tested); ``fit_group = 1`` is ``fewshot_frozen``
    exactly.

    Returns:
      One ``FewShotResult`` per task, in order.
    """
    if config.fit_group <= 1 or len(tasks) <= 1:
        return [fewshot_frozen(t, config=config) for t in tasks]
    configure_cpu(config.num_threads)
    dev = torch.device(config.device)
    prepared = [_prepare(t, config, dev) for t in tasks]
    recipe = _recipe(config, config.batch_size)
    # Phase 1: the validation fits (they choose the step counts); phase 2: every final fit.
    val_jobs = {i: FitJob(p.fresh(), p.x[p.tr], p.y[p.tr], config.steps, generator(p.seed, dev), (p.x[p.va], p.y[p.va]))
                for i, p in enumerate(prepared) if p.tr is not None}
    fit_many(list(val_jobs.values()), recipe, config.fit_group)
    final: dict[int, FitJob] = {}
    for i, p in enumerate(prepared):
        if i not in val_jobs:
            final[i] = FitJob(p.fresh(), p.x, p.y, config.steps, generator(p.seed, dev), None)
        elif config.refit:
            final[i] = FitJob(p.fresh(), p.x, p.y, val_jobs[i].used, generator(p.seed, dev), None)
    fit_many(list(final.values()), recipe, config.fit_group)
    out = []
    for i, (t, p) in enumerate(zip(tasks, prepared)):
        model = final[i].model if i in final else val_jobs[i].model
        used = val_jobs[i].used if i in val_jobs else final[i].used
        n_train = int(t.train_y.size)
        if i in val_jobs and i not in final:  # no refit: the validation fit's training part
            assert p.tr is not None
            n_train = int(p.tr.numel())
        preds = predict_logits(model, p.xs, config.eval_batch_size).argmax(dim=1).cpu().numpy()
        out.append(FewShotResult(float(np.mean(preds == np.asarray(t.test_y))), preds, int(used), i in val_jobs, n_train))
    return out


@dataclasses.dataclass
class _Prepared:
    """One task's tensors on the device, its validation carve and its seeded model factory."""

    x: torch.Tensor
    y: torch.Tensor
    xs: torch.Tensor
    tr: torch.Tensor | None
    va: torch.Tensor | None
    seed: int
    fresh: Callable[[], nn.Sequential]


def _prepare(task: FrozenTask, config: FewShotConfig, dev: torch.device) -> _Prepared:
    """What ``_run`` builds for a ``fewshot_frozen`` call, in the same order with the same seeds."""
    train_x, test_x = np.asarray(task.train_x), np.asarray(task.test_x)
    train_y, test_y = np.asarray(task.train_y, dtype=np.int64), np.asarray(task.test_y, dtype=np.int64)
    _check_frozen(train_x, train_y, test_x, test_y, task.n_classes)
    xt = torch.as_tensor(np.ascontiguousarray(train_x), dtype=torch.float32, device=dev)
    yt = torch.as_tensor(train_y, dtype=torch.long, device=dev)
    xs = torch.as_tensor(np.ascontiguousarray(test_x), dtype=torch.float32, device=dev)
    seed = task.seed
    carve = validation_split(train_y, config.val_fraction, np.random.default_rng(seed)) if config.val_fraction > 0 else None
    tr, va = (torch.as_tensor(i, device=dev) for i in carve) if carve is not None else (None, None)

    def fresh() -> nn.Sequential:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return _frozen_model(xt, task.n_classes, config).to(dev)

    return _Prepared(xt, yt, xs, tr, va, seed, fresh)


def fewshot_encoder(make_encoder: Callable[[], nn.Module], task: FrozenTask, *,
                    config: FewShotConfig = FewShotConfig()) -> FewShotResult:
    """Encoder + MLP trained together on the few-shot labels.

    Scratch baseline: ``make_encoder`` builds a randomly initialised encoder
    (its init is seeded here). Fine-tune variant: ``make_encoder`` returns a
    fresh copy of the pretrained encoder. Steps are capped by
    ``config.encoder_steps``; minibatches of ``config.encoder_batch_size``.

    Args:
      make_encoder: factory of the encoder module ``[B, T, 63] → [B, T, F]``;
        must return a new module each call (it is trained in place).
      task: ``[n, T, 63]`` / ``[m, T, 63]`` touch inputs of the few-shot and test episodes, labels, class count, seed.
      config: recipe.

    Returns:
      The ``FewShotResult``.
    """
    task = _as_arrays(task)
    n_classes = task.n_classes
    check_xy(task.train_x, task.train_y, n_classes, "few-shot train")
    check_xy(task.test_x, task.test_y, n_classes, "few-shot test")
    if task.train_x.ndim != 3 or task.test_x.ndim != 3:
        raise ValueError(f"touch inputs must be [N, T, D], got {task.train_x.shape} and {task.test_x.shape}")

    def build(x: torch.Tensor) -> nn.Module:
        encoder = make_encoder()
        if not isinstance(encoder, nn.Module):
            raise TypeError(f"make_encoder returned {type(encoder).__name__}, expected nn.Module")
        encoder = encoder.to(x.device)
        feats = torch.as_tensor(
            extract_features(encoder, x.cpu().numpy(), pooling=config.pooling, batch_size=config.eval_batch_size, device=x.device)
        )
        for p in encoder.parameters():
            p.requires_grad_(True)
        norm = Standardize.fit(feats, config.standardize)
        return EncoderClassifier(encoder, norm, mlp_classifier(feats.shape[1], n_classes, config.hidden), config.pooling)

    return _run(build, task, steps=config.encoder_steps, batch_size=config.encoder_batch_size, config=config)


def random_encoder_features(
    make_encoder: Callable[[], nn.Module],
    inputs: np.ndarray,
    *,
    seed: int,
    pooling: str = "last",
    batch_size: int = EXTRACT_BATCH_SIZE,
    device: str = "cpu",
) -> np.ndarray:
    """Features of a frozen, randomly initialised encoder (a baseline).

    Args:
      make_encoder: factory of a randomly initialised encoder.
      inputs: ``[N, T, 63]`` touch inputs.
      seed: seed of the random init.
      pooling: ``"last"`` or ``"mean"``.
      batch_size: episodes per forward pass.
      device: where to run.

    Returns:
      float32 ``[N, F]``.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        encoder = make_encoder()
    return extract_features(encoder, inputs, pooling=pooling, batch_size=batch_size, device=device)
