"""``cmtouch collect``: arguments, reruns, refusal, and resume after SIGKILL."""

from __future__ import annotations

import glob
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cmtouch.collect import cli
from cmtouch.collect.config import CollectConfig
from cmtouch.collect.runner import collect
from cmtouch.data.layout import parse_shard_name
from cmtouch.data.tfrecord import iter_records

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _shas(d) -> dict[str, str]:
    return {os.path.basename(p): hashlib.sha256(Path(p).read_bytes()).hexdigest()
            for p in sorted(glob.glob(os.path.join(str(d), "*.tfrecord")))}


def _children(pid: int) -> list[int]:
    """Pids of the pool workers of a process (Linux /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmdline = Path(f"/proc/{entry}/cmdline").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid and "spawn_main" in cmdline:
            out.append(int(entry))
    return out


def test_usage_errors_exit_2(capsys):
    assert cli.main(["--help"]) == 0
    assert cli.main(["--dataset", "props", "--out", "x"]) == 2
    assert "per_class" in capsys.readouterr().err
    assert cli.main(["--dataset", "props", "--per-pose", "2", "--out", "x"]) == 2
    assert "ycb dataset only" in capsys.readouterr().err
    assert cli.main(["--dataset", "ycb", "--per-class", "100", "--classes", "teapot", "--out", "x"]) == 2
    assert "teapot" in capsys.readouterr().err
    assert cli.main(["--dataset", "moon", "--per-class", "3", "--out", "x"]) == 2
    assert not os.path.exists("x")


def test_arguments_map_to_config():
    args = cli.build_parser().parse_args(
        ["--dataset", "ycb", "--per-pose", "2", "--out", "d", "--classes", "mug,banana", "--seed", "3",
         "--workers", "2", "--policy", "random", "--executor", "ray", "--episode-steps", "9", "--no-render",
         "--shard-size", "7", "--test-per-class", "60"])
    c = cli.config_from_args(args)
    assert c == CollectConfig(dataset="ycb", per_pose=2, classes=(0, 4), seed=3, workers=2, policy="random",
                              executor="ray", episode_steps=9, render=False, shard_size=7, test_per_class=60)
    assert c.count_per_class == 120


def test_collect_rerun_and_refusal(tmp_path, capsys):
    out = str(tmp_path / "d")
    argv = ["--dataset", "props", "--per-class", "2", "--classes", "1,2", "--out", out, "--workers", "1",
            "--episode-steps", "6", "--no-render", "--test-per-class", "1", "--quiet"]
    assert cli.main(argv) == 0
    assert "4 episodes of 2 classes in 4 shards (complete)" in capsys.readouterr().out
    before = _shas(out)
    assert cli.main(argv) == 0  # Nothing to do.
    assert _shas(out) == before
    assert cli.main(argv[:-1] + ["--seed", "5", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "different collection" in err and "seed" in err
    assert cli.main(argv + ["--policy", "no-such-policy"]) == 1
    assert "unknown policy" in capsys.readouterr().err
    assert _shas(out) == before


@pytest.mark.slow  # a collection subprocess, killed and resumed (~14 s)
def test_resume_after_sigkill(tmp_path):
    """Kills a two-worker collector mid-run; the rerun completes it exactly."""
    out = tmp_path / "killed"
    argv = ["collect", "--dataset", "props", "--per-class", "4", "--classes", "3,9,20", "--out", str(out),
            "--workers", "2", "--episode-steps", "20", "--no-render", "--test-per-class", "1",
            "--shard-size", "2", "--quiet"]
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "cmtouch.cli", *argv], cwd=ROOT, env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    manifest = out / "manifest.json"
    listed: dict = {}
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                listed = json.loads(manifest.read_text())["shards"]
            except (FileNotFoundError, json.JSONDecodeError, KeyError):
                listed = {}
            if listed:
                break
            time.sleep(0.02)
        workers = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)  # The collector alone: its workers must notice and exit.
        proc.wait()
        gone_by = time.monotonic() + 30
        while time.monotonic() < gone_by and any(os.path.exists(f"/proc/{w}") for w in workers):
            time.sleep(0.1)
        orphans = [w for w in workers if os.path.exists(f"/proc/{w}")]
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # Whatever is left of the process group we started.
        except ProcessLookupError:
            pass
        proc.wait()
    assert workers and not orphans, f"workers {orphans} outlived the killed collector"
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]
    after_kill = json.loads(manifest.read_text())
    assert not after_kill["complete"] and 1 <= len(after_kill["shards"]) < 9
    # Nothing partial under a final name: every shard file is whole (listed or about to be).
    for path in glob.glob(str(out / "*.tfrecord")):
        records = list(iter_records(path))  # Raises on a truncated or corrupt file.
        _, _, start, end = parse_shard_name(path)
        assert len(records) == end - start, path
    # The same command again completes the dataset.
    assert cli.main(argv[1:]) == 0
    reference = tmp_path / "reference"
    collect(CollectConfig(dataset="props", per_class=4, classes=(3, 9, 20), workers=1, episode_steps=20,
                          render=False, test_per_class=1, shard_size=2), reference, progress=False)
    assert _shas(out) == _shas(reference) and len(_shas(out)) == 9  # per class: test k=0, then k=1-2, k=3
    data = json.loads(manifest.read_text())
    assert data["complete"] and data["counts"]["per_class"] == {"3": 4, "9": 4, "20": 4}
    assert not [n for n in os.listdir(out) if ".tmp-" in n]


@pytest.mark.parametrize("name", ["cracker box", "021_bleach_cleanser", "power_drill"])
def test_ycb_names(name):
    args = cli.build_parser().parse_args(["--dataset", "ycb", "--per-class", "61", "--out", "d", "--classes", name])
    assert len(cli.config_from_args(args).classes) == 1


def test_ray_missing_is_a_clear_error(tmp_path, capsys):
    import importlib.util

    if importlib.util.find_spec("ray") is not None:
        pytest.skip("ray is installed here (its backend is tested in test_collect_runner.py)")
    out = tmp_path / "r"
    assert cli.main(["--dataset", "props", "--per-class", "2", "--test-per-class", "1", "--out", str(out),
                     "--executor", "ray", "--quiet"]) == 1
    assert "needs the 'ray' package" in capsys.readouterr().err
    assert not out.exists()
