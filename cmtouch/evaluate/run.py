"""Running one few-shot experiment: the episodes, the checkpoints, the methods, the results.

:func:`run_experiment` is what ``cmtouch fewshot`` (``cli.py``) and notebook 03
call: it reads the datasets (:func:`load_pool`), finds each method's pretrained
checkpoint (:func:`find_checkpoint`), builds the methods' features or encoder
recipes (:func:`build_methods`), runs the experiment of
:mod:`cmtouch.evaluate.experiments` and writes ``out/<experiment>.csv`` and,
beside it, every test episode's outcome (``out/<experiment>_episodes.npz``,
:func:`cmtouch.evaluate.experiments.write_episodes`), which the verdicts resample.

Methods: the seven objectives (``l3 cmdc tcn cmc cpc cpc_h gen``) on frozen
features of their pretrained checkpoints, and the baselines (:data:`BASELINES`)
``raw`` (mean and max over time of the inputs), ``scratch`` (encoder + MLP from
random init on the few-shot labels) and ``random`` (reported as
``random-frozen``); optionally ``<objective>+finetune``, ``<objective>+linear``
and ``<objective>+knn``.

The random encoder (one definition): the untrained touch encoder of the same
source run and pretraining seed — the step-0 checkpoint every pretraining run
keeps (the same touch init for every objective of a seed), frozen. Without
any checkpoint of that run it is the same init rebuilt from the seed
(:func:`untrained_encoder`, tested equal to step 0).

The input rule (one for every encoder: objectives, the random encoder,
scratch, fine-tuning): touch inputs are standardised with the statistics of
the *target* task's label-free training episodes — the few-shot pool's
training split (the target classes' episodes, no labels, never a test
episode). Raw mean + max features need none (they are invariant to per-channel
affine maps), so the rule is fair to them. In within and pose the target pool
is the pretraining set, whose statistics the checkpoints already carry. Where
source and target differ (unseen, cross) every frozen encoder is also
reported under the *source* (pretraining) set's statistics as
``<method>~src`` (:data:`SOURCE_STATS`); scratch never sees the source, so it
has the target rule only.

Input layout (read by :func:`load_pool` and :func:`find_checkpoint`):
* ``data/<props|ycb>/`` holds the dataset's TFRecords
  (:func:`cmtouch.data.dataset.resolve_dataset`): with a ``manifest.json``
  exactly its shards and its held-out split; without one (the release) the
  files whose name has ``val`` or ``test`` as a token are the held-out test
  episodes (:data:`cmtouch.data.layout.HELD_OUT_RE`, the rule pretraining
  uses too), and the release's few-shot subset files (``..._train48``) and
  per-object pose files (``..._obj3_...``) are skipped because they repeat
  the training episodes.
* ``checkpoints/<objective>/<dataset>-<all|set1|set2>[-seed<N>]/ckpt-*.pt``
  (:func:`cmtouch.pretrain_plan.run_dir`); the run's configured final step is
  used unless another is asked for.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from cmtouch.data.objects import OBJECT_SETS
from cmtouch.data.splits import SHOTS
from cmtouch.evaluate import experiments as ex
from cmtouch.evaluate.features import cached_feature_set, raw_features, stack_touch_inputs
from cmtouch.evaluate.fewshot import FewShotConfig
from cmtouch.models.touch import PAPER_HIDDEN, Normalizer
from cmtouch.pretrain_plan import run_dir

if TYPE_CHECKING:
    import pandas as pd

BASELINES: tuple[str, ...] = ("raw", "scratch", "random")
BASELINES_WITHOUT_PRETRAINING = ("raw", "scratch")  # their results do not depend on a pretraining seed
RELEASED = "released-"  # prefix of a released encoder (``released-gen``: cmtouch.load_pretrained("gen"))
RANDOM = "random-frozen"  # the random encoder's result name
SOURCE_STATS = "~src"  # suffix of a frozen encoder under the source set's input statistics (module doc)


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
    family = _family(method)
    return family in BASELINES_WITHOUT_PRETRAINING or family.startswith(RELEASED)


def released_encoder(method: str) -> SourceEncoder:
    """The released encoder of ``released-<objective>`` (``cmtouch.pretrained``), with its own input statistics."""
    from cmtouch.pretrained import read_released, released_parts, released_path

    path = released_path(method.removeprefix(RELEASED))
    record = read_released(path)
    stats, encoder = released_parts(record)
    cfg = record["config"]
    touch_steps = int(record["step"]) * int(cfg["batch_size"]) * int(cfg["seq_len"])
    return SourceEncoder(encoder.eval(), stats, touch_steps, str(path))


def find_checkpoint(root: str | Path, objective: str, dataset: str, subset: str, step: int | None = None,
                    pretrain_seed: int = 0) -> Path:
    """The checkpoint of (objective, dataset, subset, seed) at ``step``, checked to be that objective's.

    Args:
      root: pretraining root.
      objective, dataset, subset, pretrain_seed: which run.
      step: the step to take; None = the run's configured final step (read
        from its newest checkpoint's config), never simply the highest file.

    Raises:
      FileNotFoundError: no checkpoint of that step (the message lists the steps present).
      ValueError: the checkpoint was written by another objective or seed.
    """
    from cmtouch.train.checkpoint import checkpoint_path, list_checkpoints, load_checkpoint

    d = run_dir(root, objective, dataset, subset, pretrain_seed)
    found = list_checkpoints(d)
    if not found:
        raise FileNotFoundError(f"no checkpoint ckpt-*.pt for {objective} {dataset}:{subset} seed {pretrain_seed} in {d}")
    if step is None:
        step = int(load_checkpoint(found[-1][1])["config"]["steps"])
    path = checkpoint_path(d, step)
    if not path.is_file():
        raise FileNotFoundError(f"{d}: no checkpoint of step {step} (present: {[s for s, _ in found]})")
    config = load_checkpoint(path)["config"]
    if config.get("objective") != objective or int(config.get("seed", 0)) != int(pretrain_seed):
        raise ValueError(f"{path}: written by objective {config.get('objective')!r} seed {config.get('seed')}, "
                         f"evaluated as {objective!r} seed {pretrain_seed}; refusing")
    return path


@dataclasses.dataclass(frozen=True)
class SourceEncoder:
    """A touch encoder of one source run, without an input normaliser, and what is known of its training.

    Attributes:
      encoder: the ``TouchEncoder`` (eval mode), ``[B, T, 63] → [B, T, F]`` on standardised inputs.
      source_stats: the pretraining set's input statistics (its checkpoint's normaliser).
      touch_steps: touch steps it was pretrained on (step × batch × sequence length; 0 untrained).
      label: where it came from (a checkpoint path), named in errors.
    """

    encoder: nn.Module
    source_stats: Normalizer
    touch_steps: int
    label: str

    def frozen(self, stats: Normalizer) -> nn.Module:
        """The encoder behind ``stats``: one module ``[B, T, 63] → [B, T, F]``."""
        return nn.Sequential(stats, self.encoder).eval()


def load_source_encoder(ckpt: Path) -> SourceEncoder:
    """The touch encoder of a checkpoint, its normaliser and its pretraining budget."""
    from cmtouch.train.checkpoint import load_checkpoint, load_encoder

    encoder, normalizer = load_encoder(ckpt)
    meta = load_checkpoint(ckpt)
    cfg = meta["config"]
    return SourceEncoder(encoder, normalizer, int(meta["step"]) * int(cfg["batch_size"]) * int(cfg["seq_len"]), str(ckpt))


def load_frozen_encoder(ckpt: Path) -> nn.Module:
    """Normaliser + pretrained encoder as one module ``[B, T, 63] → [B, T, 128]`` (the checkpoint's own statistics)."""
    enc = load_source_encoder(ckpt)
    return enc.frozen(enc.source_stats)


def untrained_encoder(pretrain_seed: int, source_stats: Normalizer, hidden: Sequence[int] = PAPER_HIDDEN) -> SourceEncoder:
    """The touch init of every pretraining run with ``pretrain_seed``, rebuilt without a checkpoint.

    ``cmtouch.train`` seeds torch with the run's seed and builds the touch
    encoder first, so this equals the touch weights of the step-0 checkpoint
    of that seed (tested); it stands in only where no such checkpoint exists.
    """
    from cmtouch.models.touch import TouchEncoder

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(pretrain_seed))
        encoder = TouchEncoder(source_stats.dim, tuple(hidden))
    return SourceEncoder(encoder.eval(), source_stats, 0, f"untrained touch encoder of pretraining seed {pretrain_seed}")


