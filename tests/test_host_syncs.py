"""No host syncs in a pretraining step: every objective's loss, forward and backward, on the meta device.

The models and latents live on ``meta`` (shapes, no data), standing in for an
accelerator on this CPU-only machine. A dispatch mode sees every op: an op
whose tensors sit on two devices is a host ↔ device crossing (a copy; a
0-dim CPU tensor is a scalar argument, not a copy), and a read of a device
value on the host (``.item()``, ``int()``, ``bool()``, ``.cpu()``, ``.tolist()``)
is a host sync, which a meta tensor cannot serve, so the mode stops the step
there. Each objective may cross once a step (its indices, packed and sent
from the host) and never read the device back.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from cmtouch.models.vision import VisionEncoder
from cmtouch.objectives import OBJECTIVES, LatentBatch, get_objective
from cmtouch.objectives.common import to_device

META = torch.device("meta")


class HostSyncError(RuntimeError):
    """A device value was read on the host."""


@dataclass
class Crossings(TorchDispatchMode):
    """Records ops that mix devices (copies) and host reads of device values (syncs)."""

    copies: list[str] = field(default_factory=list)
    syncs: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        super().__init__()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        kwargs = kwargs or {}
        tensors = [t for t in tree_flatten((args, kwargs))[0] if isinstance(t, torch.Tensor)]
        if _reads_back(func, args, kwargs, tensors):
            self.syncs.append(str(func))
            raise HostSyncError(f"a device value read on the host ({func})")
        out = func(*args, **kwargs)
        outs = [t for t in tree_flatten(out)[0] if isinstance(t, torch.Tensor)]
        if len({t.device for t in tensors + outs if not (t.device.type == "cpu" and t.dim() == 0)}) > 1:
            self.copies.append(str(func))
        return out


def _reads_back(func: object, args: tuple, kwargs: dict, tensors: list[torch.Tensor]) -> bool:
    """Whether an op brings a device value to the host: a scalar read or a copy to the CPU."""
    aten = torch.ops.aten
    on_device = [t.device.type != "cpu" for t in tensors]
    if func is aten._local_scalar_dense.default:
        return on_device[0]
    if func is aten._to_copy.default:
        return on_device[0] and torch.device(kwargs.get("device") or tensors[0].device).type == "cpu"
    if func is aten.copy_.default:
        return not on_device[0] and on_device[1]
    return False


def _step(name: str, steps_on: torch.device, B: int = 4, T: int = 30, K: int = 10, D: int = 16) -> Crossings:
    """One loss forward + backward of ``name`` on meta latents; returns what crossed."""
    torch.manual_seed(0)
    objective = get_objective(name, latent_dim=D, head_hidden=12, decoder_channels=(4, 4)).to(META)
    g = torch.Generator().manual_seed(0)
    v_steps = torch.stack([torch.randperm(T, generator=g)[:K].sort().values for _ in range(B)]).to(steps_on)
    x = torch.empty(B, T, D, device=META, requires_grad=True)
    v = torch.empty(B, K, D, device=META, requires_grad=True) if objective.uses_vision else None
    frames = torch.empty(B, K, 8, 8, 3, dtype=torch.uint8, device=META) if objective.uses_frames else None
    mode = Crossings()
    with mode:
        loss = objective(LatentBatch(x=x, v_steps=v_steps, v=v, frames=frames), torch.Generator().manual_seed(1))
        loss.backward()
    assert x.grad is not None and x.grad.device == META
    return mode


@pytest.mark.parametrize("name", OBJECTIVES)
def test_host_steps_cross_once_and_never_sync(name: str) -> None:
    """The trainer's path: ``v_steps`` on the host, latents on the device."""
    mode = _step(name, torch.device("cpu"))
    assert mode.syncs == []
    assert len(mode.copies) <= 1, mode.copies


@pytest.mark.parametrize("name", OBJECTIVES)
def test_device_steps_cross_at_most_once_and_never_sync(name: str) -> None:
    """``v_steps`` already on the device (e.g. moved there by DDP): at most the draws of a host generator cross."""
    mode = _step(name, META)
    assert mode.syncs == []
    assert len(mode.copies) <= 1, mode.copies


def test_vision_encoder_runs_on_meta_without_crossings() -> None:
    enc = VisionEncoder(16, (4, 8)).to(META)
    mode = Crossings()
    with mode:
        enc(torch.empty(2, 3, 64, 64, 3, dtype=torch.uint8, device=META)).sum().backward()
    assert mode.copies == [] and mode.syncs == []


def test_the_counter_sees_copies_and_syncs() -> None:
    """The mode is not blind: a host index on a device tensor, ``.item()`` and ``.cpu()`` are caught."""
    x = torch.empty(3, 4, device=META)
    mode = Crossings()
    with mode:
        x.index_select(0, torch.tensor([0, 2]).to(META))
        to_device([torch.tensor([1]), torch.tensor([2, 3])], META)  # two tensors, one copy
    assert len(mode.copies) == 2
    for read in (lambda: x.sum().item(), lambda: x.cpu(), lambda: bool((x > 0).any())):
        with pytest.raises(HostSyncError), Crossings():
            read()
