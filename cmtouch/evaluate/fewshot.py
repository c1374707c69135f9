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

import copy
import dataclasses
import hashlib
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import torch
from torch import nn

from cmtouch.evaluate.features import POOLINGS, extract_features, pool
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


class Standardize(nn.Module):
    """Fixed affine standardisation ``(x − mean) / std`` (buffers, not trained)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("mean", mean.detach().clone().float())
        self.register_buffer("std", std.detach().clone().float())

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        return (x - self.mean) / self.std

    @classmethod
    def fit(cls, x: torch.Tensor, enabled: bool = True) -> Standardize:
        """Statistics of ``x`` [N, F]; identity when disabled; zero std → 1."""
        if not enabled:
            return cls(torch.zeros(x.shape[1]), torch.ones(x.shape[1]))
        mean = x.mean(dim=0)
        std = x.std(dim=0, unbiased=False)
        std = torch.where(std > 1e-6, std, torch.ones_like(std))
        return cls(mean, std)


def mlp_classifier(in_dim: int, n_classes: int, hidden: tuple[int, ...] = (256, 256)) -> nn.Sequential:
    """The few-shot MLP: Linear/ReLU per hidden size, then Linear to ``n_classes``."""
    if in_dim < 1 or n_classes < 2:
        raise ValueError(f"need in_dim >= 1 and n_classes >= 2, got {in_dim}, {n_classes}")
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, n_classes))
    return paper_init_(nn.Sequential(*layers))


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


def _check_xy(x: np.ndarray, y: np.ndarray, n_classes: int, name: str) -> None:
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"{name}: {x.shape[0]} inputs but {y.shape[0]} labels")
    if x.shape[0] == 0:
        raise ValueError(f"{name}: no episodes")
    if y.ndim != 1 or (y.size and (y.min() < 0 or y.max() >= n_classes)):
        raise ValueError(f"{name}: labels must be 1-d in [0, {n_classes}), got range [{y.min()}, {y.max()}]")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: non-finite inputs")


def validation_split(y: np.ndarray, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
    """Stratified carve of a validation part from the training labels.

    Args:
      y: training labels.
      val_fraction: share of each class held out.
      rng: randomness of the carve.

    Returns:
      (train indices, val indices), or ``None`` when some class would get no
      validation episode or no training episode (then: fixed steps).
    """
    train_idx, val_idx = [], []
    for c in np.unique(y):
        idx = np.flatnonzero(y == c)
        n_val = int(np.floor(idx.size * val_fraction + 1e-9))
        if n_val < 1 or n_val >= idx.size:
            return None
        perm = rng.permutation(idx)
        val_idx.append(perm[:n_val])
        train_idx.append(perm[n_val:])
    return np.sort(np.concatenate(train_idx)), np.sort(np.concatenate(val_idx))


def _generator(seed: int, device: torch.device) -> torch.Generator:
    """The minibatch generator of a fit, on the fit's device (on the CPU: today's stream exactly)."""
    return torch.Generator(device=device).manual_seed(seed)


def _batches(n: int, batch_size: int | None, steps: int, gen: torch.Generator) -> Iterator[torch.Tensor | None]:
    """Yields ``None`` (the full range: no gather needed) or reshuffled minibatch indices.

    The indices are drawn on the generator's device, so a fit on a GPU gathers
    without a host copy each step; on the CPU the draws are the same stream as
    a CPU ``torch.randperm`` with that generator.
    """
    if batch_size is None or batch_size >= n:
        for _ in range(steps):
            yield None
        return
    perm = torch.randperm(n, generator=gen, device=gen.device)
    pos = 0
    for _ in range(steps):
        if pos + batch_size > n:
            perm = torch.randperm(n, generator=gen, device=gen.device)
            pos = 0
        yield perm[pos : pos + batch_size]
        pos += batch_size


@torch.no_grad()
def _predict_logits(model: nn.Module, x: torch.Tensor, batch: int) -> torch.Tensor:
    model.eval()
    out = torch.cat([model(x[i : i + batch]) for i in range(0, x.shape[0], batch)])
    model.train()
    return out


def _fit(
    model: nn.Module,
    x: torch.Tensor,
    y: torch.Tensor,
    *,
    steps: int,
    batch_size: int | None,
    lr: float,
    gen: torch.Generator,
    val: tuple[torch.Tensor, torch.Tensor] | None,
    eval_every: int,
    patience: int,
    eval_batch: int,
) -> int:
    """Adam on cross-entropy; returns the step count to keep.

    Without ``val`` trains exactly ``steps``; with ``val`` checks the
    validation loss every ``eval_every`` steps, keeps the best state (loaded
    back into ``model``) and stops after ``patience`` checks without improvement.
    """
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
    loss_fn = nn.CrossEntropyLoss()
    best_loss, best_step, best_state, bad = float("inf"), steps, None, 0
    model.train()
    for step, idx in enumerate(_batches(x.shape[0], batch_size, steps, gen), start=1):
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(model(x), y) if idx is None else loss_fn(model(x[idx]), y[idx])
        loss.backward()
        opt.step()
        if val is not None and (step % eval_every == 0 or step == steps):
            vloss = float(loss_fn(_predict_logits(model, val[0], eval_batch), val[1]))
            if vloss < best_loss - 1e-6:
                best_loss, best_step, bad = vloss, step, 0
                best_state = copy.deepcopy(model.state_dict())
            else:
                bad += 1
                if bad >= patience:
                    break
    if val is not None and best_state is not None:
        model.load_state_dict(best_state)
        return best_step
    return steps


def _run(
    build: Callable[[torch.Tensor], nn.Module],
    train_x: np.ndarray,
    train_y: np.ndarray,
    test_x: np.ndarray,
    test_y: np.ndarray,
    *,
    steps: int,
    batch_size: int | None,
    config: FewShotConfig,
    seed: int,
) -> FewShotResult:
    """Shared driver: seeded init, optional early stopping + refit, test accuracy.

    ``build(x_fit)`` must return a fresh model (its random init drawn from the
    global torch RNG, which is seeded here inside ``fork_rng``); ``x_fit`` is
    the training input used for its standardisation statistics.
    """
    configure_cpu(config.num_threads)
    dev = torch.device(config.device)
    xt = torch.as_tensor(np.ascontiguousarray(train_x), dtype=torch.float32, device=dev)
    yt = torch.as_tensor(train_y, dtype=torch.long, device=dev)
    xs = torch.as_tensor(np.ascontiguousarray(test_x), dtype=torch.float32, device=dev)
    carve = validation_split(train_y, config.val_fraction, np.random.default_rng(seed)) if config.val_fraction > 0 else None

    def fresh() -> nn.Module:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return build(xt).to(dev)

    common = dict(lr=config.lr, eval_every=config.eval_every, patience=config.patience, eval_batch=config.eval_batch_size)
    if carve is None:
        model = fresh()
        gen = _generator(seed, dev)
        used = _fit(model, xt, yt, steps=steps, batch_size=batch_size, gen=gen, val=None, **common)
        n_train = train_y.size
    else:
        tr, va = (torch.as_tensor(i, device=dev) for i in carve)
        model = fresh()
        gen = _generator(seed, dev)
        used = _fit(model, xt[tr], yt[tr], steps=steps, batch_size=batch_size, gen=gen, val=(xt[va], yt[va]), **common)
        n_train = int(tr.numel())
        if config.refit:
            model = fresh()
            gen = _generator(seed, dev)
            _fit(model, xt, yt, steps=used, batch_size=batch_size, gen=gen, val=None, **common)
            n_train = train_y.size
    preds = _predict_logits(model, xs, config.eval_batch_size).argmax(dim=1).cpu().numpy()
    acc = float(np.mean(preds == test_y))
    return FewShotResult(acc, preds, int(used), carve is not None, int(n_train))


def _check_frozen(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray, n_classes: int) -> None:
    _check_xy(train_x, train_y, n_classes, "few-shot train")
    _check_xy(test_x, test_y, n_classes, "few-shot test")
    if train_x.ndim != 2 or test_x.ndim != 2 or train_x.shape[1] != test_x.shape[1]:
        raise ValueError(f"features must be [N, F] with equal F, got {train_x.shape} and {test_x.shape}")


def _frozen_model(x: torch.Tensor, n_classes: int, config: FewShotConfig) -> nn.Sequential:
    """The frozen-feature classifier: standardisation fitted on ``x``, then the MLP (init from the global RNG)."""
    return nn.Sequential(Standardize.fit(x, config.standardize), mlp_classifier(x.shape[1], n_classes, config.hidden))


def fewshot_frozen(
    train_x: np.ndarray,
    train_y: np.ndarray,
    test_x: np.ndarray,
    test_y: np.ndarray,
    n_classes: int,
    *,
    config: FewShotConfig = FewShotConfig(),
    seed: int = 0,
) -> FewShotResult:
    """MLP on frozen episode features (the main tables' recipe).

    Args:
      train_x: ``[n, F]`` features of the few-shot training episodes.
      train_y: ``[n]`` labels in ``[0, n_classes)``.
      test_x: ``[m, F]`` features of the test episodes.
      test_y: ``[m]`` labels.
      n_classes: c.
      config: recipe.
      seed: classifier init / minibatch / validation-carve seed.

    Returns:
      The ``FewShotResult``.
    """
    train_x, test_x = np.asarray(train_x), np.asarray(test_x)
    train_y, test_y = np.asarray(train_y, dtype=np.int64), np.asarray(test_y, dtype=np.int64)
    _check_frozen(train_x, train_y, test_x, test_y, n_classes)

    def build(x: torch.Tensor) -> nn.Module:
        return _frozen_model(x, n_classes, config)

    return _run(build, train_x, train_y, test_x, test_y, steps=config.steps, batch_size=config.batch_size, config=config, seed=seed)


# ----------------------------------------------------------------------------- many frozen-feature fits at once


@dataclasses.dataclass(frozen=True)
class FrozenTask:
    """The inputs of one ``fewshot_frozen`` call (see there), for ``fewshot_frozen_many``."""

    train_x: np.ndarray
    train_y: np.ndarray
    test_x: np.ndarray
    test_y: np.ndarray
    n_classes: int
    seed: int = 0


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


@dataclasses.dataclass
class _Job:
    """One fit of ``_fit``'s contract: a fresh model, its data, its step budget, its generator and validation."""

    model: nn.Sequential
    x: torch.Tensor
    y: torch.Tensor
    steps: int
    gen: torch.Generator
    val: tuple[torch.Tensor, torch.Tensor] | None
    used: int = 0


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
        return [fewshot_frozen(t.train_x, t.train_y, t.test_x, t.test_y, t.n_classes, config=config, seed=t.seed)
                for t in tasks]
    configure_cpu(config.num_threads)
    dev = torch.device(config.device)
    prepared = [_prepare(t, config, dev) for t in tasks]
    fit_kw = dict(batch_size=config.batch_size, lr=config.lr, eval_every=config.eval_every, patience=config.patience,
                  eval_batch=config.eval_batch_size, group=config.fit_group)
    # Phase 1: the validation fits (they choose the step counts); phase 2: every final fit.
    val_jobs = {i: _Job(p.fresh(), p.x[p.tr], p.y[p.tr], config.steps, _generator(p.seed, dev), (p.x[p.va], p.y[p.va]))
                for i, p in enumerate(prepared) if p.tr is not None}
    _fit_many(list(val_jobs.values()), **fit_kw)
    final: dict[int, _Job] = {}
    for i, p in enumerate(prepared):
        if i not in val_jobs:
            final[i] = _Job(p.fresh(), p.x, p.y, config.steps, _generator(p.seed, dev), None)
        elif config.refit:
            final[i] = _Job(p.fresh(), p.x, p.y, val_jobs[i].used, _generator(p.seed, dev), None)
    _fit_many(list(final.values()), **fit_kw)
    out = []
    for i, (t, p) in enumerate(zip(tasks, prepared)):
        model = final[i].model if i in final else val_jobs[i].model
        used = val_jobs[i].used if i in val_jobs else final[i].used
        n_train = int(t.train_y.size)
        if i in val_jobs and i not in final:  # no refit: the validation fit's training part
            assert p.tr is not None
            n_train = int(p.tr.numel())
        preds = _predict_logits(model, p.xs, config.eval_batch_size).argmax(dim=1).cpu().numpy()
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


def _fit_many(jobs: list[_Job], *, batch_size: int | None, lr: float, eval_every: int, patience: int, eval_batch: int,
              group: int) -> None:
    """Runs every job (``job.used`` and the job's model set as ``_fit`` would), ``group`` alike at a time.

    Jobs are alike when their models have the same layer shapes and their
    minibatches the same size; a group of one is ``_fit`` itself.
    """
    common = dict(lr=lr, eval_every=eval_every, patience=patience, eval_batch=eval_batch)
    by_shape: dict[tuple, list[_Job]] = {}
    for job in jobs:
        n = int(job.x.shape[0])
        eff = n if batch_size is None or batch_size >= n else batch_size
        shapes = tuple(tuple(p.shape) for p in job.model.parameters())
        by_shape.setdefault((eff, shapes), []).append(job)
    for alike in by_shape.values():
        alike.sort(key=lambda j: j.steps)  # members that stop together leave the group together
        n_groups = -(-len(alike) // group)
        for chunk in np.array_split(np.arange(len(alike)), n_groups):
            members = [alike[i] for i in chunk]
            if len(members) == 1:
                j = members[0]
                j.used = _fit(j.model, j.x, j.y, steps=j.steps, batch_size=batch_size, gen=j.gen, val=j.val, **common)
            else:
                _fit_group(members, batch_size=batch_size, **common)


@dataclasses.dataclass
class _Track:
    """A group member's early-stopping record, as ``_fit`` keeps it."""

    best_step: int
    best_loss: float = float("inf")
    best_state: dict[str, torch.Tensor] | None = None
    bad: int = 0


def _mlp_layers(model: nn.Sequential) -> tuple[Standardize, list[nn.Linear]]:
    """The standardisation and the linear layers of a ``fewshot_frozen`` model (ReLU between the linears)."""
    norm, mlp = model[0], model[1]
    assert isinstance(norm, Standardize) and isinstance(mlp, nn.Sequential)
    return norm, [m for m in mlp if isinstance(m, nn.Linear)]


def _fit_group(jobs: list[_Job], *, batch_size: int | None, lr: float, eval_every: int, patience: int,
               eval_batch: int) -> None:
    """``_fit`` of each job, all trained at once: stacked weights, ``baddbmm``, one Adam.

    Adam is elementwise and the summed loss gives each model its own
    gradient, so a member's update depends on nothing but its own data. Each
    member draws its minibatches from its own generator exactly as ``_fit``;
    its validation losses are computed on its own module, as ``_fit`` does;
    when it reaches its step count or its patience, its weights (or its best
    state) are written back to its module and it leaves the stack, its Adam
    state carried over for the others.
    """
    loss_fn = nn.CrossEntropyLoss()
    dev = jobs[0].x.device
    layers = [_mlp_layers(j.model) for j in jobs]
    n_max = max(int(j.x.shape[0]) for j in jobs)
    xpad = torch.zeros(len(jobs), n_max, jobs[0].x.shape[1], device=dev)
    ypad = torch.zeros(len(jobs), n_max, dtype=torch.long, device=dev)
    with torch.no_grad():
        for m, (j, (norm, _)) in enumerate(zip(jobs, layers)):
            xpad[m, : j.x.shape[0]] = norm(j.x)  # elementwise: equal to standardising each gathered minibatch
            ypad[m, : j.y.shape[0]] = j.y
    params: list[torch.Tensor] = []
    for li in range(len(layers[0][1])):
        params.append(nn.Parameter(torch.stack([lin[li].weight.detach() for _, lin in layers])))
        params.append(nn.Parameter(torch.stack([lin[li].bias.detach() for _, lin in layers]).unsqueeze(1)))
    opt = torch.optim.Adam(params, lr=lr)
    batches = [_batches(int(j.x.shape[0]), batch_size, j.steps, j.gen) for j in jobs]
    full = [torch.arange(int(j.x.shape[0]), device=dev) for j in jobs]
    track = [_Track(best_step=j.steps) for j in jobs]
    active = list(range(len(jobs)))
    step = 0
    while active:
        step += 1
        idx = [next(batches[m]) for m in active]
        if all(i is None for i in idx) and len({int(jobs[m].x.shape[0]) for m in active}) == 1:
            xb, yb = xpad[:, : jobs[active[0]].x.shape[0]], ypad[:, : jobs[active[0]].x.shape[0]]
        else:
            rows = torch.stack([full[m] if i is None else i for m, i in zip(active, idx)])
            pick = torch.arange(len(active), device=dev).unsqueeze(1)
            xb, yb = xpad[pick, rows], ypad[pick, rows]
        opt.zero_grad(set_to_none=True)
        h = xb
        for li in range(0, len(params), 2):
            h = torch.baddbmm(params[li + 1], h, params[li].transpose(1, 2))
            if li + 2 < len(params):
                h = torch.relu(h)
        per_model = nn.functional.cross_entropy(h.flatten(0, 1), yb.flatten(), reduction="none").view(yb.shape)
        per_model.mean(dim=1).sum().backward()
        opt.step()
        done = []
        for pos, m in enumerate(active):
            job, t = jobs[m], track[m]
            stop = step == job.steps
            if job.val is not None and (step % eval_every == 0 or step == job.steps):
                _write_back(layers[m][1], params, pos)
                vloss = float(loss_fn(_predict_logits(job.model, job.val[0], eval_batch), job.val[1]))
                if vloss < t.best_loss - 1e-6:
                    t.best_loss, t.best_step, t.bad = vloss, step, 0
                    t.best_state = copy.deepcopy(job.model.state_dict())
                else:
                    t.bad += 1
                    stop = stop or t.bad >= patience
            if stop:
                done.append(pos)
                if job.val is not None and t.best_state is not None:
                    job.model.load_state_dict(t.best_state)
                    job.used = t.best_step
                else:
                    _write_back(layers[m][1], params, pos)
                    job.used = job.steps
        if done:
            keep = [pos for pos in range(len(active)) if pos not in done]
            active = [active[pos] for pos in keep]
            if active:
                sel = torch.as_tensor(keep, device=dev)
                params, opt = _select(params, opt, sel, lr)
                xpad, ypad = xpad[sel], ypad[sel]


@torch.no_grad()
def _write_back(linears: list[nn.Linear], params: list[torch.Tensor], pos: int) -> None:
    """Copies stack member ``pos``'s weights into its own module's linear layers."""
    for li, lin in enumerate(linears):
        lin.weight.copy_(params[2 * li][pos])
        lin.bias.copy_(params[2 * li + 1][pos, 0])


def _select(params: list[torch.Tensor], opt: torch.optim.Adam, sel: torch.Tensor,
            lr: float) -> tuple[list[torch.Tensor], torch.optim.Adam]:
    """The stack's members ``sel`` as new parameters under a new Adam that carries their moments and step."""
    kept = [nn.Parameter(p.detach()[sel].clone()) for p in params]
    new = torch.optim.Adam(kept, lr=lr)
    for old_p, p in zip(params, kept):
        new.state[p] = {k: (v[sel].clone() if k in ("exp_avg", "exp_avg_sq") else v.clone())
                        for k, v in opt.state[old_p].items()}
    return kept, new


def fewshot_encoder(
    make_encoder: Callable[[], nn.Module],
    train_inputs: np.ndarray,
    train_y: np.ndarray,
    test_inputs: np.ndarray,
    test_y: np.ndarray,
    n_classes: int,
    *,
    config: FewShotConfig = FewShotConfig(),
    seed: int = 0,
) -> FewShotResult:
    """Encoder + MLP trained together on the few-shot labels.

    Scratch baseline: ``make_encoder`` builds a randomly initialised encoder
    (its init is seeded here). Fine-tune variant: ``make_encoder`` returns a
    fresh copy of the pretrained encoder. Steps are capped by
    ``config.encoder_steps``; minibatches of ``config.encoder_batch_size``.

    Args:
      make_encoder: factory of the encoder module ``[B, T, 63] → [B, T, F]``;
        must return a new module each call (it is trained in place).
      train_inputs: ``[n, T, 63]`` touch inputs of the few-shot episodes.
      train_y: ``[n]`` labels.
      test_inputs: ``[m, T, 63]`` touch inputs of the test episodes.
      test_y: ``[m]`` labels.
      n_classes: c.
      config: recipe.
      seed: init / minibatch / validation-carve seed.

    Returns:
      The ``FewShotResult``.
    """
    train_inputs, test_inputs = np.asarray(train_inputs), np.asarray(test_inputs)
    train_y, test_y = np.asarray(train_y, dtype=np.int64), np.asarray(test_y, dtype=np.int64)
    _check_xy(train_inputs, train_y, n_classes, "few-shot train")
    _check_xy(test_inputs, test_y, n_classes, "few-shot test")
    if train_inputs.ndim != 3 or test_inputs.ndim != 3:
        raise ValueError(f"touch inputs must be [N, T, D], got {train_inputs.shape} and {test_inputs.shape}")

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

    return _run(
        build, train_inputs, train_y, test_inputs, test_y,
        steps=config.encoder_steps, batch_size=config.encoder_batch_size, config=config, seed=seed,
    )


def random_encoder_features(
    make_encoder: Callable[[], nn.Module],
    inputs: np.ndarray,
    *,
    seed: int,
    pooling: str = "last",
    batch_size: int = 256,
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