def scratch_factory(norm: Normalizer) -> Callable[[], nn.Module]:
    """Factory of a randomly initialised (paper init) TouchEncoder behind a fixed input normaliser.

    Args:
      norm: the input normaliser; by the input rule (module doc) the target
        task's label-free training statistics.

    Each call builds a fresh encoder from the current torch RNG.
    """
    from cmtouch.models.touch import TouchEncoder

    def make() -> nn.Module:
        return nn.Sequential(copy.deepcopy(norm), TouchEncoder(norm.dim))

    return make


def target_statistics(inputs: np.ndarray) -> Normalizer:
    """The input rule's statistics: per-dimension mean/std over every step of the target's training episodes."""
    return Normalizer.from_arrays(list(np.asarray(inputs)))


def load_pool(data_dir: str | Path, dataset: str, *, verify: bool = True, allow_incomplete: bool = False) -> ex.EpisodePool:
    """Reads ``data_dir/<dataset>`` into an ``EpisodePool`` (through ``cmtouch.data.dataset``).

    With a ``manifest.json`` exactly its shards are read, sha256-checked, and
    the held-out episodes are the manifest's; without one (the release) the
    ``val``/``test`` files are the test set.

    Raises:
      FileNotFoundError: no TFRecords, or no held-out episodes.
      ValueError: a bad dataset (naming the file), or NaN/Inf in an episode (naming it).
    """
    from cmtouch.data.dataset import resolve_dataset
    from cmtouch.data.schema import OBJECT_ID, ORIENTATION_ID, TOUCH_INPUT_KEYS

    root = Path(data_dir) / dataset
    files = resolve_dataset(root, verify=verify, allow_incomplete=allow_incomplete)
    if not files.paths:
        raise FileNotFoundError(f"no *.tfrecord* files for dataset {dataset!r} under {root}")
    if not files.test_paths:
        raise FileNotFoundError(f"no held-out episodes under {root} ({files.held_out_rule})")
    episodes, is_test = [], []
    for ep, held in files.iter_labelled("all", keys=TOUCH_INPUT_KEYS):
        for key in TOUCH_INPUT_KEYS:
            if not np.all(np.isfinite(np.asarray(ep[key]))):
                raise ValueError(f"{root}: episode {ep.get('episode_index', len(episodes))} (object "
                                 f"{int(np.asarray(ep[OBJECT_ID]).ravel()[0])}) has NaN/Inf in {key!r}")
        episodes.append(ep)
        is_test.append(held)
    if not episodes:
        raise ValueError(f"no episodes under {root}")
    obj = np.array([int(np.asarray(e[OBJECT_ID]).ravel()[0]) for e in episodes], dtype=np.int64)
    ori = None
    if dataset == "ycb" and all(ORIENTATION_ID in e for e in episodes):
        ori = np.array([int(np.asarray(e[ORIENTATION_ID]).ravel()[0]) for e in episodes], dtype=np.int64)
    return ex.EpisodePool(dataset, obj, np.array(is_test, dtype=bool), ori, stack_touch_inputs(episodes))


