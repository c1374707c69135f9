"""Each method's features or encoder recipe on one target pool, under the input rule.

The input rule (one for every encoder: objectives, the random encoder,
scratch, fine-tuning): touch inputs are standardised with the statistics of
the *target* task's label-free training episodes (:func:`target_statistics`);
where source and target differ every frozen encoder is also reported under
the source set's statistics as ``<method>~src``. ``cmtouch.evaluate.run``
says why.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from torch import nn

from cmtouch.evaluate.encoders import SourceEncoder, released_encoder, scratch_factory
from cmtouch.evaluate.episode_pool import EpisodePool
from cmtouch.evaluate.features import FeatureCache, cached_feature_set, raw_features
from cmtouch.evaluate.method_names import RANDOM, RELEASED, SOURCE_STATS, variant_name
from cmtouch.evaluate.tasks import FrozenFeatures, Method, TrainedEncoder
from cmtouch.models.touch import Normalizer


def target_statistics(inputs: np.ndarray) -> Normalizer:
    """The input rule's statistics: per-dimension mean/std over every step of the target's training episodes."""
    return Normalizer.from_arrays(list(np.asarray(inputs)))


@dataclasses.dataclass(frozen=True)
class Inputs:
    """How ``build_methods`` reads one target: its statistics and the variants to add.

    Attributes:
      target_stats: the input rule's statistics (the target task's training episodes).
      source_variant: also report every frozen encoder as ``<method>~src`` under the source statistics.
      poolings: episode features; the first is the headline (plain names), the
        others are named ``<method>@<pooling>`` (and ``raw@last`` joins ``raw``).
      scratch_poolings: poolings scratch trains with (empty: the headline only; it is the costly baseline).
    """

    target_stats: Normalizer
    source_variant: bool
    poolings: tuple[str, ...]
    scratch_poolings: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class MethodOptions:
    """Where features are cached and computed, and which trained variants to add.

    Attributes:
      cache_dir: feature cache (every frozen encoder's features, the random encoder's included).
      device: torch device.
      finetune: add ``<objective>+finetune``.
      probes: add ``<objective>+linear`` and ``<objective>+knn``.
    """

    cache_dir: Path
    device: str
    finetune: bool = False
    probes: bool = False


Encoders = Callable[[str], SourceEncoder]  # objective → its pretrained encoder


def build_methods(names: Sequence[str], pool: EpisodePool, encoders: Encoders | None,
                  random_encoder: Callable[[], SourceEncoder] | None, inputs: Inputs,
                  options: MethodOptions) -> dict[str, Method]:
    """Method name → features / encoder recipe on ``pool``.

    Args:
      names: canonical method names (objectives and baselines).
      pool: the target episodes.
      encoders: objective → its pretrained encoder (pretraining set and seed fixed by the caller).
      random_encoder: the random encoder of that source and seed (``cmtouch.evaluate.encoders``).
      inputs: the input rule's statistics, the variants, the poolings.
      options: the feature cache, the device, the trained variants.
    """
    assert pool.inputs is not None
    headline = inputs.poolings[0]
    methods: dict[str, Method] = {}
    plain = dataclasses.replace(options, probes=False, finetune=False)
    for name in names:
        if name.startswith(RELEASED):  # pretrained elsewhere: its own budget, this task's input rule
            methods.update(_frozen_methods(name, released_encoder(name), pool, inputs, plain))
        elif name == "raw":  # no normaliser: mean and max commute with per-channel affine maps
            methods["raw"] = FrozenFeatures(raw_features(pool.inputs, "mean+max"))
            if len(inputs.poolings) > 1:
                methods["raw@last"] = FrozenFeatures(raw_features(pool.inputs, "last"))
        elif name == "scratch":
            for p in inputs.scratch_poolings or (headline,):
                methods[variant_name("scratch", p, headline)] = TrainedEncoder(scratch_factory(inputs.target_stats), pooling=p)
        else:
            is_random = name == "random"
            enc = _encoder_of(name, encoders, random_encoder)
            methods.update(_frozen_methods(RANDOM if is_random else name, enc, pool, inputs,
                                           plain if is_random else options))
    return methods


def _encoder_of(name: str, encoders: Encoders | None, random_encoder: Callable[[], SourceEncoder] | None) -> SourceEncoder:
    """The encoder behind an objective's name, or the random encoder behind ``random``."""
    if name == "random" and random_encoder is not None:
        return random_encoder()
    if name != "random" and encoders is not None:
        return encoders(name)
    raise ValueError(f"method {name!r} needs pretraining checkpoints")


def _frozen_methods(name: str, enc: SourceEncoder, pool: EpisodePool, inputs: Inputs,
                    options: MethodOptions) -> dict[str, Method]:
    """One frozen encoder's methods: every pooling under the target rule, the headline under the source rule."""
    assert pool.inputs is not None
    headline, budget, cache = inputs.poolings[0], enc.touch_steps, FeatureCache(options.cache_dir, device=options.device)
    module = enc.frozen(inputs.target_stats)
    feats = cached_feature_set(module, pool.inputs, cache, source=enc.label)
    out: dict[str, Method] = {variant_name(name, p, headline): FrozenFeatures(feats[p], pretrain_touch_steps=budget)
                              for p in inputs.poolings}
    if inputs.source_variant:
        src = cached_feature_set(enc.frozen(enc.source_stats), pool.inputs, cache, source=enc.label)
        out[name + SOURCE_STATS] = FrozenFeatures(src[headline], pretrain_touch_steps=budget)
    if options.probes:
        out[f"{name}+linear"] = FrozenFeatures(feats[headline], "linear", pretrain_touch_steps=budget)
        out[f"{name}+knn"] = FrozenFeatures(feats[headline], "knn", pretrain_touch_steps=budget)
    if options.finetune:
        out[f"{name}+finetune"] = TrainedEncoder(_copier(module), pooling=headline, pretrain_touch_steps=budget)
    return out


def _copier(module: nn.Module) -> Callable[[], nn.Module]:
    """A factory of fresh copies of ``module`` (fine-tuning trains each copy in place)."""
    return lambda: copy.deepcopy(module)
