"""The README's scale-out steps, as written: Ray for collection, torchrun for pretraining.

Everything binds and talks to loopback (127.0.0.1) only.

- Ray (skipped where the ``ray`` extra is not installed; CI installs it):
  ``--executor ray`` without ``RAY_ADDRESS`` starts a private, loopback-bound
  instance with a token and writes the same shard bytes as the local
  executor; the README's ``ray get-auth-token --generate`` + ``ray start
  --head --node-ip-address=127.0.0.1`` + ``RAY_ADDRESS=… cmtouch collect
  --executor ray`` gives the same bytes again, and ``ray start --head``
  without a token exits 1 (Ray 2.61 requires one).
- torchrun: DDP at world size 2 on gloo, rendezvous on 127.0.0.1; the
  launcher's process group is killed with SIGKILL mid-run, the ranks die with
  it (they run in sessions of their own: ``cmtouch.train`` asks the kernel
  for that), and the rerun resumes to the same loss curve as an
  uninterrupted run.
"""

from __future__ import annotations

import glob
import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from cmtouch.collect import runner
from cmtouch.collect.config import CollectConfig
from cmtouch.collect.runner import collect

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[1]
LOOPBACK = ("127.0.0.1", "::ffff:127.0.0.1", "::1")
#: 2 props × 2 episodes (1 train + the 1-episode test split) × 10 steps, no frames.
TINY = {"dataset": "props", "per_class": 2, "classes": (0, 5), "episode_steps": 10, "render": False,
        "test_per_class": 1, "policy": "scripted"}
