"""Linear probe and kNN on frozen episode features.

* ``linear_probe``: multinomial logistic regression with L2 penalty, on
  features standardised with the training statistics. Backend
  ``"sklearn"`` uses ``sklearn.linear_model.LogisticRegression`` (lbfgs);
  ``"torch"`` minimises the same objective (``C · Σ CE + ½‖W‖²``, bias
  unpenalised) with full-batch L-BFGS, so the two agree up to solver
  tolerance. ``"auto"`` picks sklearn when it is installed.
* ``knn``: cosine similarity, majority vote among the k nearest training
  episodes; ties broken by the summed similarity, then the lowest class id.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import warnings

import numpy as np
import torch

from cmtouch.evaluate.fewshot import FrozenTask


@dataclasses.dataclass(frozen=True)
class ProbeResult:
    """Outcome of a probe.

    Attributes:
      accuracy: fraction of test episodes classified correctly.
      predictions: predicted class per test episode.
      backend: implementation used ("sklearn", "torch" or "knn").
    """

    accuracy: float
    predictions: np.ndarray
    backend: str


def _check(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray) -> None:
    if train_x.ndim != 2 or test_x.ndim != 2 or train_x.shape[1] != test_x.shape[1]:
        raise ValueError(f"features must be [N, F] with equal F, got {train_x.shape} and {test_x.shape}")
    if train_x.shape[0] != train_y.shape[0] or test_x.shape[0] != test_y.shape[0]:
        raise ValueError("features and labels differ in length")
    if train_x.shape[0] == 0 or test_x.shape[0] == 0:
        raise ValueError("empty train or test set")
    if not (np.all(np.isfinite(train_x)) and np.all(np.isfinite(test_x))):
        raise ValueError("non-finite features")


def sklearn_available() -> bool:
    """Whether scikit-learn can be imported."""
    return importlib.util.find_spec("sklearn") is not None


def _standardize(train_x: np.ndarray, test_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = train_x.mean(axis=0)
    std = train_x.std(axis=0)
    std = np.where(std > 1e-6, std, 1.0)
    return (train_x - mean) / std, (test_x - mean) / std


def _torch_logreg(x: np.ndarray, y: np.ndarray, n_classes: int, c: float, max_iter: int) -> tuple[np.ndarray, np.ndarray]:
    """Minimises ``C · Σ_i CE_i + ½‖W‖²`` (sklearn's objective) with L-BFGS."""
    xt = torch.as_tensor(x, dtype=torch.float64)
    yt = torch.as_tensor(y, dtype=torch.long)
    w = torch.zeros(x.shape[1], n_classes, dtype=torch.float64, requires_grad=True)
    b = torch.zeros(n_classes, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], lr=1.0, max_iter=max_iter, tolerance_grad=1e-10, tolerance_change=1e-12,
                            history_size=50, line_search_fn="strong_wolfe")
    n = x.shape[0]

    def closure() -> torch.Tensor:
        opt.zero_grad()
        # Divided by C·n so the scale is O(1) for the line search; same minimiser.
        loss = torch.nn.functional.cross_entropy(xt @ w + b, yt, reduction="sum") / n + 0.5 * (w * w).sum() / (c * n)
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach().numpy(), b.detach().numpy()


def linear_probe(task: FrozenTask, *, c: float = 1.0, max_iter: int = 500, backend: str = "auto") -> ProbeResult:
    """Multinomial logistic regression on standardised frozen features.

    Args:
      task: ``[n, F]`` training and ``[m, F]`` test features, their labels in
        ``[0, n_classes)`` and the class count (the output has one column per
        class even if a class is absent from the training data).
      c: inverse L2 strength (sklearn's ``C``).
      max_iter: solver iterations.
      backend: "auto", "sklearn" or "torch".

    Returns:
      The ``ProbeResult``.

    Raises:
      ValueError: bad shapes, or backend "sklearn" without scikit-learn.
    """
    n_classes = task.n_classes
    train_x, test_x = np.asarray(task.train_x, dtype=np.float64), np.asarray(task.test_x, dtype=np.float64)
    train_y, test_y = np.asarray(task.train_y, dtype=np.int64), np.asarray(task.test_y, dtype=np.int64)
    _check(train_x, train_y, test_x, test_y)
    if backend not in ("auto", "sklearn", "torch"):
        raise ValueError(f"unknown backend {backend!r}; valid: auto, sklearn, torch")
    if c <= 0:
        raise ValueError(f"c must be > 0, got {c}")
    xtr, xte = _standardize(train_x, test_x)
    use = ("sklearn" if sklearn_available() else "torch") if backend == "auto" else backend
    if np.unique(train_y).size < 2:
        # A single training class: logistic regression is degenerate; predict it.
        preds = np.full(test_y.shape, train_y[0])
        return ProbeResult(float(np.mean(preds == test_y)), preds, use)
    preds = _sklearn_logreg(xtr, train_y, xte, c, max_iter) if use == "sklearn" else _torch_predict(
        xtr, train_y, xte, n_classes, c, max_iter)
    return ProbeResult(float(np.mean(preds == test_y)), preds, use)


