"""Running one few-shot experiment: the episodes, the checkpoints, the methods, the results.

:func:`run_experiment` is what ``cmtouch fewshot`` (``cli.py``) and notebook 03
call: it reads the datasets (:func:`load_pool`), finds each method's pretrained
checkpoint (:func:`find_checkpoint`), builds the methods' features or encoder
recipes (:func:`build_methods`), runs the tasks of the experiment's row of
:data:`cmtouch.evaluate.experiments.EXPERIMENT_SPECS` (one loop: each source
dataset, each pretraining seed, each pretraining set, each task) and writes ``out/<experiment>.csv`` and,
beside it, every test episode's outcome (``out/<experiment>_episodes.npz``,
:func:`cmtouch.evaluate.results.write_episodes`), which the verdicts resample.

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

Input layout (read by :func:`cmtouch.evaluate.pools.load_pool` and
:func:`cmtouch.evaluate.encoders.find_checkpoint`):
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

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cmtouch.data.splits import SHOTS
from cmtouch.evaluate import experiments as ex
from cmtouch.evaluate.encoders import (
    SourceEncoder,
    find_checkpoint,
    load_frozen_encoder,
    load_source_encoder,
    random_encoder_of,
    released_encoder,
    scratch_factory,
    untrained_encoder,
)
from cmtouch.evaluate.experiments import ExperimentSpec, experiment_spec, subset_classes
from cmtouch.evaluate.features import FeatureCache, cached_feature_set
from cmtouch.evaluate.fewshot import FewShotConfig
from cmtouch.evaluate.method_names import (
    BASELINES,
    BASELINES_WITHOUT_PRETRAINING,
    RANDOM,
    RELEASED,
    SOURCE_STATS,
    canonical_method,
    released_methods,
    variant_name,
    without_pretraining,
)
from cmtouch.evaluate.methods import Inputs, MethodOptions, build_methods, target_statistics
from cmtouch.evaluate.pools import PoolCache, load_pool, train_inputs
from cmtouch.evaluate.tasks import Confusions, Method, Protocol, Sinks, run_task

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "BASELINES", "BASELINES_WITHOUT_PRETRAINING", "RANDOM", "RELEASED", "SOURCE_STATS", "Inputs", "RunOptions",
    "SourceEncoder", "build_methods", "canonical_method", "find_checkpoint", "load_frozen_encoder",
    "load_pool", "load_source_encoder", "random_encoder_of", "released_encoder", "released_methods",
    "run_experiment", "run_spec", "scratch_factory", "target_statistics", "train_inputs", "untrained_encoder",
    "variant_name", "without_pretraining",
]


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """Everything ``run_experiment`` takes besides the experiment and its methods.

    Attributes:
      data: dataset root (``data/<props|ycb>/`` with ``*-test`` held-out shards).
      checkpoints: pretraining root (``<objective>/<dataset>-<set>[-seed<N>]/ckpt-*.pt``).
      out: results directory.
      datasets: restrict to these datasets (None: both).
      shots: shots per class of the few-shot protocol.
      seeds: few-shot seeds; seed s draws the same subsets and classifier inits under every pretraining seed.
      config: the classifier recipe; ``pooling`` "auto" takes the headline feature chosen on validation episodes.
      cache: feature cache (None: ``out/features``).
      root_seed: the few-shot protocol's root seed.
      finetune: add the fine-tuned variants (``<objective>+finetune``).
      probes: add the probe variants (``<objective>+linear``, ``<objective>+knn``).
      progress: show progress bars.
      pretrain_steps: the checkpoint step to evaluate (None: each run's configured final step).
      pretrain_seeds: pretraining seeds to evaluate (results carry a ``pretrain_seed`` column).
      feature_variants: also report every other pooling as ``<method>@<pooling>`` (and ``raw@last``), on the first
        pretraining seed.
      scratch_variants: scratch trains under every pooling too (costly).
      source_variants: in unseen and cross, also report every frozen encoder under the source set's input statistics
        (``<method>~src``, module doc).
      workers: processes that run the experiment's (source dataset, pretraining seed) units side by side; the
        results are those of one process (each cell draws its own subsets and inits), assembled in its order.
    """

    data: Path
    checkpoints: Path | None
    out: Path
    datasets: Sequence[str] | None = None
    shots: Sequence[int] = SHOTS
    seeds: int = 3
    config: FewShotConfig = FewShotConfig()
    cache: Path | None = None
    root_seed: int = 0
    finetune: bool = False
    probes: bool = False
    progress: bool = False
    pretrain_steps: int | None = None
    pretrain_seeds: Sequence[int] = (0,)
    feature_variants: bool = False
    scratch_variants: bool = False
    source_variants: bool = True
    workers: int = 1

    @property
    def cache_dir(self) -> Path:
        """The feature cache (default ``out/features``)."""
        return Path(self.cache) if self.cache is not None else Path(self.out) / "features"

    @property
    def protocol(self) -> Protocol:
        """The few-shot protocol of every task."""
        return Protocol(self.shots, self.seeds, self.config, self.root_seed, self.progress)


def run_experiment(experiment: str, methods: Sequence[str], options: RunOptions) -> tuple[pd.DataFrame, Confusions]:
    """Runs one experiment over ``methods``; writes ``out/<experiment>.csv`` and its per-episode sidecar.

    Few-shot seeds and pretraining seeds are crossed factors. The within
    experiment chooses the headline feature of ``config.pooling`` "auto"
    (``feature_choice``), the others read it. Raw and scratch never see a
    pretrained encoder: they run once, with an empty ``pretrain_seed``.

    Args:
      experiment: one of :data:`cmtouch.evaluate.experiments.EXPERIMENTS`.
      methods: canonical objective names and/or baselines (``raw``, ``scratch``, ``random``).
      options: the inputs, the outputs, the protocol and the variants (:class:`RunOptions`).

    Returns:
      ``(results DataFrame, pose confusions dict)``.
    """
    options = dataclasses.replace(options, data=Path(options.data), out=Path(options.out))
    return run_spec(experiment_spec(experiment), methods, options)


def run_spec(spec: ExperimentSpec, methods: Sequence[str], options: RunOptions) -> tuple[pd.DataFrame, Confusions]:
    """``run_experiment`` of one experiment row: every task of it, one pool cache, the files written."""

    from cmtouch.evaluate import feature_choice
    from cmtouch.evaluate.features import POOLINGS

    names = list(methods)
    objectives = tuple(n for n in names if n not in BASELINES and not n.startswith(RELEASED))
    pools = PoolCache(options.data)
    datasets = list(options.datasets or ex.DATASETS)
    for ds in spec.blocks(datasets):  # every pool read (and checked) before the first fit
        pools(spec.target_dataset(ds))
    config = options.config
    if config.pooling == "auto":
        headline = (_choose_headline(pools, datasets, objectives, options) if spec.name == "within"
                    else feature_choice.read_choice(options.out))
        config = dataclasses.replace(config, pooling=headline)
    options = dataclasses.replace(options, config=config)
    poolings = (config.pooling,) + (tuple(p for p in POOLINGS if p != config.pooling) if options.feature_variants else ())
    run = _Run(spec, names, options, pools, _MethodSource(options, objectives, poolings))
    results = run.all_units(spec.blocks(datasets), objectives, poolings)
    csv = ex.write_results(results, options.out / f"{spec.name}.csv")
    ex.write_episodes(run.records, ex.episodes_path(csv))
    if run.confusions:
        ex.save_confusions(run.confusions, options.out / f"{spec.name}_confusion.npz")
    return results, run.confusions


@dataclasses.dataclass(frozen=True)
class _SourceSet:
    """One pretraining set feeding one target pool: where its checkpoints and its input statistics come from.

    Attributes:
      pool: the target episodes.
      dataset, subset: the pretraining set.
      target_inputs: the target task's training episodes (the input rule's statistics).
      source_inputs: the pretraining set's training episodes, read only when no checkpoint carries their statistics.
      transfers: the target set differs from the pretraining set (the ``~src`` variant applies).
    """

    pool: ex.EpisodePool
    dataset: str
    subset: str
    target_inputs: np.ndarray
    source_inputs: Callable[[], np.ndarray]
    transfers: bool


class _MethodSource:
    """How one run builds its methods for a (pretraining set, target pool, pretraining seed)."""

    def __init__(self, options: RunOptions, objectives: tuple[str, ...], poolings: tuple[str, ...]) -> None:
        self.options, self.objectives, self.poolings = options, objectives, poolings  # poolings: the headline first
        self.first_seed = options.pretrain_seeds[0]  # the pretraining seed that also gets the feature variants
        self.method_options = MethodOptions(options.cache_dir, options.config.device, options.finetune, options.probes)

    def methods(self, src: _SourceSet, seed: int, use: list[str]) -> dict[str, Method]:
        """``build_methods`` for ``use`` on ``src.pool``, pretrained on ``src``'s set with ``seed``."""
        o = self.options
        # Feature variants on the first pretraining seed only (the headline runs on every seed).
        poolings = self.poolings if seed == self.first_seed else self.poolings[:1]
        inputs = Inputs(target_statistics(src.target_inputs), src.transfers and o.source_variants, poolings,
                        poolings if o.scratch_variants else ())

        def encoders(name: str) -> SourceEncoder:
            return load_source_encoder(find_checkpoint(o.checkpoints, name, src.dataset, src.subset, o.pretrain_steps, seed))

        def random_encoder() -> SourceEncoder:
            return random_encoder_of(o.checkpoints, self.objectives, src.dataset, src.subset, seed, src.source_inputs)

        return build_methods(use, src.pool, encoders if self.objectives else None, random_encoder, inputs,
                             self.method_options)


