"""Where a run computes: its device and precision, and the torchrun process group it joins.

Under ``torchrun`` (``WORLD_SIZE`` > 1) every rank joins the process group (NCCL on CUDA, gloo on
CPU), wraps the model in DistributedDataParallel and draws its own batches (``rank`` is part of the
seed: i.i.d. sampling with replacement, the counterpart of a DistributedSampler for a sampler that
never runs out); the effective batch is B × world_size sequences. Rank 0 writes checkpoints and the
loss curve (its own local loss). Only world_size = 1 with gloo is tested here.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn

from cmtouch.models.runtime import configure_cpu
from cmtouch.train.config import PretrainConfig


@dataclass(frozen=True)
class DistInfo:
    """Process-group facts of this process."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    initialized_here: bool = False


def init_distributed(force: bool | None = None, device_type: str = "cpu") -> DistInfo:
    """Joins the torchrun process group when ``WORLD_SIZE`` > 1 (or ``force``).

    Args:
      force: True to init even with WORLD_SIZE = 1 (tests), False never, None auto.
      device_type: "cuda" selects NCCL, else gloo.

    Returns:
      Rank facts; ``initialized_here`` says whether the caller must destroy the group.
    """
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    use = world > 1 if force is None else force
    if not use:
        return DistInfo()
    if dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")), False)
    dist.init_process_group(backend="nccl" if device_type == "cuda" else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")), True)


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` → ``bf16`` where the device computes bf16 natively (CUDA with bf16, a CPU with AMX or
    AVX512-BF16), else ``fp32``; other values are returned as they are.

    Native, not emulated: oneDNN's own check (``_is_mkldnn_bf16_supported``)
    also says yes on AVX-512 CPUs without bf16 instructions, where bf16 is
    emulated and slower than fp32 (docs/deviations.md, "precision").
    """
    if precision != "auto":
        return precision
    if device.type == "cuda":
        # Native bf16 only (Ampere and newer): with emulation counted, V100 / T4 would say yes and run slower.
        return "bf16" if torch.cuda.is_bf16_supported(including_emulation=False) else "fp32"
    return "bf16" if cpu_has_native_bf16() else "fp32"


def cpu_has_native_bf16() -> bool:
    """Whether this CPU has bf16 instructions (AVX512-BF16 or AMX tiles), as torch's CPU probe reports."""
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # an older torch without the probes: do not guess
        return False


def resolve_device(config: PretrainConfig, local_rank: int) -> torch.device:
    """The device of ``config.device`` for this rank (``cuda`` is the rank's own GPU, ``auto`` a GPU when one is
    visible); a GPU gets :func:`tune_cuda`. A GPU asked of a CPU-only torch is a ValueError saying how to install."""
    if config.device == "auto":
        device = torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    elif config.device.startswith("cuda") and not torch.cuda.is_available():
        why = ("this torch is a CPU build (torch.version.cuda is None): install a CUDA build, e.g. "
               "`make install TORCH=cu126`" if torch.version.cuda is None else "no GPU is visible to this process")
        raise ValueError(f"PretrainConfig: device {config.device!r} requested but {why}")
    else:
        device = torch.device(f"cuda:{local_rank}") if config.device == "cuda" else torch.device(config.device)
    if device.type == "cuda":
        tune_cuda()
    return device


def tune_cuda() -> None:
    """TF32 matmuls / convs and cuDNN's autotuner: the usual speed settings on Ampere and newer (docs/deviations.md).

    Both trade bit-reproducibility across GPUs for speed; the CPU path is untouched.
    """
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.backends.cudnn.benchmark = True


@dataclass(frozen=True)
class Placement:
    """Where this process trains: its device and its place in the process group."""

    device: torch.device
    dist: DistInfo


@contextlib.contextmanager
def placed(config: PretrainConfig, distributed: bool | None) -> Iterator[Placement]:
    """Resolves the device, joins the process group (``distributed``: see :func:`init_distributed`) and sets the
    torch threads (and, with ``config.deterministic``, :func:`deterministic_kernels`); leaves the group again, if
    it was joined here, and restores the kernel settings, however the block ends."""
    with deterministic_kernels(config.deterministic):
        device = resolve_device(config, int(os.environ.get("LOCAL_RANK", "0")))
        if config.deterministic:
            torch.backends.cudnn.benchmark = False  # after tune_cuda: the autotuner picks kernels by timing
        dist_info = init_distributed(distributed, device.type)
        if device.type == "cuda":
            torch.cuda.set_device(device)
        configure_cpu(config.num_threads)
        try:
            yield Placement(device, dist_info)
        finally:
            if dist_info.initialized_here:
                import torch.distributed as dist

                dist.destroy_process_group()


@contextlib.contextmanager
def deterministic_kernels(on: bool) -> Iterator[None]:
    """With ``on``: deterministic kernels only (``torch.use_deterministic_algorithms``; an op without one raises),
    cuDNN deterministic and its autotuner off, and ``CUBLAS_WORKSPACE_CONFIG=:4096:8`` (which cuBLAS reads when
    CUDA initialises, so it is set first; a value already in the environment is kept). Everything is restored
    afterwards except the environment variable, which a CUDA context that started meanwhile has already read."""
    if not on:
        yield
        return
    saved = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
             torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark)
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True)
    torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(saved[0], warn_only=saved[1])
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = saved[2], saved[3]


def data_parallel(model: nn.Module, dist_info: DistInfo) -> nn.Module:
    """``model`` wrapped in DistributedDataParallel when this process is in a process group, else itself.

    ``device_ids`` stays None on a GPU too (allowed for a single-device module): with it, DDP would copy every
    tensor input to the GPU, ``v_steps`` included, which must stay on the host (the objectives sample pairs and
    check indices there without a device sync). The loop moves touch and frames itself (``Run.optimize``).
    """
    if dist_info.world_size > 1 or dist_info.initialized_here:
        from torch.nn.parallel import DistributedDataParallel

        return DistributedDataParallel(model, device_ids=None)
    return model


def die_with_launcher() -> bool:
    """In a torchrun rank on Linux, has the kernel kill this process when its launcher dies; False when the
    launcher is already gone (the rank should exit), True otherwise (also outside torchrun).

    torchrun starts each rank in a session of its own, so a signal to the launcher's process group never
    reaches the ranks: torchrun forwards SIGTERM / SIGINT itself, but a launcher killed otherwise (SIGKILL,
    OOM) would leave them training. Checkpoints are written atomically and the directory lock is an flock,
    so a killed rank leaves nothing to clean: rerun to resume.
    """
    if "TORCHELASTIC_RUN_ID" not in os.environ or not sys.platform.startswith("linux"):
        return True
    import ctypes
    import signal

    launcher = os.getppid()
    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # torchrun's SIGTERM ends a rank at once, even mid-collective.
    return not (launcher == 1 or os.getppid() != launcher)  # False: it died before the request took effect.
