"""Objective names → modules and learning rates.

Canonical names: l3, cmdc, tcn, cmc, cpc, cpc_h, gen. The paper's spellings
("L3-net", "CM-CPC-H", "CM-GEN", …) are accepted, case-insensitively, with
'-', '_', ' ' and '^' ignored.
"""

from __future__ import annotations

from collections.abc import Sequence

from cmtouch.models.decoder import PAPER_CHANNELS as DECODER_CHANNELS
from cmtouch.models.init import paper_init_
from cmtouch.objectives.base import Objective
from cmtouch.objectives.cmc import CMC
from cmtouch.objectives.cmdc import CMDC
from cmtouch.objectives.cpc import CPC, CPC_H_OFFSETS, CPC_OFFSETS
from cmtouch.objectives.gen import GEN
from cmtouch.objectives.l3 import L3
from cmtouch.objectives.tcn import TCN

OBJECTIVES: tuple[str, ...] = ("l3", "cmdc", "tcn", "cmc", "cpc", "cpc_h", "gen")
PAPER_NAMES: dict[str, str] = {
    "l3": "L3-net", "cmdc": "CMDC", "tcn": "TCN", "cmc": "CMC",
    "cpc": "CM-CPC", "cpc_h": "CM-CPC-H", "gen": "CM-GEN",
}
# Paper §3.2: Adam, 1e-3 for CM-GEN, 1e-4 for the others.
LEARNING_RATES: dict[str, float] = {name: (1e-3 if name == "gen" else 1e-4) for name in OBJECTIVES}

_ALIASES: dict[str, str] = {
    "l3": "l3", "l3net": "l3",
    "cmdc": "cmdc",
    "tcn": "tcn",
    "cmc": "cmc",
    "cpc": "cpc", "cmcpc": "cpc",
    "cpch": "cpc_h", "cmcpch": "cpc_h",
    "gen": "gen", "cmgen": "gen",
}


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
    key = "".join(ch for ch in str(name).lower() if ch not in "-_ ^")
    if key not in _ALIASES:
        valid = ", ".join(f"{c} ({PAPER_NAMES[c]})" for c in OBJECTIVES)
        raise UnknownObjectiveError(f"unknown objective {name!r}; valid: {valid}")
    return _ALIASES[key]


def learning_rate(name: str) -> float:
    """The paper's Adam learning rate for an objective."""
    return LEARNING_RATES[canonical_name(name)]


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
    c = canonical_name(name)
    objective: Objective
    if c == "l3":
        objective = L3(latent_dim, head_hidden)
    elif c == "cmdc":
        objective = CMDC(latent_dim, head_hidden)
    elif c == "tcn":
        objective = TCN()
    elif c == "cmc":
        objective = CMC()
    elif c == "cpc":
        objective = CPC(latent_dim, CPC_OFFSETS, name="cpc")
    elif c == "cpc_h":
        objective = CPC(latent_dim, CPC_H_OFFSETS, name="cpc_h")
    else:
        objective = GEN(latent_dim, decoder_channels, channels_last=channels_last)
    paper_init_(objective)  # heads, predictors, decoder: the one init of cmtouch.models.init
    return objective