def variant_name(method: str, pooling: str, headline: str) -> str:
    """A method's name under a feature variant: plain for the headline feature, ``<method>@<pooling>`` otherwise."""
    return method if pooling == headline else f"{method}@{pooling}"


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


def build_methods(
    names: Sequence[str],
    pool: ex.EpisodePool,
    encoders: Callable[[str], SourceEncoder] | None,
    random_encoder: Callable[[], SourceEncoder] | None,
    inputs: Inputs,
    *,
    cache_dir: Path,
    device: str,
    finetune: bool,
    probes: bool,
) -> dict[str, ex.Method]:
    """Method name → features / encoder recipe on ``pool``.

    Args:
      names: canonical method names (objectives and baselines).
      pool: the target episodes.
      encoders: objective → its pretrained encoder (pretraining set and seed fixed by the caller).
      random_encoder: the random encoder of that source and seed (module doc).
      inputs: the input rule's statistics, the variants, the poolings.
      cache_dir: feature cache (every frozen encoder's features, the random encoder's included).
      device: torch device.
      finetune: add ``<objective>+finetune``.
      probes: add ``<objective>+linear`` and ``<objective>+knn``.
    """
    assert pool.inputs is not None
    headline = inputs.poolings[0]
    methods: dict[str, ex.Method] = {}
    for name in names:
        if name.startswith(RELEASED):  # pretrained elsewhere: its own budget, this task's input rule
            methods.update(_frozen_methods(name, released_encoder(name), pool, inputs, cache_dir, device,
                                           probes=False, finetune=False))
        elif name == "raw":  # no normaliser: mean and max commute with per-channel affine maps
            methods["raw"] = ex.FrozenFeatures(raw_features(pool.inputs, "mean+max"))
            if len(inputs.poolings) > 1:
                methods["raw@last"] = ex.FrozenFeatures(raw_features(pool.inputs, "last"))
        elif name == "scratch":
            for p in inputs.scratch_poolings or (headline,):
                methods[variant_name("scratch", p, headline)] = ex.TrainedEncoder(scratch_factory(inputs.target_stats), pooling=p)
        else:
            is_random = name == "random"
            if (random_encoder if is_random else encoders) is None:
                raise ValueError(f"method {name!r} needs pretraining checkpoints")
            enc = random_encoder() if is_random else encoders(name)
            methods.update(_frozen_methods(RANDOM if is_random else name, enc, pool, inputs, cache_dir, device,
                                           probes=probes and not is_random, finetune=finetune and not is_random))
    return methods