class _Run:
    """One experiment's loop: source dataset → pretraining seed → pretraining set → task; records and confusions."""

    def __init__(self, spec: ExperimentSpec, names: list[str], options: RunOptions, pools: PoolCache,
                 source: _MethodSource) -> None:
        self.spec, self.names, self.options, self.pools, self.source = spec, names, options, pools, source
        self.records: list[dict] = []  # every result row's test outcomes, with its pretraining seed
        self.confusions: Confusions = {}

    def units(self, datasets: Sequence[str]) -> list[_Unit]:
        """(source dataset, pretraining seed, methods) in the loop's order: per source dataset, raw and
        scratch (which never see a pretrained encoder: once, under the first pretraining seed), then the
        pretrained methods under each pretraining seed. Scratch trains an encoder per cell, so it is a unit
        of its own that a second process can run beside the frozen features."""
        fixed = tuple(n for n in self.names if without_pretraining(n))
        pretrained = tuple(n for n in self.names if not without_pretraining(n))
        out = []
        for dataset in datasets:
            if fixed:
                out.append(_Unit(dataset, self.options.pretrain_seeds[0], fixed))
            if pretrained:
                out += [_Unit(dataset, seed, pretrained) for seed in self.options.pretrain_seeds]
        return out

    def unit(self, unit: _Unit) -> _UnitOutcome:
        """One unit's rows, its episode records and its confusions (when the spec keeps them)."""
        episodes: list[dict] = []
        confusions: Confusions = {}
        df = self.one_seed(unit.dataset, unit.seed, list(unit.methods), episodes, confusions)
        return df, episodes, confusions

    def all_units(self, datasets: Sequence[str], objectives: tuple[str, ...], poolings: tuple[str, ...]
                  ) -> pd.DataFrame:
        """Every unit (in ``options.workers`` processes), assembled in the loop's order.

        Episode records are appended to ``records`` with their ``pretrain_seed`` (None for raw and scratch).
        """
        import pandas as pd

        units = self.units(datasets)
        workers = min(self.options.workers, len(units))
        job = _Job(self.spec, self.names, self.options, objectives, poolings)
        outcomes = _units_in_processes(job, units, workers) if workers > 1 else [self.unit(u) for u in units]
        frames = []
        for u, (df, episodes, confusions) in zip(units, outcomes):
            fixed = df["method"].map(without_pretraining)
            frames.append(df.assign(pretrain_seed=np.where(fixed, np.nan, float(u.seed))))
            self.records += [dict(r, pretrain_seed=None if without_pretraining(r["method"]) else u.seed)
                             for r in episodes]
            for key, cm in confusions.items():
                self.confusions[key] = self.confusions.get(key, 0) + cm
        return pd.concat(frames, ignore_index=True)

    def one_seed(self, dataset: str, seed: int, use: list[str], episodes: list[dict], confusions: Confusions
                 ) -> pd.DataFrame:
        """Every pretraining set and task of source ``dataset`` under pretraining ``seed``."""
        import pandas as pd

        spec, pools = self.spec, self.pools
        target = spec.target_dataset(dataset)
        pool = pools(target)
        keep = spec.confusions and seed == self.source.first_seed
        sinks = Sinks(confusions=confusions if keep else None, episodes=episodes)
        frames = []
        for subset in spec.subsets:
            src = _SourceSet(pool, dataset, subset,
                             pools.train_inputs(target, subset_classes(target, spec.target_subset(subset))),
                             lambda subset=subset: pools.train_inputs(dataset, subset_classes(dataset, subset)),
                             spec.transfers)
            methods = self.source.methods(src, seed, use)
            frames += [run_task(task, pool, methods, self.options.protocol, sinks)
                       for task in spec.tasks(dataset, subset, pool)]
        return pd.concat(frames, ignore_index=True)