def _sklearn_logreg(xtr: np.ndarray, train_y: np.ndarray, xte: np.ndarray, c: float, max_iter: int) -> np.ndarray:
    """scikit-learn's multinomial logistic regression: the predicted classes of ``xte``."""
    if not sklearn_available():
        raise ValueError("backend 'sklearn' requested but scikit-learn is not installed")
    from sklearn.linear_model import LogisticRegression

    clf = LogisticRegression(C=c, max_iter=max_iter)
    with warnings.catch_warnings():
        # At 1–2 shots every class has ~one sample: sklearn's note about it says nothing here.
        warnings.filterwarnings("ignore", message="The number of unique classes is greater than 50%")
        clf.fit(xtr, train_y)
    return clf.predict(xte).astype(np.int64)


def _torch_predict(xtr: np.ndarray, train_y: np.ndarray, xte: np.ndarray, n_classes: int, c: float,
                   max_iter: int) -> np.ndarray:
    """The torch logistic regression's predicted classes of ``xte``."""
    w, b = _torch_logreg(xtr, train_y, n_classes, c, max_iter)
    scores = xte @ w + b
    # Classes never seen in training get no probability mass in sklearn; match that.
    absent = np.setdiff1d(np.arange(n_classes), np.unique(train_y))
    scores[:, absent] = -np.inf
    return scores.argmax(axis=1).astype(np.int64)


def knn(task: FrozenTask, *, k: int = 5, batch_size: int = 1024) -> ProbeResult:
    """k-nearest-neighbour classification by cosine similarity.

    Args:
      task: ``[n, F]`` training and ``[m, F]`` test features, their labels in
        ``[0, n_classes)`` and the class count.
      k: neighbours (capped at n).
      batch_size: test rows per similarity block.

    Returns:
      The ``ProbeResult`` (backend "knn").
    """
    n_classes = task.n_classes
    train_x, test_x = np.asarray(task.train_x, dtype=np.float64), np.asarray(task.test_x, dtype=np.float64)
    train_y, test_y = np.asarray(task.train_y, dtype=np.int64), np.asarray(task.test_y, dtype=np.int64)
    _check(train_x, train_y, test_x, test_y)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    k = min(k, train_x.shape[0])

    def unit(a: np.ndarray) -> np.ndarray:
        norm = np.linalg.norm(a, axis=1, keepdims=True)
        return a / np.where(norm > 1e-12, norm, 1.0)

    tr, te = unit(train_x), unit(test_x)
    preds = np.empty(te.shape[0], dtype=np.int64)
    for start in range(0, te.shape[0], batch_size):
        sim = te[start : start + batch_size] @ tr.T
        # Stable sort on −sim: equal similarities keep training order (deterministic).
        nn_idx = np.argsort(-sim, axis=1, kind="stable")[:, :k]
        nn_sim = np.take_along_axis(sim, nn_idx, axis=1)
        labels = train_y[nn_idx]
        votes = np.zeros((labels.shape[0], n_classes))
        weight = np.zeros((labels.shape[0], n_classes))
        rows = np.repeat(np.arange(labels.shape[0]), k)
        np.add.at(votes, (rows, labels.ravel()), 1.0)
        np.add.at(weight, (rows, labels.ravel()), nn_sim.ravel())
        # Votes dominate; summed similarity (< k ≤ 1 vote apart after scaling) breaks ties.
        score = votes * (2.0 * k + 1.0) + weight
        preds[start : start + batch_size] = score.argmax(axis=1)
    return ProbeResult(float(np.mean(preds == test_y)), preds, "knn")