def _frozen_methods(name: str, enc: SourceEncoder, pool: ex.EpisodePool, inputs: Inputs, cache_dir: Path, device: str,
                    *, probes: bool, finetune: bool) -> dict[str, ex.Method]:
    """One frozen encoder's methods: every pooling under the target rule, the headline under the source rule."""
    assert pool.inputs is not None
    headline, budget = inputs.poolings[0], enc.touch_steps
    module = enc.frozen(inputs.target_stats)
    feats = cached_feature_set(module, pool.inputs, cache_dir, source=enc.label, device=device)
    out: dict[str, ex.Method] = {variant_name(name, p, headline): ex.FrozenFeatures(feats[p], pretrain_touch_steps=budget)
                                 for p in inputs.poolings}
    if inputs.source_variant:
        src = cached_feature_set(enc.frozen(enc.source_stats), pool.inputs, cache_dir, source=enc.label, device=device)
        out[name + SOURCE_STATS] = ex.FrozenFeatures(src[headline], pretrain_touch_steps=budget)
    if probes:
        out[f"{name}+linear"] = ex.FrozenFeatures(feats[headline], "linear", pretrain_touch_steps=budget)
        out[f"{name}+knn"] = ex.FrozenFeatures(feats[headline], "knn", pretrain_touch_steps=budget)
    if finetune:
        out[f"{name}+finetune"] = ex.TrainedEncoder(lambda m=module: copy.deepcopy(m), pooling=headline,
                                                    pretrain_touch_steps=budget)
    return out


def _family(method: str) -> str:
    """``cmc@mean`` → ``cmc``, ``raw@last`` → ``raw``, ``cmc+linear`` → ``cmc+linear``."""
    return method.split("@", 1)[0]


