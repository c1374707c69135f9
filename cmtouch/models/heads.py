"""The one MLP of the objectives' heads and the few-shot classifier: Linear/ReLU per hidden size, then Linear.

The layers keep PyTorch's construction-time init (their draws from the global
RNG come in construction order); the paper's init (:func:`cmtouch.models.init.paper_init_`)
is applied by the owner: the objective registry over a whole objective, the
few-shot classifier right away. So the layers, their state-dict keys
(``0.weight``, ``2.weight``, …) and every draw are those each owner made before.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """``Linear(in_dim, hidden[0])``, ReLU, …, ``Linear(hidden[-1], out_dim)`` (no hidden: one Linear)."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)
