"""The Makefile passes user values as single arguments: spaces, quotes and ';' never reach a shell line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HOSTILE = "smoke' ; touch X ; echo '"

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


@pytest.fixture
def checkout(tmp_path) -> tuple[Path, Path]:
    """The Makefile in a directory whose path has a space, a quote and a ';', with a python that logs its argv."""
    d = tmp_path / "bob's checkout; rm -rf x"
    d.mkdir()
    shutil.copy(ROOT / "Makefile", d / "Makefile")
    fake = tmp_path / "python"
    fake.write_text(f"#!{sys.executable}\nimport json, os, sys\n"
                    "with open(os.environ['ARGV_LOG'], 'a') as f:\n    f.write(json.dumps(sys.argv[1:]) + '\\n')\n")
    fake.chmod(0o755)
    return d, fake


def make(d: Path, fake: Path, *args: str) -> list[list[str]]:
    log = d / "argv.log"
    log.unlink(missing_ok=True)
    # -o install: the venv is not built here; PY: the logging stand-in for .venv/bin/python.
    subprocess.run(["make", "-s", "-o", "install", *args, f"PY={fake}"], cwd=d, check=True, timeout=60,
                   env=dict(os.environ, ARGV_LOG=str(log)))
    return [json.loads(line) for line in log.read_text().splitlines()]


def test_hostile_values_stay_single_arguments(checkout):
    d, fake = checkout
    assert make(d, fake, "reproduce", "DRY_RUN=1", f"PRESET={HOSTILE}") == [
        ["-m", "cmtouch.pipeline", "--preset", HOSTILE, "--dry-run"]]  # was: --dry-run went to `echo`
    run = str(d.parent / "bob's run; touch X")
    assert make(d, fake, "verify", f"COMPARE_ONLY={run}", "KEEP=yes", "PRESET=smoke") == [
        ["-m", "cmtouch.report.verify", "--preset", "smoke", "--compare-only", run, "--keep"]]
    assert make(d, fake, "record", "PRESET=a b") == [["-m", "cmtouch.report.notebook_record", "--preset", "a b"]]
    assert make(d, fake, "reproduce", "JOBS=1; touch X") == [
        ["-m", "cmtouch.pipeline", "--preset", "small", "--jobs", "1; touch X"]]  # refused by the pipeline
    assert make(d, fake, "reproduce", "JOBS=3") == [["-m", "cmtouch.pipeline", "--preset", "small", "--jobs", "3"]]
    assert make(d, fake, "reproduce") == [["-m", "cmtouch.pipeline", "--preset", "small"]]  # the defaults
    assert make(d, fake, "verify", "KEEP=0") == [["-m", "cmtouch.report.verify", "--preset", "small"]]
    assert not list(d.parent.rglob("X"))  # no value ran as a command