def run_experiment(
    experiment: str,
    methods: Sequence[str],
    *,
    data: Path,
    checkpoints: Path | None,
    out: Path,
    datasets: Sequence[str] | None = None,
    shots: Sequence[int] = SHOTS,
    seeds: int = 3,
    config: FewShotConfig = FewShotConfig(),
    cache: Path | None = None,
    root_seed: int = 0,
    finetune: bool = False,
    probes: bool = False,
    progress: bool = False,
    pretrain_steps: int | None = None,
    pretrain_seeds: Sequence[int] = (0,),
    feature_variants: bool = False,
    scratch_variants: bool = False,
    source_variants: bool = True,
):
    """Runs one experiment over ``methods``; writes ``out/<experiment>.csv`` and its per-episode sidecar.

    Args:
      experiment: one of :data:`cmtouch.evaluate.experiments.EXPERIMENTS`.
      methods: canonical objective names and/or baselines (``raw``, ``scratch``, ``random``).
      data: dataset root (``data/<props|ycb>/`` with ``*-test`` held-out shards).
      checkpoints: pretraining root (``<objective>/<dataset>-<set>[-seed<N>]/ckpt-*.pt``).
      out: results directory.
      datasets: restrict to these datasets (default both).
      shots, seeds, config, root_seed: the few-shot protocol. Few-shot seed s draws
        the same subsets and classifier inits under every pretraining seed
        (pretraining and few-shot seeds are crossed factors). ``config.pooling``
        "auto" takes the headline feature chosen on validation episodes
        (``feature_choice``): the within experiment chooses it, the others read it.
      cache: feature cache (default ``out/features``).
      finetune, probes: add the fine-tuned and probe variants.
      progress: show progress bars.
      pretrain_steps: the checkpoint step to evaluate (None: each run's configured final step).
      pretrain_seeds: pretraining seeds to evaluate; results carry a ``pretrain_seed``
        column. Raw and scratch never see a pretrained encoder: they run once,
        with an empty ``pretrain_seed``.
      feature_variants: also report every other pooling as ``<method>@<pooling>`` (and ``raw@last``),
        on the first pretraining seed.
      scratch_variants: scratch trains under every pooling too (costly).
      source_variants: in unseen and cross, also report every frozen encoder
        under the source set's input statistics (``<method>~src``, module doc).

    Returns:
      ``(results DataFrame, pose confusions dict)``.
    """
    import pandas as pd

    from cmtouch.evaluate import feature_choice
    from cmtouch.evaluate.features import POOLINGS

    out = Path(out)
    cache = Path(cache) if cache is not None else out / "features"
    datasets = list(datasets or ex.DATASETS)
    names = list(methods)
    objectives = tuple(n for n in names if n not in BASELINES and not n.startswith(RELEASED))
    pool_of = _PoolReader(Path(data))
    if config.pooling == "auto":
        headline = (_choose_headline(pool_of, datasets, objectives, checkpoints, pretrain_steps, cache, shots, seeds,
                                     config, root_seed, out) if experiment == "within" else feature_choice.read_choice(out))
        config = dataclasses.replace(config, pooling=headline)
    poolings = (config.pooling,) + (tuple(p for p in POOLINGS if p != config.pooling) if feature_variants else ())
    source = _MethodSource(checkpoints, objectives, pretrain_steps, pretrain_seeds[0], cache, poolings, config.device,
                           finetune, probes, scratch_variants, source_variants)
    confusions: dict = {}
    run_kw = dict(shots=shots, seeds=seeds, config=config, root_seed=root_seed, progress=progress)
    records: list[dict] = []
    frames = [_over_seeds(run_one, names, pretrain_seeds, records)
              for run_one in _runs(experiment, datasets, pool_of, source, run_kw, confusions)]
    results = pd.concat(frames, ignore_index=True)
    csv = ex.write_results(results, out / f"{experiment}.csv")
    ex.write_episodes(records, ex.episodes_path(csv))
    if confusions:
        ex.save_confusions(confusions, out / f"{experiment}_confusion.npz")
    return results, confusions


class _PoolReader:
    """Each dataset read (and verified) once per ``run_experiment`` call."""

    def __init__(self, data: Path) -> None:
        self.data, self.loaded = data, {}

    def __call__(self, dataset: str) -> ex.EpisodePool:
        if dataset not in self.loaded:
            self.loaded[dataset] = load_pool(self.data, dataset)
        return self.loaded[dataset]


RunOne = Callable[[int, list[str], list[dict]], "pd.DataFrame"]  # (pretraining seed, methods, episode records) → results


