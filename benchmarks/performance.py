"""The performance page: each pipeline stage's rate against a limit measured in the same run.

``python benchmarks/performance.py [--quick] [--runs DIR] [--out docs/performance.md] [--note TEXT]``

Writes ``docs/performance.md`` and ``docs/performance.csv``. Every rate is set against a limit
measured in this process, on this machine, in the same run, so a loaded machine moves both and
their ratio stays meaningful (the page records the load average before and after):

* pretraining (CM-GEN and CMC, 8 × 50 windows, K = 10 vision frames): GFLOP/s of one optimizer step
  (FLOPs counted by ``torch.utils.flop_counter.FlopCounterMode``) against (a) the step's own
  convolution shapes run alone, forward + backward, and (b) a one-thread 2048² matmul;
* collection: control steps/s of :class:`cmtouch.sim.env.TouchEnv` against a raw ``mj_step``
  replay of the same controls from the same state; an episode with frames against
  ``benchmarks/sim_throughput.py``'s bare loop; render ms a frame against MuJoCo's renderer alone;
* few-shot: frozen-feature MLP fits/s at the small preset's recipe and their GFLOP/s;
* feature extraction: touch-encoder passes/s at batch 64 and 256 and their GFLOP/s;
* the small preset's stage times from its stage records (``runs/<preset>/.stages/*.json``).

Timing statistic: the best of N repetitions, for rates and limits alike — on a shared machine the
fastest repetition is the one that had the core, so best-of compares what the code does when it
runs. One torch thread throughout (the small preset's setting), fp32 unless the CPU runs bf16
natively (``cmtouch.train.resolve_precision("auto")``).
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import datetime
import json
import math
import os
import subprocess
import sys
import time
import types
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")  # llvmpipe: one core, like one collection worker

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling benchmarks, imported below

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import sim_throughput  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from cmtouch.evaluate.features import EXTRACT_BATCH_SIZE  # noqa: E402

#: Ratios below this get a "why not higher / what it would take" note (the issue's goal).
TARGET = 0.70
ROOT = Path(__file__).resolve().parents[1]
#: ISA flags that decide which kernels oneDNN / MKL can use.
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16")


@dataclasses.dataclass(frozen=True)
class Sizes:
    """How much work each measurement does (``FULL``, ``QUICK`` and tests' tiny sizes)."""

    reps: int = 5                 # repetitions per timing (best of)
    matmul_n: int = 2048          # side of the square fp32 matmul limit
    batch: int = 8                # pretraining B
    seq_len: int = 50             # pretraining T
    vision_steps: int = 10        # pretraining K
    objectives: tuple[str, ...] = ("cmc", "gen")
    env_cases: tuple[str, ...] = ("rigid prop", "YCB mug")  # keys of sim_throughput.CASES
    env_episodes: int = 2
    env_steps: int = 200
    frame_steps: int = 100        # steps of the with-frames episode
    render_frames: int = 100
    fewshot_classes: int = 48
    fewshot_shots: tuple[int, ...] = (1, 5, 20)
    fewshot_test_per_class: int = 10
    fewshot_dim: int = 256
    fewshot_steps: int = 300
    extract_episodes: int = 1440  # the small preset's props training pool (48 × 30)
    extract_steps: int = 200
    extract_batches: tuple[int, ...] = (EXTRACT_BATCH_SIZE, 256)


FULL = Sizes()
QUICK = Sizes(reps=2, env_cases=("rigid prop",), env_episodes=1, env_steps=100, frame_steps=30, render_frames=20,
              extract_episodes=128)


@dataclasses.dataclass(frozen=True)
class Row:
    """One line of the page: a stage's rate against one limit.

    Attributes:
      stage: what runs.
      work: the unit of work and its size.
      rate: the stage's rate, in ``unit``.
      limit: the limit's rate, in ``unit``.
      unit: e.g. ``GFLOP/s``, ``steps/s``, ``ms/frame``.
      limit_what: what the limit is.
      higher_is_better: False for times (``ms/frame``): the ratio is then limit / rate.
      extra: a second reading of the same measurement (e.g. fits/s next to GFLOP/s).
      note: why the ratio is not higher and what it would take (filled when below ``TARGET``).
    """

    stage: str
    work: str
    rate: float
    limit: float
    unit: str
    limit_what: str
    higher_is_better: bool = True
    extra: str = ""
    note: str = ""

    @property
    def ratio(self) -> float:
        """Share of the limit the stage reaches (1 = at the limit)."""
        return self.rate / self.limit if self.higher_is_better else self.limit / self.rate


# ----------------------------------------------------------------------------
# Timing and counting.


def best_seconds(fn: Callable[[], Any], reps: int, warmup: int = 0) -> float:
    """Best CPU time of ``reps`` calls of ``fn`` after ``warmup`` untimed ones.

    CPU seconds of this process (``time.process_time``, every thread: one torch thread, llvmpipe's
    rasteriser), not wall seconds: on a loaded machine the wall clock also counts the other
    processes' turns on the core, which says nothing about this code.
    """
    for _ in range(warmup):
        fn()
    best = math.inf
    for _ in range(max(1, reps)):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


@contextmanager
def cpu_clock(module: Any) -> Iterator[None]:
    """Makes a sibling benchmark's ``time.perf_counter`` read CPU time while it runs, like every other timing here."""
    saved = module.time
    module.time = types.SimpleNamespace(perf_counter=time.process_time)
    try:
        yield
    finally:
        module.time = saved


def _lstm_flops(x: Sequence[int], w_ih: Sequence[int], w_hh: Sequence[int], *_: Any, **__: Any) -> int:
    """FLOPs of one oneDNN LSTM layer: the input and hidden matmuls of every step (the gates' adds are not counted, as for any layer)."""
    steps_x_batch = int(x[0]) * int(x[1])
    return 2 * steps_x_batch * int(w_ih[0]) * (int(w_ih[1]) + int(w_hh[1]))


def _lstm_backward_flops(x: Sequence[int], w_ih: Sequence[int], w_hh: Sequence[int], *_: Any, **__: Any) -> int:
    """Backward of one LSTM layer: gradients of the inputs and of the weights, twice the forward."""
    return 2 * _lstm_flops(x, w_ih, w_hh)


def _flop_mapping() -> dict[Any, Any]:
    """FlopCounterMode's formulas for the ops it does not know: torch's CPU LSTM runs as oneDNN's ``mkldnn_rnn_layer``."""
    ops = torch.ops.aten
    mapping: dict[Any, Any] = {}
    if hasattr(ops, "mkldnn_rnn_layer"):
        mapping[ops.mkldnn_rnn_layer] = _lstm_flops
    if hasattr(ops, "mkldnn_rnn_layer_backward"):
        mapping[ops.mkldnn_rnn_layer_backward] = _lstm_backward_flops
    return mapping


def count_flops(fn: Callable[[], Any]) -> tuple[int, dict[str, int]]:
    """Total FLOPs of one call of ``fn`` and their split by op name."""
    with FlopCounterMode(display=False, custom_mapping=_flop_mapping()) as counter:
        fn()
    by_op = {str(op).split(".")[1] if "." in str(op) else str(op): int(n)
             for op, n in counter.get_flop_counts().get("Global", {}).items()}
    return int(counter.get_total_flops()), by_op


#: CPU flags of native bf16 arithmetic (without them oneDNN emulates bf16 with AVX-512 and converts).
BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def precision(isa: Sequence[str]) -> str:
    """The run's precision: bf16 where the CPU computes it natively (``BF16_FLAGS``), else fp32."""
    return "bf16" if any(f in isa for f in BF16_FLAGS) else "fp32"


def preset_precision() -> str:
    """What ``precision: auto`` (the small preset) resolves to on this CPU (``cmtouch.train.resolve_precision``)."""
    from cmtouch.train import resolve_precision

    return resolve_precision("auto", torch.device("cpu"))


@contextmanager
def autocast(prec: str) -> Iterator[None]:
    """bf16 autocast when the run's precision is bf16, else nothing."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=prec == "bf16"):
        yield


def matmul_gflops(n: int, reps: int, prec: str) -> float:
    """GFLOP/s of one ``n × n`` matmul on this thread, in the run's precision: the compute limit."""
    dtype = torch.bfloat16 if prec == "bf16" else torch.float32
    g = torch.Generator().manual_seed(0)
    a, b = (torch.randn(n, n, generator=g).to(dtype) for _ in range(2))
    out = torch.empty(n, n, dtype=dtype)
    sec = best_seconds(lambda: torch.mm(a, b, out=out), reps, warmup=1)
    return 2.0 * n**3 / sec / 1e9


# ----------------------------------------------------------------------------
# Pretraining.


@dataclasses.dataclass(frozen=True)
class StepMeasure:
    """One pretraining step and its convolutions run alone."""

    objective: str
    flops: int
    conv_flops: int
    seconds: float
    conv_seconds: float

    @property
    def gflops(self) -> float:
        return self.flops / self.seconds / 1e9

    @property
    def conv_gflops(self) -> float:
        return self.conv_flops / self.conv_seconds / 1e9


def _pretrain_setup(objective: str, sizes: Sizes, prec: str) -> tuple[nn.Module, torch.optim.Optimizer, Any]:
    """The model, optimizer and one batch of a pretraining run on synthetic paired episodes (no files)."""
    from cmtouch.data.synthetic import synthetic_paired_episodes
    from cmtouch.models.touch import Normalizer
    from cmtouch.train import CrossModalModel, EpisodeBatches, PretrainConfig

    cfg = PretrainConfig(objective=objective, batch_size=sizes.batch, seq_len=sizes.seq_len,
                         vision_steps=sizes.vision_steps, precision=prec, device="cpu", num_threads=1)
    source = EpisodeBatches(synthetic_paired_episodes(max(sizes.batch, 8), sizes.seq_len, seed=0), cfg)
    torch.manual_seed(0)
    model = CrossModalModel(cfg, Normalizer.from_arrays(source.touch))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    return model, opt, source.batch(0)


def _conv_calls(model: nn.Module, step: Callable[[], None]) -> list[tuple[nn.Conv2d, torch.Size, torch.memory_format, bool]]:
    """Each conv call of one step: (module, input shape, memory format, whether the input needs a gradient)."""
    calls: list[tuple[nn.Conv2d, torch.Size, torch.memory_format, bool]] = []

    def hook(mod: nn.Module, args: tuple[torch.Tensor, ...]) -> None:
        x = args[0]
        fmt = torch.channels_last if x.is_contiguous(memory_format=torch.channels_last) and x.shape[1] > 1 \
            else torch.contiguous_format
        calls.append((mod, x.shape, fmt, x.requires_grad))  # type: ignore[arg-type]

    handles = [m.register_forward_pre_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    try:
        step()
    finally:
        for h in handles:
            h.remove()
    return calls


def measure_pretrain_step(objective: str, sizes: Sizes, prec: str) -> StepMeasure:
    """FLOPs and best time of one optimizer step, and of the same step's conv shapes run alone (forward + backward)."""
    model, opt, hb = _pretrain_setup(objective, sizes, prec)

    def step() -> None:
        with autocast(prec):
            loss = model(hb.touch, hb.v_steps, hb.frames, torch.Generator().manual_seed(0))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    calls = _conv_calls(model, step)
    g = torch.Generator().manual_seed(0)
    inputs = [torch.randn(shape, generator=g).contiguous(memory_format=fmt).requires_grad_(needs)
              for _, shape, fmt, needs in calls]

    def convs() -> None:
        for (mod, *_), x in zip(calls, inputs):
            with autocast(prec):
                y = mod(x)
            y.backward(torch.ones_like(y))
        for p in model.parameters():
            p.grad = None

    flops, _ = count_flops(step)
    conv_flops, _ = count_flops(convs)
    seconds = best_seconds(step, sizes.reps)
    conv_seconds = best_seconds(convs, sizes.reps)
    return StepMeasure(objective, flops, conv_flops, seconds, conv_seconds)


def pretrain_rows(m: StepMeasure, matmul: float, sizes: Sizes, prec: str) -> list[Row]:
    """Two rows per objective: the step against its conv shapes and against the matmul."""
    name = {"gen": "CM-GEN", "cmc": "CMC"}.get(m.objective, m.objective)
    convs = "decoder" if m.objective == "gen" else "vision encoder"
    work = (f"one step, {sizes.batch}×{sizes.seq_len}, K={sizes.vision_steps}, {prec}: "
            f"{m.flops / 1e9:.2f} GFLOP ({m.conv_flops / m.flops:.0%} in the {convs}'s convs)")
    extra = f"{m.seconds * 1e3:.0f} ms a step"
    a = Row(f"pretraining {name}", work, m.gflops, m.conv_gflops, "GFLOP/s",
            f"the step's own conv shapes ({convs}) run alone, fwd+bwd", extra=extra)
    b = Row(f"pretraining {name}", work, m.gflops, matmul, "GFLOP/s", f"1-thread {sizes.matmul_n}² {prec} matmul",
            extra=extra)
    outside = 1.0 - m.conv_flops / m.conv_gflops / 1e9 / m.seconds
    a = dataclasses.replace(a, note=(
        f"the convs alone take {1 - outside:.0%} of the step's time; the other {outside:.0%} is the touch MLP + LSTM, "
        f"the objective's heads, autograd and Adam, at a lower rate. Higher takes a cheaper remainder (fewer, larger "
        f"ops outside the convs) or faster conv calls (issue 19's conv-call split)")
        if a.ratio < TARGET else "")
    b = dataclasses.replace(b, note=(
        f"the {convs}'s convs ({'16–256' if m.objective == 'gen' else '3–64'} channels on maps of 2–64 px) run at "
        f"{m.conv_gflops / matmul:.0%} of the matmul even alone: narrow convs move more memory per FLOP than a "
        f"{sizes.matmul_n}² matmul. Higher takes wider layers (another model), native bf16 (AMX), or a GPU") if b.ratio < TARGET else "")
    return [a, b]


# ----------------------------------------------------------------------------
# Collection.


@dataclasses.dataclass(frozen=True)
class PhysicsMeasure:
    """The environment and a raw replay of its controls, for one object."""

    case: str
    steps: int
    env_seconds: float
    replay_seconds: float
    max_state_diff: float


def _env_episode(env: Any, seed: int, obj: int, pose: int | None, steps: int,
                 rng: np.random.Generator) -> tuple[float, Any, np.ndarray, np.ndarray]:
    """One frame-less episode: its seconds, its start state, the servo controls it applied and its last joint state."""
    env.reset_to(seed, obj, pose)
    start = copy.copy(env.physics.data.ptr)
    controls = np.empty((steps, env.physics.model.ptr.nu))
    t0 = time.process_time()
    for i in range(steps):
        env.step(rng.uniform(-1.0, 1.0, 20))
        controls[i] = env.physics.data.ptr.ctrl
    seconds = time.process_time() - t0
    return seconds, start, controls, env.physics.data.ptr.qpos.copy()


def replay(model: Any, start: Any, controls: np.ndarray, substeps: int) -> tuple[float, np.ndarray]:
    """Raw ``mj_step`` replay of the controls from the start state: its seconds and last joint state."""
    d = copy.copy(start)
    t0 = time.process_time()
    for c in controls:
        d.ctrl[:] = c
        for _ in range(substeps):
            mujoco.mj_step(model, d)
    return time.process_time() - t0, d.qpos.copy()


def measure_physics(case: str, sizes: Sizes) -> PhysicsMeasure:
    """Frame-less episodes of :class:`TouchEnv`, each followed by the raw replay of its own controls (interleaved: load hits both)."""
    from cmtouch.sim.env import EnvConfig, TouchEnv
    from cmtouch.sim.scene import SUBSTEPS, parse_key

    dataset, cid = parse_key(sim_throughput.CASES[case])
    pose = 27 if dataset == "ycb" else None
    env = TouchEnv(EnvConfig(dataset=dataset, objects=(cid,), episode_steps=sizes.env_steps + 1, render=False), seed=0)
    rng = np.random.default_rng(0)
    env_best, replay_best, diff = math.inf, math.inf, 0.0
    _env_episode(env, 0, cid, pose, min(5, sizes.env_steps), rng)  # compile, caches
    for e in range(sizes.env_episodes):
        sec, start, controls, q_env = _env_episode(env, e, cid, pose, sizes.env_steps, rng)
        rsec, q_replay = replay(env.physics.model.ptr, start, controls, SUBSTEPS)
        env_best, replay_best = min(env_best, sec), min(replay_best, rsec)
        diff = max(diff, float(np.max(np.abs(q_env - q_replay))))
    env.close()
    return PhysicsMeasure(case, sizes.env_steps, env_best, replay_best, diff)


def physics_row(m: PhysicsMeasure) -> Row:
    """Control steps/s of the environment against the raw replay of the same controls."""
    from cmtouch.sim.scene import SUBSTEPS

    row = Row(f"collection physics, {m.case}", f"one control step ({SUBSTEPS} mj_step), no frames",
              m.steps / m.env_seconds, m.steps / m.replay_seconds, "steps/s",
              f"raw mj_step replay of the same controls (final joints within {m.max_state_diff:.1e} rad)",
              extra=f"{m.env_seconds / m.steps * 1e3:.2f} ms a step")
    return dataclasses.replace(row, note=(
        f"the env adds {1 / row.ratio - 1:.0%} of the physics per step: touch-grid read, observation dict, dm_control's "
        f"step wrapper and the instability check. Higher takes less Python work per control step in the env") if row.ratio < TARGET else "")


def measure_frames_episode(case: str, sizes: Sizes) -> tuple[float, float]:
    """Seconds of an episode with frames: ``sim_throughput``'s environment loop and its bare loop (same run)."""
    key = sim_throughput.CASES[case]
    env, bare = math.inf, math.inf
    with cpu_clock(sim_throughput):
        for _ in range(max(1, sizes.reps - 1)):  # interleaved: a load change hits both
            env = min(env, sim_throughput.env_loop(key, 1, sizes.frame_steps, True))
            bare = min(bare, sim_throughput.bare_loop(key, 1, sizes.frame_steps, True))
    return env, bare


def frames_row(case: str, env: float, bare: float, steps: int) -> Row:
    """Episodes with frames: the environment against the bare loop (16 mj_step + touch + render a step)."""
    row = Row(f"collection episode with frames, {case}", f"one {steps}-step episode, 64×64 frames",
              60.0 / env, 60.0 / bare, "episodes/min",
              "benchmarks/sim_throughput.py bare loop (mj_step + touch + render, no wrapper)",
              extra=f"{env / steps * 1e3:.2f} ms a step")
    return dataclasses.replace(row, note=(
        "the wrapper's share of an episode (observations, frame copies, dm_control) is larger than in the bare "
        "loop; see the physics and render rows for which part") if row.ratio < TARGET else "")


@dataclasses.dataclass(frozen=True)
class RenderMeasure:
    """Render times a frame: the environment's path, MuJoCo's renderer alone, and without MSAA."""

    case: str
    env_ms: float
    raw_ms: float
    no_msaa_ms: float
    offsamples: int


def measure_render(case: str, sizes: Sizes) -> RenderMeasure:
    """ms a frame of ``HandPhysics.render`` (what collection calls) and of ``mujoco.Renderer`` on the same model and state."""
    from cmtouch.sim.env import HandPhysics
    from cmtouch.sim.scene import CAMERA, IMAGE_SIZE, build_scene

    physics = HandPhysics(build_scene(sim_throughput.CASES[case]))
    m = physics.model.ptr
    d = physics.data.ptr
    mujoco.mj_forward(m, d)
    n = max(1, sizes.render_frames)

    def frames(render: Callable[[], Any]) -> Callable[[], None]:
        def run() -> None:
            for _ in range(n):
                render()
        return run

    raw = mujoco.Renderer(m, IMAGE_SIZE, IMAGE_SIZE)

    def raw_render() -> Any:
        raw.update_scene(d, camera=CAMERA)
        return raw.render()

    plain = copy.deepcopy(m)
    offsamples = int(m.vis.quality.offsamples)
    plain.vis.quality.offsamples = 0
    no_msaa = mujoco.Renderer(plain, IMAGE_SIZE, IMAGE_SIZE)

    def no_msaa_render() -> Any:
        no_msaa.update_scene(d, camera=CAMERA)
        return no_msaa.render()

    for render in (physics.render, raw_render, no_msaa_render):  # first frames: shaders, buffers
        render()
    env_s = best_seconds(frames(physics.render), sizes.reps)
    raw_s = best_seconds(frames(raw_render), sizes.reps)
    plain_s = best_seconds(frames(no_msaa_render), sizes.reps)
    raw.close()
    no_msaa.close()
    physics.close()
    return RenderMeasure(case, env_s / n * 1e3, raw_s / n * 1e3, plain_s / n * 1e3, offsamples)


def render_row(m: RenderMeasure) -> Row:
    """Render ms a frame against MuJoCo's renderer alone; the note says what dropping MSAA measured."""
    gl = os.environ.get("MUJOCO_GL", "")
    row = Row(f"render, {m.case}", f"one 64×64 frame ({gl}, {m.offsamples}× MSAA)", m.env_ms, m.raw_ms, "ms/frame",
              "mujoco.Renderer alone, same model and state", higher_is_better=False)
    note = (f"the renderer itself is the cost ({gl}; llvmpipe when no GPU); offsamples = 0 measured "
            f"{m.no_msaa_ms:.2f} ms ({m.env_ms / m.no_msaa_ms:.1f}× faster), edge pixels only: collections render "
            f"that way since the render-setting study (docs/render_setting.md); this row keeps MuJoCo's default")
    return dataclasses.replace(row, note=note if row.ratio < TARGET else f"at the renderer's rate. {note}")


# ----------------------------------------------------------------------------
# Few-shot and feature extraction.


def fewshot_data(sizes: Sizes, shots: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frozen features of ``shots`` training and the preset's test episodes per class: class means plus noise."""
    rng = np.random.default_rng(seed)
    c, f = sizes.fewshot_classes, sizes.fewshot_dim
    means = rng.normal(0.0, 1.0, (c, f)).astype(np.float32)

    def draw(k: int) -> tuple[np.ndarray, np.ndarray]:
        y = np.repeat(np.arange(c), k)
        return (means[y] + rng.normal(0.0, 2.0, (y.size, f))).astype(np.float32), y

    (xtr, ytr), (xte, yte) = draw(shots), draw(sizes.fewshot_test_per_class)
    return xtr, ytr, xte, yte


@dataclasses.dataclass(frozen=True)
class FitMeasure:
    """One frozen-feature few-shot fit."""

    shots: int
    flops: int
    seconds: float
    steps: int  # optimisation steps of the final fit (the longest of a group)
    used_validation: bool
    group: int = 1  # fits trained together (``fewshot_frozen_many``); flops and seconds are per fit

    @property
    def gflops(self) -> float:
        return self.flops / self.seconds / 1e9


def measure_fewshot(sizes: Sizes, shots: int, group: int = 1) -> FitMeasure:
    """FLOPs and best time per fit of ``group`` fits at the small preset's recipe, trained together.

    ``group`` 1 is one ``fewshot_frozen`` fit; more is the pipeline's batched path
    (``fewshot_frozen_many``), its tasks differing by seed (subsets and init) as a cell's fits do.
    """
    from cmtouch.evaluate.fewshot import FewShotConfig, FrozenTask, fewshot_frozen_many

    config = FewShotConfig(steps=sizes.fewshot_steps, lr=1e-3, batch_size=64, patience=3, num_threads=1,
                           fit_group=group)
    tasks = [FrozenTask(*fewshot_data(sizes, shots, seed), sizes.fewshot_classes, seed=seed) for seed in range(group)]
    results: list[Any] = []

    def fit() -> None:
        results[:] = fewshot_frozen_many(tasks, config=config)

    flops, _ = count_flops(fit)
    seconds = best_seconds(fit, max(1, sizes.reps - 1)) / group  # the counted fit was the warm-up
    return FitMeasure(shots, flops // group, seconds, max(r.steps for r in results),
                      any(r.used_validation for r in results), group=group)


def fewshot_row(m: FitMeasure, matmul: float, sizes: Sizes) -> Row:
    """GFLOP/s of a fit against the matmul limit; fits/s beside it."""
    shots = f"{m.shots} shot{'s' if m.shots > 1 else ''}"
    what = "one fit" if m.group == 1 else f"{m.group} fits trained together (the pipeline's batched group), per fit"
    recipe = (f"{what}: {shots} × {sizes.fewshot_classes} classes, "
              f"{sizes.fewshot_dim}-d, ≤{sizes.fewshot_steps} steps of batch 64, lr 1e-3"
              f"{' + early stop and refit' if m.used_validation else ''}: {m.flops / 1e9:.2f} GFLOP")
    stage = f"few-shot frozen MLP, {shots}" + ("" if m.group == 1 else f", batched × {m.group}")
    row = Row(stage, recipe, m.gflops, matmul, "GFLOP/s",
              f"1-thread {sizes.matmul_n}² fp32 matmul", extra=f"{1 / m.seconds:.2f} fits/s ({m.seconds:.2f} s a fit)")
    at_limit = m.flops / matmul / 1e9
    if m.group == 1:
        lever = ("The pipeline trains such fits in batched groups (stacked weights, torch.bmm under one Adam: "
                 "the row below), so each op does more work")
    else:
        lever = ("Each op now carries the group's members, but a 256-wide MLP on a 64-episode minibatch is still "
                 "small; larger groups measured slower once they outgrow the cache (issue 19: 0.91× at 81). Higher "
                 "takes larger minibatches or fewer, longer fits (another recipe)")
    return dataclasses.replace(row, note=(
        f"its FLOPs would take {at_limit * 1e3:.0f} ms at the matmul's rate; the other "
        f"{(m.seconds - at_limit) * 1e3:.0f} ms are per-op costs of many small steps (64 × 256 matmuls, autograd, "
        f"Adam over 6 tensors, Python). {lever}") if row.ratio < TARGET else "")


@dataclasses.dataclass(frozen=True)
class ExtractMeasure:
    """One pass of the touch encoder over a pool of episodes."""

    batch: int
    episodes: int
    steps: int
    flops: int
    seconds: float

    @property
    def gflops(self) -> float:
        return self.flops / self.seconds / 1e9


def measure_extraction(sizes: Sizes, batch: int, inputs: np.ndarray) -> ExtractMeasure:
    """FLOPs and best time of ``extract_poolings`` (every pooling from one pass) with an untrained touch encoder."""
    from cmtouch.evaluate.features import extract_poolings
    from cmtouch.models.touch import Normalizer, TouchEncoder

    torch.manual_seed(0)
    encoder = nn.Sequential(Normalizer.identity(inputs.shape[-1]), TouchEncoder(inputs.shape[-1]))

    def run() -> None:
        extract_poolings(encoder, inputs, batch_size=batch)

    flops, _ = count_flops(run)
    seconds = best_seconds(run, max(1, sizes.reps - 1))
    return ExtractMeasure(batch, inputs.shape[0], inputs.shape[1], flops, seconds)


def extraction_row(m: ExtractMeasure, matmul: float, sizes: Sizes, best: float) -> Row:
    """GFLOP/s of a pass against the matmul limit; passes/s beside it."""
    row = Row(f"feature extraction, batch {m.batch}",
              f"one pass: {m.episodes} episodes × {m.steps} steps, MLP + LSTM, every pooling: {m.flops / 1e9:.1f} GFLOP",
              m.gflops, matmul, "GFLOP/s", f"1-thread {sizes.matmul_n}² fp32 matmul",
              extra=f"{1 / m.seconds:.3f} passes/s ({m.seconds:.2f} s a pass)")
    return dataclasses.replace(row, note=(
        f"the LSTM runs {m.steps} dependent steps of [{m.batch}, 128] × [128, 512] matmuls, too small to reach the "
        f"matmul's rate, and its gates are element-wise work the count leaves out; the best batch here reaches "
        f"{best:.1f} GFLOP/s. " + (
            "This is the pipeline's batch (EXTRACT_BATCH_SIZE); higher takes fewer, larger matmuls per step "
            "(a fused LSTM kernel) or a GPU" if m.batch == EXTRACT_BATCH_SIZE else
            f"The pipeline extracts at batch {EXTRACT_BATCH_SIZE}, the measured best, once per weights and data")
    ) if row.ratio < TARGET else "")


# ----------------------------------------------------------------------------
# The preset's stage records and the machine.


def stage_times(runs: Path) -> list[tuple[str, float]] | None:
    """(stage, seconds) of each stage record under ``runs/.stages``; ``None`` when there is none."""
    records = sorted((runs / ".stages").glob("*.json")) if (runs / ".stages").is_dir() else []
    out: list[tuple[str, float]] = []
    for path in records:
        try:
            seconds = json.loads(path.read_text()).get("seconds")
        except (OSError, ValueError):
            continue
        if isinstance(seconds, (int, float)):
            out.append((path.stem, float(seconds)))
    return out or None


def cpu_info() -> tuple[str, list[str]]:
    """The CPU's model name and which of ``ISA_FLAGS`` it has (``manifest.machine_info``, from /proc/cpuinfo)."""
    from cmtouch.data.manifest import machine_info

    info = machine_info()
    flags = set((info["cpu_flags"] or "").split())
    return info["cpu_model"] or "unknown", [f for f in ISA_FLAGS if f in flags]


def uptime_line() -> str:
    """``uptime``'s line (load averages over 1, 5 and 15 minutes)."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return "load average: " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


# ----------------------------------------------------------------------------
# The page.


@dataclasses.dataclass(frozen=True)
class Results:
    """Everything the page shows."""

    rows: list[Row]
    limits: list[tuple[str, float, str]]
    header: dict[str, str]
    stages: list[tuple[str, float]] | None
    runs: Path
    seconds: float


def measure(sizes: Sizes, runs: Path, note: str = "", progress: Callable[[str], None] = print) -> Results:
    """Runs every measurement and returns the page's content."""
    from cmtouch.models.runtime import configure_cpu

    t_start = time.perf_counter()
    load_before = uptime_line()
    configure_cpu(1)
    model, isa = cpu_info()
    prec, auto = precision(isa), preset_precision()
    rows: list[Row] = []
    matmul_before = matmul_gflops(sizes.matmul_n, sizes.reps, prec)
    progress(f"matmul {sizes.matmul_n}²: {matmul_before:.1f} GFLOP/s")
    steps = [measure_pretrain_step(o, sizes, prec) for o in sizes.objectives]
    for s in steps:
        progress(f"pretraining {s.objective}: {s.gflops:.1f} GFLOP/s; its convs alone {s.conv_gflops:.1f}")
    from cmtouch.evaluate.fewshot import FIT_GROUP

    fits = [measure_fewshot(sizes, k, group) for group in (1, FIT_GROUP) for k in sizes.fewshot_shots]
    progress("few-shot: " + ", ".join(f"{f.shots} shots{'' if f.group == 1 else f' × {f.group}'} "
                                      f"{1 / f.seconds:.2f} fits/s" for f in fits))
    inputs = np.random.default_rng(0).normal(0, 1, (sizes.extract_episodes, sizes.extract_steps, 63)).astype(np.float32)
    extracts = [measure_extraction(sizes, b, inputs) for b in sizes.extract_batches]
    progress("extraction: " + ", ".join(f"batch {e.batch} {1 / e.seconds:.3f} passes/s" for e in extracts))
    matmul_after = matmul_gflops(sizes.matmul_n, sizes.reps, prec)
    matmul = max(matmul_before, matmul_after)
    # Few-shot fits and extraction run in fp32 whatever the pretraining precision: their limit is an fp32 matmul.
    matmul_fp32 = matmul if prec == "fp32" else matmul_gflops(sizes.matmul_n, sizes.reps, "fp32")
    for s in steps:
        rows += pretrain_rows(s, matmul, sizes, prec)
    rows += [fewshot_row(f, matmul_fp32, sizes) for f in fits]
    best_extract = max(e.gflops for e in extracts)
    rows += [extraction_row(e, matmul_fp32, sizes, best_extract) for e in extracts]
    for case in sizes.env_cases:
        ph = measure_physics(case, sizes)
        rows.append(physics_row(ph))
        env_s, bare_s = measure_frames_episode(case, sizes)
        rows.append(frames_row(case, env_s, bare_s, sizes.frame_steps))
        rows.append(render_row(measure_render(case, sizes)))
        progress(f"collection {case}: {rows[-3].rate:.0f} env steps/s vs {rows[-3].limit:.0f} replay; "
                 f"render {rows[-1].rate:.2f} ms/frame")
    limits = [(f"1-thread {sizes.matmul_n}² matmul ({prec}), start of run", matmul_before, "GFLOP/s"),
              (f"1-thread {sizes.matmul_n}² matmul ({prec}), after the compute rows", matmul_after, "GFLOP/s")]
    if prec != "fp32":
        limits.append((f"1-thread {sizes.matmul_n}² matmul (fp32), the few-shot and extraction rows' limit",
                       matmul_fp32, "GFLOP/s"))
    limits += [(f"{s.objective} step's conv shapes alone, fwd+bwd", s.conv_gflops, "GFLOP/s") for s in steps]
    cpus = os.cpu_count() or 1
    load = os.getloadavg()[0]
    header = {
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "CPU": f"{model} ({os.cpu_count()} logical CPUs)",
        "ISA flags": ", ".join(isa) or "none of " + ", ".join(ISA_FLAGS),
        "torch": f"{torch.__version__}, {torch.get_num_threads()} thread, precision {prec} "
                 f"({'bf16 native' if prec == 'bf16' else 'no ' + ' / '.join(BF16_FLAGS) + ': bf16 is not native'}); "
                 f"the small preset's `precision: auto` resolves to {auto} on this CPU"
                 f"{' (oneDNN reports bf16 support where it emulates it)' if auto != prec else ''}",
        "timing": "CPU seconds of this process (`time.process_time`), best of "
                  f"{sizes.reps} repetitions, rates and limits alike",
        "MuJoCo": f"{mujoco.__version__}, MUJOCO_GL={os.environ.get('MUJOCO_GL', '')}, "
                  f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', '')}",
        "mode": "quick" if sizes == QUICK else "full" if sizes == FULL else "custom sizes",
        "load before": load_before,
        "load after": uptime_line(),
        "loaded": (f"yes: load average {load:.1f} on {cpus} CPUs; CPU-time rates hold up, but shared caches "
                   f"and cores lower them" if load > 0.5 * cpus else f"no: load average {load:.1f} on {cpus} CPUs"),
    }
    if note:
        header["machine"] = note
    return Results(rows, limits, header, stage_times(runs), runs, time.perf_counter() - t_start)


def _fmt(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 100 else f"{x:.0f}"


def page_markdown(r: Results) -> str:
    """The page: header, the rows, the limits, the preset's stage times."""
    lines = ["# Performance: each stage against its limit, measured in one run", "",
             "Written by `make bench` (`benchmarks/performance.py`; `--quick` for the short version). Every limit is "
             "measured in the same run on the same machine, so the ratio is what the stage reaches of what this CPU "
             "allows; times are CPU seconds of this process, best of several repetitions (rates and limits alike). FLOPs are counted by "
             "`torch.utils.flop_counter.FlopCounterMode` (matmuls and convs; the LSTM's matmuls added; element-wise "
             "work not counted). Rows below 70 % of their limit say why and what it would take.", ""]
    lines += [f"- **{k}**: {v}" for k, v in r.header.items()]
    lines += [f"- **run time**: {r.seconds:.0f} s", ""]
    lines += ["| stage | work unit | rate | limit | ratio | also | why not higher / what it would take |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for row in r.rows:
        lines.append(f"| {row.stage} | {row.work} | {_fmt(row.rate)} {row.unit} | {_fmt(row.limit)} {row.unit}: "
                     f"{row.limit_what} | {row.ratio:.0%} | {row.extra} | {row.note} |")
    lines += ["", "## Limits measured in this run", "", "| limit | rate |", "| --- | --- |"]
    lines += [f"| {name} | {_fmt(v)} {unit} |" for name, v, unit in r.limits]
    try:
        shown = r.runs.resolve().relative_to(ROOT)
    except ValueError:
        shown = r.runs
    lines += ["", f"## Stage times of the preset (`{shown}`)", ""]
    if r.stages is None:
        lines.append(f"No stage records under `{shown}/.stages/` on this machine: the preset has not finished a "
                     f"stage here. Run `python benchmarks/performance.py --runs DIR` on a runs directory that has them.")
    else:
        total = sum(s for _, s in r.stages)
        lines += ["| stage | seconds | minutes | share |", "| --- | --- | --- | --- |"]
        lines += [f"| {name} | {s:.0f} | {s / 60:.1f} | {s / total:.0%} |" for name, s in r.stages]
        lines.append(f"| total | {total:.0f} | {total / 60:.1f} | 100% |")
    return "\n".join(lines) + "\n"


CSV_FIELDS = ("stage", "work", "rate", "unit", "limit", "limit_what", "ratio", "also", "note")


def write_page(r: Results, md: Path, csv_path: Path) -> None:
    """Writes the page and its CSV (one line per row, then one per preset stage, with ``unit`` = s and no limit)."""
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(page_markdown(r))
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for row in r.rows:
            w.writerow([row.stage, row.work, f"{row.rate:.6g}", row.unit, f"{row.limit:.6g}", row.limit_what,
                        f"{row.ratio:.4f}", row.extra, row.note])
        for name, s in r.stages or []:
            w.writerow([f"preset stage {name}", "the stage", f"{s:.1f}", "s", "", "", "", "", ""])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smaller sizes (< 3 min on 2 busy cores)")
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "small", help="a preset's runs directory (default runs/small)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "performance.md", help="the page; the CSV goes beside it")
    p.add_argument("--note", default="", help="what else ran on the machine (shown in the header)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    results = measure(QUICK if args.quick else FULL, args.runs, args.note,
                      progress=lambda s: print(s, flush=True))
    write_page(results, args.out, args.out.with_suffix(".csv"))
    print(f"wrote {args.out} and {args.out.with_suffix('.csv')} in {results.seconds:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
