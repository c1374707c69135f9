"""Running one few-shot experiment: the episodes, the checkpoints, the methods, the results.

:func:`run_experiment` is what ``cmtouch fewshot`` (``cli.py``) and notebook 03
call: it reads the datasets (:func:`load_pool`), finds each method's pretrained
checkpoint (:func:`find_checkpoint`), builds the methods' features or encoder
recipes (:func:`build_methods`), runs the experiment of
:mod:`cmtouch.evaluate.experiments` and writes ``out/<experiment>.csv``.

Methods: the seven objectives (``l3 cmdc tcn cmc cpc cpc_h gen``) on frozen
features of their pretrained checkpoints, and the baselines (:data:`BASELINES`)
``raw`` (mean and max over time of the inputs), ``scratch`` (encoder + MLP from
random init on the few-shot labels) and ``random`` (frozen randomly initialised
encoder); optionally ``<objective>+finetune``, ``<objective>+linear`` and
``<objective>+knn``.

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
from torch import nn

from cmtouch.data.objects import OBJECT_SETS
from cmtouch.data.splits import SHOTS
from cmtouch.evaluate import experiments as ex
from cmtouch.evaluate.features import cached_features, raw_features, stack_touch_inputs
from cmtouch.evaluate.fewshot import FewShotConfig, random_encoder_features
from cmtouch.pretrain_plan import run_dir
from cmtouch.seeding import derive_seed

if TYPE_CHECKING:
    import pandas as pd

    from cmtouch.models.touch import Normalizer

BASELINES: tuple[str, ...] = ("raw", "scratch", "random")
BASELINES_WITHOUT_PRETRAINING = ("raw", "scratch")  # their results do not depend on a pretraining seed


def canonical_method(name: str) -> str:
    """A baseline name as is, else the objective's canonical name.

    Raises:
      ValueError: neither a baseline nor an objective (lists the valid names).
    """
    if name in BASELINES:
        return name
    from cmtouch.objectives.registry import UnknownObjectiveError, canonical_name

    try:
        return canonical_name(name)
    except UnknownObjectiveError as e:
        raise ValueError(f"{e}; baselines: {', '.join(BASELINES)}; or 'all'") from None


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
    from cmtouch.train import checkpoint_path, list_checkpoints, load_checkpoint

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


def load_frozen_encoder(ckpt: Path) -> nn.Module:
    """Normaliser + pretrained encoder as one module ``[B, T, 63] → [B, T, 128]``."""
    from cmtouch.train import load_encoder

    encoder, normalizer = load_encoder(ckpt)
    return nn.Sequential(normalizer, encoder).eval()


def scratch_factory(norm: Normalizer) -> Callable[[], nn.Module]:
    """Factory of a randomly initialised (paper init) TouchEncoder behind a fixed input normaliser.

    Args:
      norm: the input normaliser; by the one normalisation rule (module doc)
        the statistics of the *source* (pretraining) set's training episodes.

    Each call builds a fresh encoder from the current torch RNG.
    """
    from cmtouch.models.touch import TouchEncoder

    def make() -> nn.Module:
        return nn.Sequential(copy.deepcopy(norm), TouchEncoder(norm.dim))

    return make


def source_normalizer(checkpoint: Callable[[str], Path] | None, objectives: Sequence[str],
                      source_inputs: np.ndarray | None) -> Normalizer:
    """The input normaliser of the source set, shared by every method of an experiment.

    The rule (one for all methods, every experiment): touch inputs are
    standardised with the statistics of the *pretraining* set's training
    episodes. Pretrained encoders carry them in their checkpoint; the random
    encoder and scratch take the same statistics (from any objective's
    checkpoint of that source, else computed from ``source_inputs``, the
    source set's training episodes).
    """
    from cmtouch.models.touch import Normalizer

    if checkpoint is not None:
        for name in objectives:
            try:
                from cmtouch.train import load_encoder

                return load_encoder(checkpoint(name))[1]
            except FileNotFoundError:
                continue
    if source_inputs is None:
        raise ValueError("source_normalizer: no checkpoint of the source set and no source episodes given")
    return Normalizer.from_arrays(list(source_inputs))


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


def build_methods(
    names: Sequence[str],
    pool: ex.EpisodePool,
    checkpoint: Callable[[str], Path] | None,
    *,
    cache_dir: Path,
    poolings: Sequence[str],
    device: str,
    root_seed: int,
    finetune: bool,
    probes: bool,
    normalizer,
    random_checkpoint: Path | None = None,
    scratch_poolings: Sequence[str] | None = None,
) -> dict[str, ex.Method]:
    """Method name → features / encoder recipe on ``pool``.

    Args:
      names: canonical method names (objectives and baselines).
      pool: the target episodes.
      checkpoint: objective → checkpoint path (pretraining set fixed by the caller).
      cache_dir: feature cache.
      poolings: episode features to evaluate; the first is the headline
        (plain method names), the others are named ``<method>@<pooling>``.
        With more than one, the raw last step (``raw@last``) joins ``raw``.
      device: torch device.
      root_seed: seeds the random-encoder baseline when it has no checkpoint.
      finetune: add ``<objective>+finetune``.
      probes: add ``<objective>+linear`` and ``<objective>+knn``.
      normalizer: the source set's input normaliser (``source_normalizer``), for scratch and the random encoder.
      random_checkpoint: the untrained (step-0) checkpoint of the source set:
        the frozen random encoder with the very init the objectives started
        from; None builds a fresh paper-init encoder instead.
      scratch_poolings: poolings scratch trains with (default: the headline only; it is the costly baseline).

    Returns:
      The methods.
    """
    assert pool.inputs is not None
    headline = poolings[0]
    methods: dict[str, ex.Method] = {}
    for name in names:
        if name == "raw":
            methods["raw"] = ex.FrozenFeatures(raw_features(pool.inputs, "mean+max"))
            if len(poolings) > 1:
                methods["raw@last"] = ex.FrozenFeatures(raw_features(pool.inputs, "last"))
        elif name == "scratch":
            for p in scratch_poolings or [headline]:
                methods[variant_name("scratch", p, headline)] = ex.TrainedEncoder(scratch_factory(normalizer), pooling=p)
        elif name == "random":
            frozen = load_frozen_encoder(random_checkpoint) if random_checkpoint is not None else None
            for p in poolings:
                if random_checkpoint is not None and frozen is not None:
                    feats = cached_features(frozen, random_checkpoint, pool.inputs, cache_dir, pooling=p, device=device)
                else:
                    feats = random_encoder_features(scratch_factory(normalizer), pool.inputs, pooling=p, device=device,
                                                    seed=derive_seed(root_seed, "random-encoder"))
                methods[variant_name("random-frozen", p, headline)] = ex.FrozenFeatures(feats)
        else:
            assert checkpoint is not None
            ckpt = checkpoint(name)
            encoder = load_frozen_encoder(ckpt)
            for p in poolings:
                feats = cached_features(encoder, ckpt, pool.inputs, cache_dir, pooling=p, device=device)
                methods[variant_name(name, p, headline)] = ex.FrozenFeatures(feats)
                if p != headline:
                    continue
                if probes:
                    methods[f"{name}+linear"] = ex.FrozenFeatures(feats, "linear")
                    methods[f"{name}+knn"] = ex.FrozenFeatures(feats, "knn")
                if finetune:
                    methods[f"{name}+finetune"] = ex.TrainedEncoder(lambda e=encoder: copy.deepcopy(e), pooling=p)
    return methods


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
):
    """Runs one experiment over ``methods`` and writes ``out/<experiment>.csv``.

    Args:
      experiment: one of :data:`cmtouch.evaluate.experiments.EXPERIMENTS`.
      methods: canonical objective names and/or baselines (``raw``, ``scratch``, ``random``).
      data: dataset root (``data/<props|ycb>/`` with ``*-test`` held-out shards).
      checkpoints: pretraining root (``<objective>/<dataset>-<set>[-seed<N>]/ckpt-*.pt``).
      out: results directory.
      datasets: restrict to these datasets (default both).
      shots, seeds, config, root_seed: the few-shot protocol. ``config.pooling``
        "auto" takes the headline feature chosen on validation episodes
        (``feature_choice``): the within experiment chooses it, the others read it.
      cache: feature cache (default ``out/features``).
      finetune, probes: add the fine-tuned and probe variants.
      progress: show progress bars.
      pretrain_steps: the checkpoint step to evaluate (None: each run's configured final step).
      pretrain_seeds: pretraining seeds to evaluate; results carry a
        ``pretrain_seed`` column (raw and scratch, which never see a
        pretrained encoder, are run once and paired with every seed).
      feature_variants: also report every other pooling as ``<method>@<pooling>`` (and ``raw@last``),
        on the first pretraining seed.
      scratch_variants: scratch trains under every pooling too (costly).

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
    objectives = [n for n in names if n not in BASELINES]
    loaded: dict[str, ex.EpisodePool] = {}

    def pool_of(dataset: str) -> ex.EpisodePool:  # each dataset is read (and verified) once per call
        if dataset not in loaded:
            loaded[dataset] = load_pool(data, dataset)
        return loaded[dataset]

    if config.pooling == "auto":
        if experiment == "within":
            headline = _choose_headline(pool_of, datasets, objectives, checkpoints, pretrain_steps, cache, shots, seeds,
                                        config, root_seed, out)
        else:
            headline = feature_choice.read_choice(out)
        config = dataclasses.replace(config, pooling=headline)
    poolings = [config.pooling] + ([p for p in POOLINGS if p != config.pooling] if feature_variants else [])
    run_kw = dict(shots=shots, seeds=seeds, config=config, root_seed=root_seed, progress=progress)
    source = _MethodSource(checkpoints, tuple(objectives), pretrain_steps, pretrain_seeds[0], cache, tuple(poolings),
                           config.device, root_seed, finetune, probes, scratch_variants)
    methods_for = source.methods

    def over_seeds(run_one: Callable[[int, list[str]], pd.DataFrame]) -> pd.DataFrame:
        return _over_seeds(run_one, names, pretrain_seeds)

    frames, confusions = [], {}
    if experiment == "within":
        for ds in datasets:
            pool = pool_of(ds)
            frames.append(over_seeds(lambda seed, use: ex.run_within(
                pool, methods_for(pool, ds, "all", seed, use, _train_rows(pool)), **run_kw)))
    elif experiment == "unseen":
        for ds in datasets:
            pool = load_pool(data, ds)
            frames.append(over_seeds(lambda seed, use: ex.run_unseen(pool, {
                src: methods_for(pool, ds, src, seed, use, _train_rows(pool, OBJECT_SETS[ds][src]))
                for src in ("set1", "set2")}, **run_kw)))
    elif experiment == "cross":
        for src in datasets:
            tgt = "ycb" if src == "props" else "props"
            pool = load_pool(data, tgt)
            source_rows = lambda src=src: _train_rows(load_pool(data, src))()  # noqa: E731 (only without checkpoints)
            frames.append(over_seeds(lambda seed, use: ex.run_cross(
                src, pool, methods_for(pool, src, "all", seed, use, source_rows), **run_kw)))
    elif experiment == "pose":
        pool = load_pool(data, "ycb")

        def pose_one(seed: int, use: list[str]) -> pd.DataFrame:
            conf = confusions if seed == pretrain_seeds[0] else None
            return ex.run_pose(pool, methods_for(pool, "ycb", "all", seed, use, _train_rows(pool)),
                               confusions=conf, **run_kw)

        frames.append(over_seeds(pose_one))
    else:
        raise ValueError(f"unknown experiment {experiment!r}; valid: {', '.join(ex.EXPERIMENTS)}")
    results = pd.concat(frames, ignore_index=True)
    ex.write_results(results, out / f"{experiment}.csv")
    if confusions:
        ex.save_confusions(confusions, out / f"{experiment}_confusion.npz")
    return results, confusions


def _checkpoints_of(root: Path | None, dataset: str, subset: str, seed: int,
                    step: int | None) -> Callable[[str], Path]:
    """Objective → its checkpoint of (dataset, subset, pretraining seed) at ``step`` (None: the final one)."""
    return lambda objective: find_checkpoint(root, objective, dataset, subset, step, seed)


def _untrained_checkpoint(root: Path | None, objectives: Sequence[str], dataset: str, subset: str,
                          seed: int) -> Path | None:
    """The step-0 checkpoint of the first objective that kept one: the init every objective started from."""
    for objective in objectives:
        try:
            return find_checkpoint(root, objective, dataset, subset, 0, seed)
        except FileNotFoundError:
            continue
    return None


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
    root_seed: int
    finetune: bool
    probes: bool
    scratch_variants: bool

    def methods(self, pool: ex.EpisodePool, dataset: str, subset: str, seed: int, use: list[str],
                source_inputs: Callable[[], np.ndarray]) -> dict[str, ex.Method]:
        """``build_methods`` for ``use`` on ``pool``, pretrained on (dataset, subset) with ``seed``.

        ``source_inputs`` gives the source set's training inputs, read only when
        there is no checkpoint to take the input normaliser from.
        """
        ck = _checkpoints_of(self.checkpoints, dataset, subset, seed, self.pretrain_steps) if self.objectives else None
        norm = source_normalizer(ck, self.objectives, None if self.objectives else source_inputs())
        # Feature variants on the first pretraining seed only (the headline runs on every seed).
        seed_poolings = list(self.poolings if seed == self.first_seed else self.poolings[:1])
        random_ckpt = _untrained_checkpoint(self.checkpoints, self.objectives, dataset, subset, seed) if "random" in use else None
        return build_methods(use, pool, ck, cache_dir=self.cache, poolings=seed_poolings, device=self.device,
                             root_seed=self.root_seed, finetune=self.finetune, probes=self.probes, normalizer=norm,
                             random_checkpoint=random_ckpt, scratch_poolings=seed_poolings if self.scratch_variants else None)


def _over_seeds(run_one: Callable[[int, list[str]], pd.DataFrame], names: Sequence[str],
                pretrain_seeds: Sequence[int]) -> pd.DataFrame:
    """``run_one(seed, methods)`` on every pretraining seed; the baselines that never see one run only on the first."""
    import pandas as pd

    frames = []
    for i, seed in enumerate(pretrain_seeds):
        use = list(names) if i == 0 else [n for n in names if n not in BASELINES_WITHOUT_PRETRAINING]
        if use:
            frames.append(run_one(seed, use).assign(pretrain_seed=seed))
    first = frames[0]
    fixed = first[first["method"].map(_family).isin(BASELINES_WITHOUT_PRETRAINING)]
    frames += [fixed.assign(pretrain_seed=seed) for seed in pretrain_seeds[1:]]
    return pd.concat(frames, ignore_index=True)


def _train_rows(pool: ex.EpisodePool, classes: Sequence[int] | None = None) -> Callable[[], np.ndarray]:
    """A reader of ``pool``'s training inputs (of ``classes`` only, if given)."""
    def rows() -> np.ndarray:
        keep = ~np.asarray(pool.is_test)
        if classes is not None:
            keep &= np.isin(np.asarray(pool.object_id), list(classes))
        assert pool.inputs is not None
        return pool.inputs[keep]
    return rows


def _choose_headline(pool_of, datasets, objectives, checkpoints, pretrain_steps, cache, shots, seeds, config, root_seed,
                     out) -> str:
    """Chooses the headline pooling on validation carves of each dataset's training episodes (never test)."""
    import pandas as pd

    from cmtouch.evaluate import feature_choice
    from cmtouch.evaluate.features import POOLINGS

    if not objectives:
        raise ValueError("pooling 'auto' needs at least one objective to choose the feature with")
    frames = []
    for ds in datasets:
        pool = pool_of(ds)
        assert pool.inputs is not None
        ck = _checkpoints_of(checkpoints, ds, "all", 0, pretrain_steps)
        by_pooling: dict[str, dict[str, np.ndarray]] = {p: {} for p in POOLINGS}
        for obj in objectives:
            path = ck(obj)
            encoder = load_frozen_encoder(path)
            for p in POOLINGS:
                by_pooling[p][obj] = cached_features(encoder, path, pool.inputs, cache, pooling=p, device=config.device)
        frames.append(feature_choice.validation_results(
            pool, by_pooling, shots=list(shots), seeds=seeds, config=_replace_pooling(config), root_seed=root_seed))
    validation = pd.concat(frames, ignore_index=True)
    headline = feature_choice.choose(validation, POOLINGS)
    feature_choice.write_choice(out, headline, validation)
    print(f"headline episode feature (validation, never test): {headline}")
    return headline


def _replace_pooling(config: FewShotConfig) -> FewShotConfig:
    return dataclasses.replace(config, pooling="last")  # frozen features carry their pooling; the config's is unused