def _runs(experiment: str, datasets: Sequence[str], pool_of: _PoolReader, source: _MethodSource, run_kw: dict,
          confusions: dict) -> list[RunOne]:
    """One runner per block of the experiment: within / unseen per dataset, cross per source, pose once."""
    def train(dataset: str, classes: Sequence[int] | None = None) -> np.ndarray:
        return train_inputs(pool_of(dataset), classes)

    def within(ds: str) -> RunOne:
        pool = pool_of(ds)
        return lambda seed, use, eps: ex.run_within(
            pool, source.methods(pool, ds, "all", seed, use, train(ds), lambda: train(ds)), episodes=eps, **run_kw)

    def unseen(ds: str) -> RunOne:
        pool, sets = pool_of(ds), OBJECT_SETS[ds]
        return lambda seed, use, eps: ex.run_unseen(pool, {
            src: source.methods(pool, ds, src, seed, use, train(ds, sets[tgt]), lambda src=src: train(ds, sets[src]),
                                source_variant=True)
            for src, tgt in (("set1", "set2"), ("set2", "set1"))}, episodes=eps, **run_kw)

    def cross(src: str) -> RunOne:
        tgt = "ycb" if src == "props" else "props"
        pool = pool_of(tgt)
        return lambda seed, use, eps: ex.run_cross(
            src, pool, source.methods(pool, src, "all", seed, use, train(tgt), lambda: train(src), source_variant=True),
            episodes=eps, **run_kw)

    def pose() -> RunOne:
        pool = pool_of("ycb")
        return lambda seed, use, eps: ex.run_pose(
            pool, source.methods(pool, "ycb", "all", seed, use, train("ycb"), lambda: train("ycb")),
            confusions=confusions if seed == source.first_seed else None, episodes=eps, **run_kw)

    if experiment == "within":
        return [within(ds) for ds in datasets]
    if experiment == "unseen":
        return [unseen(ds) for ds in datasets]
    if experiment == "cross":
        return [cross(src) for src in datasets]
    if experiment == "pose":
        return [pose()]
    raise ValueError(f"unknown experiment {experiment!r}; valid: {', '.join(ex.EXPERIMENTS)}")


def _checkpoints_of(root: Path | None, dataset: str, subset: str, seed: int,
                    step: int | None) -> Callable[[str], Path]:
    """Objective → its checkpoint of (dataset, subset, pretraining seed) at ``step`` (None: the final one)."""
    return lambda objective: find_checkpoint(root, objective, dataset, subset, step, seed)


def random_encoder_of(root: Path | None, objectives: Sequence[str], dataset: str, subset: str, seed: int,
                      source_inputs: Callable[[], np.ndarray]) -> SourceEncoder:
    """The random encoder of (source, pretraining seed): its step-0 checkpoint (module doc).

    The step-0 checkpoint of the first objective that has one is taken (every
    objective of a seed starts from the same touch init). Without any
    checkpoint of that run the init is rebuilt from the seed, its source
    statistics computed from ``source_inputs``.

    Raises:
      FileNotFoundError: the run has checkpoints but none kept step 0 (pretrained before every run kept it).
    """
    from cmtouch.objectives.registry import OBJECTIVES
    from cmtouch.train.checkpoint import list_checkpoints

    candidates = list(dict.fromkeys([*objectives, *OBJECTIVES])) if root is not None else []
    runs = [run_dir(root, o, dataset, subset, seed) for o in candidates]
    for objective, d in zip(candidates, runs):
        if any(step == 0 for step, _ in list_checkpoints(d)):
            return load_source_encoder(find_checkpoint(root, objective, dataset, subset, 0, seed))
    trained = [d for d in runs if list_checkpoints(d)]
    if trained:
        raise FileNotFoundError(f"{trained[0]}: no step-0 checkpoint (ckpt-00000000.pt) for the random encoder of "
                                f"{dataset}:{subset} seed {seed}; every run keeps step 0 now: rerun its pretraining")
    return untrained_encoder(seed, Normalizer.from_arrays(list(source_inputs())))


