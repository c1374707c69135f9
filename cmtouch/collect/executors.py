"""Executors: ordered, bounded-window maps of (class_id, k) → :class:`~cmtouch.collect.episode.EpisodeResult`.

Workers (local processes started with ``spawn`` — MuJoCo's EGL contexts and
``fork`` do not mix — or Ray tasks) each hold their own environments and
policy, compute one episode per task and return its serialized record; the
collector consumes the results in episode order through a bounded window.
"""

from __future__ import annotations

import collections
import concurrent.futures
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from cmtouch.collect.config import CollectConfig
from cmtouch.collect.episode import EpisodeResult, EpisodeWorker

# Results buffered ahead of the writer, per worker.
_WINDOW_PER_WORKER = 4

_PROCESS_WORKER: EpisodeWorker | None = None


def _init_process(config: CollectConfig, policy: str) -> None:
    global _PROCESS_WORKER
    _watch_parent(os.getppid())
    _PROCESS_WORKER = EpisodeWorker(config, policy)


def _watch_parent(parent: int) -> None:
    """Exits this worker when the collector dies (e.g. SIGKILL).

    A pool's workers otherwise outlive a killed parent, idle, holding their
    environments' memory. Re-parenting changes ``getppid``.
    """

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="cmtouch-parent-watch", daemon=True).start()


def _process_task(class_id: int, k: int) -> EpisodeResult:
    assert _PROCESS_WORKER is not None, "worker not initialised"
    return _PROCESS_WORKER.result(class_id, k)


def _ordered(submit: Callable[[tuple[int, int]], Any], get: Callable[[Any], EpisodeResult],
             tasks: Sequence[tuple[int, int]], window: int) -> Iterator[EpisodeResult]:
    """Yields results in task order, keeping at most ``window`` tasks in flight."""
    pending: collections.deque = collections.deque()
    it = iter(tasks)
    for task in it:
        pending.append(submit(task))
        if len(pending) >= window:
            break
    while pending:
        result = get(pending.popleft())
        nxt = next(it, None)
        if nxt is not None:
            pending.append(submit(nxt))
        yield result


class InlineExecutor:
    """Runs episodes in this process (``workers=1``)."""

    def __init__(self, config: CollectConfig, policy: str):
        self.worker = EpisodeWorker(config, policy)

    def map(self, tasks: Sequence[tuple[int, int]]) -> Iterator[EpisodeResult]:
        return (self.worker.result(c, k) for c, k in tasks)

    def close(self) -> None:
        self.worker.close()


class ProcessExecutor:
    """Local worker processes (``spawn``), one episode per task."""

    def __init__(self, config: CollectConfig, policy: str, workers: int):
        self.workers = workers
        self.pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_process, initargs=(config, policy),
        )

    def map(self, tasks: Sequence[tuple[int, int]]) -> Iterator[EpisodeResult]:
        return _ordered(lambda t: self.pool.submit(_process_task, *t), lambda f: f.result(),
                        tasks, self.workers * _WINDOW_PER_WORKER)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


_RAY_WORKERS: dict[str, EpisodeWorker] = {}


def _ray_task(config: CollectConfig, policy: str, class_id: int, k: int) -> EpisodeResult:
    # Ray reuses worker processes: keep one EpisodeWorker per (config, policy) in each.
    key = repr((config, policy))
    if key not in _RAY_WORKERS:
        _RAY_WORKERS.clear()
        _RAY_WORKERS[key] = EpisodeWorker(config, policy)
    return _RAY_WORKERS[key].result(class_id, k)


#: Ray's switch for a single-machine instance: with it off, every Ray process
#: (GCS, raylet, workers) advertises and listens on 127.0.0.1 instead of the
#: machine's network address (``ray._private.ray_constants.ENABLE_RAY_CLUSTER``).
RAY_LOCAL_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
_RAY_TOKEN_ENVS = ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH")
_RAY_LOCAL_TOKEN: list[str] = []  # One per process: Ray's token loader keeps the first it reads.


def _is_loopback(address: str) -> bool:
    host = address.split("://")[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("localhost", "::1") or host.startswith("127.")


class RayExecutor:
    """Ray tasks on the cluster at ``RAY_ADDRESS``, else on a private local instance.

    Without ``RAY_ADDRESS`` a fresh Ray instance is started for this
    collection and stopped with it (``address="local"``: an instance that
    ``ray start`` left running is not joined). It is bound to loopback (Ray's
    local-only mode, :data:`RAY_LOCAL_ONLY_ENV` = 0, node address
    127.0.0.1) and, since Ray 2.61 requires token authentication, given a
    token: the one the environment names (``RAY_AUTH_TOKEN``,
    ``RAY_AUTH_TOKEN_PATH``, or ``~/.ray/auth_token``), else a fresh random
    one held in this process's environment only (nothing is written to
    ``$HOME``). A ``RAY_ADDRESS`` on loopback (``ray start --head
    --node-ip-address=127.0.0.1`` in local-only mode, README "Scale-out")
    gets the local-only mode too, so the driver connects to 127.0.0.1 rather
    than to the machine's network address.
    """

    def __init__(self, config: CollectConfig, policy: str, workers: int | None):
        self.started = False
        self._saved_env: dict[str, str | None] = {}
        address = os.environ.get("RAY_ADDRESS") or None
        local = address is None or _is_loopback(address)
        if local:
            self._setenv(RAY_LOCAL_ONLY_ENV, "0")
        if address is None and not any(os.environ.get(k) for k in _RAY_TOKEN_ENVS) \
                and not os.path.isfile(os.path.expanduser("~/.ray/auth_token")):
            import secrets

            if not _RAY_LOCAL_TOKEN:
                _RAY_LOCAL_TOKEN.append(secrets.token_hex(32))
            self._setenv("RAY_AUTH_TOKEN", _RAY_LOCAL_TOKEN[0])
        import ray

        self.ray = ray
        if local:  # Read at call time by ray._private.services; also right if ray was imported earlier.
            from ray._private import ray_constants

            self._saved_cluster = ray_constants.ENABLE_RAY_CLUSTER
            ray_constants.ENABLE_RAY_CLUSTER = False
        try:
            if not ray.is_initialized():
                kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
                if address is None:
                    kwargs.update(address="local", num_cpus=workers or os.cpu_count() or 1,
                                  _node_ip_address="127.0.0.1")
                else:
                    kwargs["address"] = address
                ray.init(**kwargs)
                self.started = True
            self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
            self.task = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
            self.config_ref = ray.put(config)
            self.policy = policy
        except BaseException:
            self.close()
            raise

    def _setenv(self, key: str, value: str) -> None:
        self._saved_env.setdefault(key, os.environ.get(key))
        os.environ[key] = value

    def map(self, tasks: Sequence[tuple[int, int]]) -> Iterator[EpisodeResult]:
        submit = lambda t: self.task.remote(self.config_ref, self.policy, *t)
        return _ordered(submit, self.ray.get, tasks, self.workers * _WINDOW_PER_WORKER)

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()
            self.started = False
        if hasattr(self, "_saved_cluster"):
            from ray._private import ray_constants

            ray_constants.ENABLE_RAY_CLUSTER = self._saved_cluster
            del self._saved_cluster
        for key, value in self._saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        self._saved_env = {}
