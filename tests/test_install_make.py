"""`make install`'s torch build: the lock's CPU pin by default, a CUDA build (or the CPU build) from PyTorch's index."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from cmtouch import paths

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def planned(*args: str) -> list[str]:
    """The commands `make install` would run (dry run, every target considered stale)."""
    out = subprocess.run(["make", "-n", "-B", "install", *args], cwd=paths.ROOT, capture_output=True, text=True,
                         check=True, timeout=60)
    return [line for line in out.stdout.splitlines() if "pip install" in line or "torch.version.cuda" in line]


def test_default_on_a_machine_without_nvidia_driver_installs_the_lock_as_it_is() -> None:
    if shutil.which("nvidia-smi"):
        pytest.skip("an NVIDIA driver is present: the default is a CUDA build")
    lines = planned()
    assert any(line.endswith("-r requirements.lock") for line in lines)
    assert not any("download.pytorch.org" in line or "torch.version.cuda" in line for line in lines)


def test_a_cuda_tag_takes_torch_from_pytorchs_index_and_checks_it_has_cuda() -> None:
    version = next(line.split("==")[1].split("+")[0] for line in (paths.ROOT / "requirements.lock").read_text().splitlines()
                   if line.startswith("torch=="))
    lines = planned("TORCH=cu128")
    assert f'--index-url https://download.pytorch.org/whl/cu128 "torch=={version}+cu128"' in " ".join(lines)
    assert any("-r .venv/requirements-cu128.txt" in line for line in lines)  # the lock without its torch pin
    assert any("torch.version.cuda" in line for line in lines)


def test_the_cpu_build_from_pytorchs_index_for_machines_with_only_the_public_index() -> None:
    lines = planned("TORCH=cpu", "TORCH_FROM_INDEX=1")
    assert any("--index-url https://download.pytorch.org/whl/cpu" in line for line in lines)
    assert not any("torch.version.cuda" in line for line in lines)
