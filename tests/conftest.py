"""Shared test settings: headless EGL rendering, a per-session cache dir, one compute thread per test process."""

import os

import pytest

# `make test` runs two test processes side by side (pytest-xdist); two OpenMP threads each on 2 cores
# spin against each other (docs/under_load.md: an encoder pass 20x slower beside two busy processes),
# so every test process computes on one thread and idle OpenMP threads sleep.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("CMTOUCH_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".cache"))


@pytest.fixture
def one_ray_at_a_time():
    """Holds a machine-wide lock for the test: two Ray clusters from two test processes (pytest-xdist)
    could find each other (`ray.init` joins a running cluster; the README's `ray start` takes port 6379)."""
    import fcntl
    import tempfile

    with open(os.path.join(tempfile.gettempdir(), "cmtouch-tests-ray.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)

