"""Objective names → modules, learning rates and config checks: one entry per objective.

Canonical names: l3, cmdc, tcn, cmc, cpc, cpc_h, gen. The paper's spellings
("L3-net", "CM-CPC-H", "CM-GEN", …) are accepted, case-insensitively, with
'-', '_', ' ' and '^' ignored. Every other table here (``OBJECTIVES``,
``PAPER_NAMES``, ``LEARNING_RATES``, the accepted spellings) is derived from
``SPECS``, so adding an objective is one entry.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from cmtouch.models.decoder import PAPER_CHANNELS as DECODER_CHANNELS
from cmtouch.models.init import paper_init_
from cmtouch.objectives.base import Objective, RunShape
from cmtouch.objectives.cmc import CMC
from cmtouch.objectives.cmdc import CMDC
from cmtouch.objectives.cpc import CPC, CPC_H_OFFSETS, CPC_OFFSETS
from cmtouch.objectives.gen import GEN
from cmtouch.objectives.l3 import L3
from cmtouch.objectives.tcn import TCN


@dataclass(frozen=True)
class Sizes:
    """What a builder may size an objective's heads by (``get_objective``'s arguments)."""

    latent_dim: int
    head_hidden: int
    decoder_channels: Sequence[int]
    channels_last: bool


@dataclass(frozen=True)
class ObjectiveSpec:
    """One objective: its names, its Adam learning rate (paper §3.2), its class and how to build it.

    Attributes:
      name: canonical name (``Objective.name`` of what ``build`` returns).
      paper_name: the paper's spelling, used in tables and figures.
      learning_rate: Adam's rate in the paper (1e-3 for CM-GEN, 1e-4 for the others).
      cls: the module class; its ``config_problems`` checks a run's config.
      build: heads sized by ``Sizes`` → the module (before ``paper_init_``).
    """

    name: str
    paper_name: str
    learning_rate: float
    cls: type[Objective]
    build: Callable[[Sizes], Objective]

    @property
    def aliases(self) -> tuple[str, ...]:
        """The normalised spellings that name this objective: its canonical and its paper name."""
        return tuple(dict.fromkeys((_key(self.name), _key(self.paper_name))))


SPECS: tuple[ObjectiveSpec, ...] = (
    ObjectiveSpec("l3", "L3-net", 1e-4, L3, lambda s: L3(s.latent_dim, s.head_hidden)),
    ObjectiveSpec("cmdc", "CMDC", 1e-4, CMDC, lambda s: CMDC(s.latent_dim, s.head_hidden)),
    ObjectiveSpec("tcn", "TCN", 1e-4, TCN, lambda s: TCN()),
    ObjectiveSpec("cmc", "CMC", 1e-4, CMC, lambda s: CMC()),
    ObjectiveSpec("cpc", "CM-CPC", 1e-4, CPC, lambda s: CPC(s.latent_dim, CPC_OFFSETS, name="cpc")),
    ObjectiveSpec("cpc_h", "CM-CPC-H", 1e-4, CPC, lambda s: CPC(s.latent_dim, CPC_H_OFFSETS, name="cpc_h")),
    ObjectiveSpec("gen", "CM-GEN", 1e-3, GEN, lambda s: GEN(s.latent_dim, s.decoder_channels, channels_last=s.channels_last)),
)


def _key(name: str) -> str:
    """A spelling normalised for lookup: lower case, without '-', '_', ' ' and '^'."""
    return "".join(ch for ch in str(name).lower() if ch not in "-_ ^")


_BY_NAME: dict[str, ObjectiveSpec] = {spec.name: spec for spec in SPECS}
_ALIASES: dict[str, str] = {alias: spec.name for spec in SPECS for alias in spec.aliases}
OBJECTIVES: tuple[str, ...] = tuple(_BY_NAME)
PAPER_NAMES: dict[str, str] = {spec.name: spec.paper_name for spec in SPECS}
LEARNING_RATES: dict[str, float] = {spec.name: spec.learning_rate for spec in SPECS}


class UnknownObjectiveError(ValueError):
    """Raised for a name that is no objective; the message lists the valid ones."""


def canonical_name(name: str) -> str:
    """Maps any accepted spelling to the canonical name.

    Args:
      name: e.g. "CM-CPC-H", "l3-net", "cpc_h".

    Returns:
      One of ``OBJECTIVES``.

    Raises:
      UnknownObjectiveError: the name matches no objective.
    """
    key = _key(name)
    if key not in _ALIASES:
        valid = ", ".join(f"{c} ({PAPER_NAMES[c]})" for c in OBJECTIVES)
        raise UnknownObjectiveError(f"unknown objective {name!r}; valid: {valid}")
    return _ALIASES[key]


def spec(name: str) -> ObjectiveSpec:
    """The registry entry of an objective (any accepted spelling)."""
    return _BY_NAME[canonical_name(name)]


def learning_rate(name: str) -> float:
    """The paper's Adam learning rate for an objective."""
    return spec(name).learning_rate


def config_problems(name: str, config: RunShape) -> list[str]:
    """What in a run's config the objective cannot train with (one message each; empty when it can).

    A trainer's config validation calls this with itself (``PretrainConfig``
    has ``k``, ``image_size`` and ``decoder_channels``), so checks that only
    one objective needs live beside that objective.
    """
    return spec(name).cls.config_problems(config)


def get_objective(
    name: str,
    latent_dim: int = 128,
    head_hidden: int = 256,
    decoder_channels: Sequence[int] = DECODER_CHANNELS,
    channels_last: bool = True,
) -> Objective:
    """Builds an objective with its heads.

    Args:
      name: any accepted spelling.
      latent_dim: size of the vision/touch latents (128).
      head_hidden: MLP width of the L3/CMDC heads (256).
      decoder_channels: CM-GEN decoder widths.
      channels_last: CM-GEN decoder memory format.

    Returns:
      The objective module (``.name`` is canonical).
    """
    objective = spec(name).build(Sizes(latent_dim, head_hidden, tuple(decoder_channels), channels_last))
    paper_init_(objective)  # heads, predictors, decoder: the one init of cmtouch.models.init
    return objective