TINY_ARGS = ["--dataset", "props", "--per-class", "2", "--classes", "0,5", "--episode-steps", "10", "--no-render",
             "--test-per-class", "1", "--policy", "scripted"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _shas(d: str | Path) -> dict[str, str]:
    return {os.path.basename(p): hashlib.sha256(Path(p).read_bytes()).hexdigest()
            for p in sorted(glob.glob(os.path.join(d, "*.tfrecord")))}


def _clean_env(home: Path) -> dict[str, str]:
    """This process's environment without Ray's address / token, and with an empty $HOME."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_MODE",
                        runner.RAY_LOCAL_ONLY_ENV)}
    env.update(HOME=str(home), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def _inet_sockets(pids: set[int]) -> list:
    import psutil

    return [c for c in psutil.net_connections(kind="inet") if c.pid in pids]


@pytest.fixture(scope="module")
def local_shards(tmp_path_factory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("local")
    collect(CollectConfig(**TINY, workers=1), d, progress=False)
    shas = _shas(d)
    assert len(shas) == 4  # 2 classes × (train shard + test shard)
    return shas


# -- Ray ---------------------------------------------------------------------------


def test_ray_private_instance_is_loopback_with_token(local_shards, tmp_path, monkeypatch, one_ray_at_a_time):
    pytest.importorskip("ray")
    import psutil

    for k in ("RAY_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_MODE", runner.RAY_LOCAL_ONLY_ENV):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # No ~/.ray/auth_token: the executor makes its own.
    seen: dict = {}

    class Probe(runner.RayExecutor):
        def map(self, tasks):
            ctx = self.ray.get_runtime_context()
            seen["gcs"] = ctx.gcs_address
            seen["token"] = bool(os.environ.get("RAY_AUTH_TOKEN"))
            pids = {p.pid for p in psutil.Process().children(recursive=True)}
            seen["listen"] = {c.laddr.ip for c in _inet_sockets(pids) if c.status == psutil.CONN_LISTEN}
            seen["remote"] = {c.raddr.ip for c in _inet_sockets(pids | {os.getpid()}) if c.raddr}
            return super().map(tasks)

    monkeypatch.setattr(runner, "RayExecutor", Probe)
    collect(CollectConfig(**TINY, workers=2, executor="ray"), tmp_path / "ray", progress=False)
    assert _shas(tmp_path / "ray") == local_shards
    assert seen["gcs"].startswith("127.0.0.1:"), seen
    assert seen["token"], "the private instance runs with a token"
    assert seen["listen"] and seen["listen"] <= set(LOOPBACK), seen["listen"]
    assert seen["remote"] <= set(LOOPBACK), seen["remote"]
    # Nothing written to $HOME, and the environment is as it was.
    assert not (tmp_path / "home").exists()
    assert "RAY_AUTH_TOKEN" not in os.environ and runner.RAY_LOCAL_ONLY_ENV not in os.environ


def test_ray_start_head_as_in_the_readme(local_shards, tmp_path, one_ray_at_a_time):
    pytest.importorskip("ray")
    home = tmp_path / "home"
    home.mkdir()
    env = _clean_env(home)
    env[runner.RAY_LOCAL_ONLY_ENV] = "0"  # README: export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
    ray = str(BIN / "ray")
    temp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # Short: Ray's socket paths live under it.
    port = _free_port()
    head = [ray, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--include-dashboard=false",
            "--disable-usage-stats", "--num-cpus=2", f"--temp-dir={temp}"]
    try:
        # Without a token Ray 2.61 refuses to start a head node.
        r = subprocess.run(head, env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and "ray get-auth-token --generate" in r.stdout + r.stderr, r.stdout + r.stderr
        r = subprocess.run([ray, "get-auth-token", "--generate"], env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and (home / ".ray" / "auth_token").is_file(), r.stderr
        # --block keeps the head in the foreground, so the test stops exactly the processes it started
        # (`ray stop`, as in the README, stops every Ray process of this user).
        proc = subprocess.Popen(head + ["--block"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        try:
            deadline = time.time() + 120
            while time.time() < deadline:
                assert proc.poll() is None, "ray start --head exited"
                with socket.socket() as s:
                    if s.connect_ex(("127.0.0.1", port)) == 0:
                        break
                time.sleep(0.5)
            else:
                pytest.fail("the Ray head never listened on 127.0.0.1")
            out = tmp_path / "cli"
            r = subprocess.run([str(BIN / "cmtouch"), "collect", *TINY_ARGS, "--executor", "ray", "--workers", "2",
                                "--out", str(out), "--quiet"],
                               env={**env, "RAY_ADDRESS": f"127.0.0.1:{port}"}, capture_output=True, text=True,
                               timeout=300, cwd=ROOT)
            assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
            assert _shas(out) == local_shards
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=30)
    finally:
        shutil.rmtree(temp, ignore_errors=True)


# -- torchrun ------------------------------------------------------------------------


def _torchrun(out: Path, steps: int, port: int) -> list[str]:
    return [str(BIN / "torchrun"), "--nnodes=1", "--nproc-per-node=2", "--rdzv-backend=c10d",
            f"--rdzv-endpoint=127.0.0.1:{port}", "--local-addr=127.0.0.1", "--max-restarts=0",
            "-m", "cmtouch.train", "--objective", "cmc", "--synthetic", "4", "--steps", str(steps),
            "--out", str(out), "--batch", "2", "--seq-len", "12", "--vision-steps", "2", "--ckpt-every", "1",
            "--device", "cpu", "--threads", "1", "--no-progress"]


def _ddp_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR",
                                                            "MASTER_PORT", "TORCHELASTIC_RUN_ID")}
    env.update(GLOO_SOCKET_IFNAME="lo", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def test_torchrun_world_size_2_kill_and_resume(tmp_path):
    import psutil

    from cmtouch.train import list_checkpoints, read_loss_csv

    steps = 12
    env = _ddp_env()
    # Uninterrupted reference.
    r = subprocess.run(_torchrun(tmp_path / "ref", steps, _free_port()), env=env, capture_output=True, text=True,
                       timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    reference = [(s, loss) for s, loss, _ in read_loss_csv(tmp_path / "ref" / "loss.csv")]  # Not the seconds.
    assert [s for s, _ in reference] == list(range(1, steps + 1))

    # The same run, its launcher's process group killed with SIGKILL after step 3's checkpoint.
    out = tmp_path / "run"
    launcher = subprocess.Popen(_torchrun(out, steps, _free_port()), env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True, cwd=ROOT)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and not any(s >= 3 for s, _ in list_checkpoints(out)):
            assert launcher.poll() is None, "torchrun ended before it could be killed"
            time.sleep(0.05)
        ranks = [p for p in psutil.Process(launcher.pid).children(recursive=True)
                 if "cmtouch.train" in " ".join(p.cmdline())]
        assert len(ranks) == 2, ranks
        assert all(os.getpgid(p.pid) != launcher.pid for p in ranks)  # Their own sessions: killpg misses them.
        remote = {c.raddr.ip for c in _inet_sockets({launcher.pid, *(p.pid for p in ranks)}) if c.raddr}
        assert remote <= set(LOOPBACK), remote
        os.killpg(launcher.pid, signal.SIGKILL)
        launcher.wait(timeout=30)
        _, alive = psutil.wait_procs(ranks, timeout=20)
        assert not alive, f"ranks outlived their launcher: {alive}"
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
            launcher.wait(timeout=30)
    done = max(s for s, _ in list_checkpoints(out))
    assert 3 <= done < steps, done  # Killed mid-run.

    r = subprocess.run(_torchrun(out, steps, _free_port()), env=env, capture_output=True, text=True, timeout=300,
                       cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert [(s, loss) for s, loss, _ in read_loss_csv(out / "loss.csv")] == reference  # Bit-exact.
