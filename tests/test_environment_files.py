"""The exact environment: requirements.lock pins every dependency of pyproject.toml; environment.yml uses them."""

import re
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def _lock() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            name, _, version = line.partition("==")
            assert version, f"requirements.lock: {line!r} is not pinned with =="
            pins[re.sub(r"[-_.]+", "-", name).lower()] = version
    return pins


def test_every_dependency_is_pinned_in_the_lock_and_satisfies_its_range():
    from packaging.requirements import Requirement
    from packaging.specifiers import SpecifierSet
    from packaging.version import Version

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    pins = _lock()
    for dep in deps:
        req = Requirement(dep)
        name = re.sub(r"[-_.]+", "-", req.name).lower()
        assert name in pins, f"{req.name} (pyproject.toml) is missing from requirements.lock"
        version = Version(pins[name].split("+")[0])
        assert version in SpecifierSet(str(req.specifier)), f"lock pins {name}=={pins[name]}, pyproject asks {req.specifier}"


def test_the_dev_extra_is_pinned_in_the_lock_and_runtime_needs_no_test_tools():
    """`make install` installs the lock only: it must hold the test, lint and lab tools of the dev extra."""
    from packaging.requirements import Requirement
    from packaging.specifiers import SpecifierSet
    from packaging.version import Version

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    pins = _lock()
    dev = [Requirement(d) for d in project["optional-dependencies"]["dev"]]
    for req in dev:
        name = re.sub(r"[-_.]+", "-", req.name).lower()
        assert name in pins, f"{req.name} (dev extra) is missing from requirements.lock"
        assert Version(pins[name]) in SpecifierSet(str(req.specifier)), f"lock pins {name}=={pins[name]}, dev asks {req.specifier}"
    assert {"pytest", "jupyterlab", "ruff", "mypy"} <= {r.name for r in dev}
    runtime = {Requirement(d).name for d in project["dependencies"]}
    assert not runtime & {"pytest", "jupyterlab", "ruff", "mypy", "pre-commit", "nbstripout"}


def test_torch_is_pinned_to_the_cpu_build_everywhere():
    assert _lock()["torch"].startswith("2.13.0")
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert "torch==2.13.0" in deps  # a range would let pip pull a multi-GB CUDA build


def test_environment_yml_installs_the_lock_and_the_package():
    env = yaml.safe_load((ROOT / "environment.yml").read_text())
    assert "python=3.11" in env["dependencies"]
    pip = next(d["pip"] for d in env["dependencies"] if isinstance(d, dict) and "pip" in d)
    assert "-r requirements.lock" in pip and "-e ." in pip


def test_makefile_installs_from_the_lock():
    make = (ROOT / "Makefile").read_text()
    assert "pip install --quiet -r requirements.lock" in make
    assert "ipykernel install --sys-prefix --name cmtouch" in make