@dataclasses.dataclass(frozen=True)
class _MethodSource:
    """How one ``run_experiment`` call builds its methods for a (target pool, pretraining set, seed)."""

    checkpoints: Path | None
    objectives: tuple[str, ...]
    pretrain_steps: int | None
    first_seed: int  # the pretraining seed that also gets the feature variants
    cache: Path
    poolings: tuple[str, ...]  # the headline first
    device: str
    finetune: bool
    probes: bool
    scratch_variants: bool
    source_variants: bool  # unseen / cross: the source-statistics rule beside the headline

    def methods(self, pool: ex.EpisodePool, dataset: str, subset: str, seed: int, use: list[str],
                target_inputs: np.ndarray, source_inputs: Callable[[], np.ndarray], *,
                source_variant: bool = False) -> dict[str, ex.Method]:
        """``build_methods`` for ``use`` on ``pool``, pretrained on (dataset, subset) with ``seed``.

        ``target_inputs`` are the target task's training episodes (the input
        rule's statistics); ``source_inputs`` gives the source set's, read only
        when no checkpoint carries them.
        """
        ck = _checkpoints_of(self.checkpoints, dataset, subset, seed, self.pretrain_steps)
        # Feature variants on the first pretraining seed only (the headline runs on every seed).
        poolings = self.poolings if seed == self.first_seed else self.poolings[:1]
        inputs = Inputs(target_statistics(target_inputs), source_variant and self.source_variants, poolings,
                        poolings if self.scratch_variants else ())
        return build_methods(
            use, pool, (lambda name: load_source_encoder(ck(name))) if self.objectives else None,
            lambda: random_encoder_of(self.checkpoints, self.objectives, dataset, subset, seed, source_inputs),
            inputs, cache_dir=self.cache, device=self.device, finetune=self.finetune, probes=self.probes)


def _over_seeds(run_one: RunOne, names: Sequence[str], pretrain_seeds: Sequence[int], records: list[dict]) -> pd.DataFrame:
    """``run_one`` on every pretraining seed; raw and scratch, which never see one, run once with an empty seed.

    Episode records of every run are appended to ``records`` with their ``pretrain_seed`` (None for raw and scratch).
    """
    import pandas as pd

    frames = []
    for i, seed in enumerate(pretrain_seeds):
        use = list(names) if i == 0 else [n for n in names if not without_pretraining(n)]
        if not use:
            continue
        episodes: list[dict] = []
        df = run_one(seed, use, episodes)
        fixed = df["method"].map(without_pretraining)
        frames.append(df.assign(pretrain_seed=np.where(fixed, np.nan, float(seed))))
        records += [dict(r, pretrain_seed=None if without_pretraining(r["method"]) else seed) for r in episodes]
    return pd.concat(frames, ignore_index=True)


def train_inputs(pool: ex.EpisodePool, classes: Sequence[int] | None = None) -> np.ndarray:
    """``pool``'s training inputs (of ``classes`` only, if given): never a test episode, no labels needed beyond the task's."""
    keep = ~np.asarray(pool.is_test)
    if classes is not None:
        keep &= np.isin(np.asarray(pool.object_id), list(classes))
    assert pool.inputs is not None
    return pool.inputs[keep]


def _choose_headline(pool_of, datasets, objectives, checkpoints, pretrain_steps, cache, shots, seeds, config, root_seed,
                     out) -> str:
    """Chooses the headline pooling on validation carves of each dataset's training episodes (never test).

    On the first pretraining seed's checkpoints (a mild winner's curse for the
    scores of that seed, said in the findings); every pooling of an encoder
    comes from one pass, the features the within run then reads from the cache.
    """
    import pandas as pd

    from cmtouch.evaluate import feature_choice
    from cmtouch.evaluate.features import POOLINGS

    if not objectives:
        raise ValueError("pooling 'auto' needs at least one objective to choose the feature with")
    frames = []
    for ds in datasets:
        pool = pool_of(ds)
        assert pool.inputs is not None
        stats = target_statistics(train_inputs(pool))
        ck = _checkpoints_of(checkpoints, ds, "all", 0, pretrain_steps)
        by_pooling: dict[str, dict[str, np.ndarray]] = {p: {} for p in POOLINGS}
        for obj in objectives:
            enc = load_source_encoder(ck(obj))
            feats = cached_feature_set(enc.frozen(stats), pool.inputs, cache, source=enc.label, device=config.device)
            for p in POOLINGS:
                by_pooling[p][obj] = feats[p]
        frames.append(feature_choice.validation_results(
            pool, by_pooling, shots=list(shots), seeds=seeds, config=_replace_pooling(config), root_seed=root_seed))
    validation = pd.concat(frames, ignore_index=True)
    headline = feature_choice.choose(validation, POOLINGS)
    feature_choice.write_choice(out, headline, validation)
    print(f"headline episode feature (validation, never test): {headline}")
    return headline


def _replace_pooling(config: FewShotConfig) -> FewShotConfig:
    return dataclasses.replace(config, pooling="last")  # frozen features carry their pooling; the config's is unused
