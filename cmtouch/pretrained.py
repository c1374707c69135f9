"""Released touch encoders: export a run's touch encoder with its model card, and load it in one line.

``load_pretrained("gen")`` returns the frozen CM-GEN touch encoder of the
scaling study (``figures/scaling/pretrained/gen.pt``, its card beside it as
``gen.md``) as one module ``[B, T, 63] raw touch → [B, T, 128]`` with its
input standardisation inside; pool it over steps (mean) for episode features,
as the study does (``cmtouch.evaluate.features.extract_features``). The file
holds tensors and plain values only and is read with ``weights_only=True``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from cmtouch.files import atomic_writer
from cmtouch.paths import figures_dir

if TYPE_CHECKING:
    from cmtouch.models.touch import Normalizer

FORMAT = "cmtouch.touch_encoder/1"
#: Fields of the pretraining config a released encoder records (what it is, how it was made).
_RECORDED = ("objective", "steps", "seed", "batch_size", "seq_len", "vision_steps", "precision", "shuffled_pairs",
             "touch_hidden", "touch_keys", "latent_dim")


def released_path(name: str, preset: str = "scaling") -> Path:
    """Where the released encoder ``name`` (an objective, paper spellings accepted) of ``preset`` lives."""
    from cmtouch.objectives.registry import canonical_name

    return figures_dir(preset) / "pretrained" / f"{canonical_name(name)}.pt"


def export_touch_encoder(checkpoint: str | os.PathLike[str], out: str | os.PathLike[str], *,
                         data: dict[str, Any] | None = None) -> Path:
    """Writes the touch encoder of a pretraining checkpoint (weights, normaliser, recipe) to ``out``, atomically."""
    from cmtouch.train import load_checkpoint

    ckpt = load_checkpoint(checkpoint)
    touch = {k.removeprefix("touch."): v.detach().cpu().clone() for k, v in ckpt["model"].items() if k.startswith("touch.")}
    if not touch:
        raise ValueError(f"{checkpoint}: no touch encoder weights in this checkpoint")
    record = {
        "format": FORMAT,
        "config": {k: ckpt["config"][k] for k in _RECORDED if k in ckpt["config"]},
        "step": int(ckpt.get("step", ckpt["config"]["steps"])),
        "normalizer": {k: torch.as_tensor(v).clone() for k, v in ckpt["normalizer"].items()},
        "touch": touch,
        "data": dict(data or {}),
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_writer(out) as f:
        torch.save(record, f)
    return out


def read_released(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The released record at ``path`` (format-checked; tensors only, ``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no released encoder at {path} (run `make reproduce PRESET=scaling` to make it)")
    try:
        record = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"{path}: not a readable released encoder ({type(e).__name__}: {e})") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file")
    return record


def load_pretrained(name: str = "gen", preset: str = "scaling", path: str | os.PathLike[str] | None = None) -> nn.Module:
    """The released touch encoder ``name`` as one frozen module: raw touch ``[B, T, 63]`` → latents ``[B, T, 128]``.

    Args:
      name: ``gen`` or ``cmc`` (paper spellings accepted), the encoders the scaling study releases.
      preset: whose ``figures/<preset>/pretrained/`` to read.
      path: a released file instead of ``name`` / ``preset``.
    """
    normalizer, encoder = released_parts(read_released(path if path is not None else released_path(name, preset)))
    module = nn.Sequential(normalizer, encoder).eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


def released_parts(record: dict[str, Any]) -> tuple[Normalizer, nn.Module]:
    """A released record's input normaliser and touch encoder (``TouchEncoder`` on standardised inputs)."""
    from cmtouch.models.touch import Normalizer, TouchEncoder

    normalizer = Normalizer(record["normalizer"]["mean"], record["normalizer"]["std"])
    encoder = TouchEncoder(normalizer.dim, tuple(record["config"]["touch_hidden"]))
    encoder.load_state_dict(record["touch"])
    return normalizer, encoder
