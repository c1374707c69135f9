"""Method names of the few-shot results: the baselines, released encoders, variants and their families.

Methods: the seven objectives (``l3 cmdc tcn cmc cpc cpc_h gen``) on frozen
features of their pretrained checkpoints, and the baselines (:data:`BASELINES`)
``raw`` (mean and max over time of the inputs), ``scratch`` (encoder + MLP from
random init on the few-shot labels) and ``random`` (reported as
``random-frozen``); optionally ``<objective>+finetune``, ``<objective>+linear``
and ``<objective>+knn``; feature variants ``<method>@<pooling>``, the source
statistics' variant ``<method>~src`` (``cmtouch.evaluate.run``) and released
encoders ``released-<objective>``.
"""

from __future__ import annotations

from collections.abc import Sequence

BASELINES: tuple[str, ...] = ("raw", "scratch", "random")
BASELINES_WITHOUT_PRETRAINING = ("raw", "scratch")  # their results do not depend on a pretraining seed
RELEASED = "released-"  # prefix of a released encoder (``released-gen``: cmtouch.load_pretrained("gen"))
RANDOM = "random-frozen"  # the random encoder's result name
SOURCE_STATS = "~src"  # suffix of a frozen encoder under the source set's input statistics (``cmtouch.evaluate.run``)


def canonical_method(name: str) -> str:
    """A baseline name as is, ``released-<objective>`` canonicalised, else the objective's canonical name.

    Raises:
      ValueError: neither a baseline, a released encoder nor an objective (lists the valid names).
    """
    if name in BASELINES:
        return name
    from cmtouch.objectives.registry import UnknownObjectiveError, canonical_name

    released = name.startswith(RELEASED)
    try:
        objective = canonical_name(name.removeprefix(RELEASED))
    except UnknownObjectiveError as e:
        raise ValueError(f"{e}; baselines: {', '.join(BASELINES)}; released encoders: {RELEASED}<objective>; "
                         "or 'all'") from None
    return RELEASED + objective if released else objective


def released_methods(names: str | Sequence[str]) -> list[str]:
    """``released-<objective>`` method names of released encoders: a list, or one comma-separated string (``"gen,cmc"``)."""
    items = names.split(",") if isinstance(names, str) else list(names)
    return [canonical_method(RELEASED + str(n).strip().removeprefix(RELEASED)) for n in items if str(n).strip()]


def without_pretraining(method: str) -> bool:
    """Whether a result row is independent of the preset's pretraining seed (raw, scratch, a released encoder)."""
    family_ = family(method)
    return family_ in BASELINES_WITHOUT_PRETRAINING or family_.startswith(RELEASED)


def family(method: str) -> str:
    """``cmc@mean`` → ``cmc``, ``raw@last`` → ``raw``, ``cmc+linear`` → ``cmc+linear``."""
    return method.split("@", 1)[0]


def variant_name(method: str, pooling: str, headline: str) -> str:
    """A method's name under a feature variant: plain for the headline feature, ``<method>@<pooling>`` otherwise."""
    return method if pooling == headline else f"{method}@{pooling}"