@dataclasses.dataclass(frozen=True)
class _Unit:
    """One source dataset under one pretraining seed: the experiment's unit of work."""

    dataset: str
    seed: int
    methods: tuple[str, ...]


_UnitOutcome = tuple["pd.DataFrame", list[dict], Confusions]


@dataclasses.dataclass(frozen=True)
class _Job:
    """What a worker process needs to run units of one experiment (picklable)."""

    spec: ExperimentSpec
    names: list[str]
    options: RunOptions
    objectives: tuple[str, ...]
    poolings: tuple[str, ...]


def _unit_in_process(job: _Job, unit: _Unit) -> _UnitOutcome:
    """:meth:`_Run.unit` in a worker process: its own pools (read from disk), no progress bars, the recipe's
    torch threads from the start (feature extraction runs before any fit sets them)."""
    from cmtouch.models.runtime import configure_cpu

    configure_cpu(job.options.config.num_threads)
    options = dataclasses.replace(job.options, progress=False, workers=1)
    run = _Run(job.spec, job.names, options, PoolCache(options.data), _MethodSource(options, job.objectives, job.poolings))
    return run.unit(unit)


def _units_in_processes(job: _Job, units: list[_Unit], workers: int) -> list[_UnitOutcome]:
    """Every unit's outcome, in ``units``' order; scratch's units (the most work), then the first
    pretraining seed's (the feature variants), start first."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    first = job.options.pretrain_seeds[0]
    order = sorted(range(len(units)), key=lambda i: (not any(without_pretraining(m) for m in units[i].methods),
                                                     units[i].seed != first))
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = {i: pool.submit(_unit_in_process, job, units[i]) for i in order}
        outcomes = []
        for i in range(len(units)):
            outcomes.append(futures[i].result())
            if job.options.progress:
                print(f"{job.spec.name}: {units[i].dataset}, pretraining seed {units[i].seed} done ({i + 1}/{len(units)})")
    return outcomes


def _choose_headline(pools: PoolCache, datasets: Sequence[str], objectives: Sequence[str], options: RunOptions) -> str:
    """Chooses the headline pooling on validation carves of each dataset's training episodes (never test).

    On the pretraining seed 0 checkpoints (a mild winner's curse for the
    scores of that seed, said in the findings); every pooling of an encoder
    comes from one pass, the features the within run then reads from the cache.
    """
    import pandas as pd

    from cmtouch.evaluate import feature_choice
    from cmtouch.evaluate.features import POOLINGS

    if not objectives:
        raise ValueError("pooling 'auto' needs at least one objective to choose the feature with")
    o = options
    # Frozen features carry their pooling; the config's is unused.
    config = dataclasses.replace(o.config, pooling="last")
    frames = []
    for ds in datasets:
        pool = pools(ds)
        assert pool.inputs is not None
        stats = target_statistics(train_inputs(pool))
        by_pooling: dict[str, dict[str, np.ndarray]] = {p: {} for p in POOLINGS}
        for obj in objectives:
            enc = load_source_encoder(find_checkpoint(o.checkpoints, obj, ds, "all", o.pretrain_steps, 0))
            feats = cached_feature_set(enc.frozen(stats), pool.inputs, FeatureCache(o.cache_dir, device=o.config.device),
                                       source=enc.label)
            for p in POOLINGS:
                by_pooling[p][obj] = feats[p]
        frames.append(feature_choice.validation_results(
            pool, by_pooling, shots=list(o.shots), seeds=o.seeds, config=config, root_seed=o.root_seed))
    validation = pd.concat(frames, ignore_index=True)
    headline = feature_choice.choose(validation, POOLINGS)
    feature_choice.write_choice(o.out, headline, validation)
    print(f"headline episode feature (validation, never test): {headline}")
    return headline
