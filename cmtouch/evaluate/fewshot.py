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
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from cmtouch.evaluate.features import POOLINGS, extract_features, pool
from cmtouch.models.init import paper_init_
from cmtouch.models.runtime import configure_cpu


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


def _batches(n: int, batch_size: int | None, steps: int, gen: torch.Generator):
    """Yields index tensors: the full range, or reshuffled minibatches."""
    if batch_size is None or batch_size >= n:
        full = torch.arange(n)
        for _ in range(steps):
            yield full
        return
    perm = torch.randperm(n, generator=gen)
    pos = 0
    for _ in range(steps):
        if pos + batch_size > n:
            perm = torch.randperm(n, generator=gen)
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
        loss = loss_fn(model(x[idx]), y[idx])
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
        gen = torch.Generator().manual_seed(seed)
        used = _fit(model, xt, yt, steps=steps, batch_size=batch_size, gen=gen, val=None, **common)
        n_train = train_y.size
    else:
        tr, va = (torch.as_tensor(i, device=dev) for i in carve)
        model = fresh()
        gen = torch.Generator().manual_seed(seed)
        used = _fit(model, xt[tr], yt[tr], steps=steps, batch_size=batch_size, gen=gen, val=(xt[va], yt[va]), **common)
        n_train = int(tr.numel())
        if config.refit:
            model = fresh()
            gen = torch.Generator().manual_seed(seed)
            _fit(model, xt, yt, steps=used, batch_size=batch_size, gen=gen, val=None, **common)
            n_train = train_y.size
    preds = _predict_logits(model, xs, config.eval_batch_size).argmax(dim=1).cpu().numpy()
    acc = float(np.mean(preds == test_y))
    return FewShotResult(acc, preds, int(used), carve is not None, int(n_train))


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
    _check_xy(train_x, train_y, n_classes, "few-shot train")
    _check_xy(test_x, test_y, n_classes, "few-shot test")
    if train_x.ndim != 2 or test_x.ndim != 2 or train_x.shape[1] != test_x.shape[1]:
        raise ValueError(f"features must be [N, F] with equal F, got {train_x.shape} and {test_x.shape}")

    def build(x: torch.Tensor) -> nn.Module:
        return nn.Sequential(Standardize.fit(x, config.standardize), mlp_classifier(x.shape[1], n_classes, config.hidden))

    return _run(build, train_x, train_y, test_x, test_y, steps=config.steps, batch_size=config.batch_size, config=config, seed=seed)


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
