"""The stages' kernels: Unix-socket transport, clean-up after a stage or a kill, and signals that end a run."""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import signal
import stat
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from cmtouch.files import pid_alive

#: Set by SIGINT / SIGTERM (see :func:`interruptible`): kernels are then killed, not asked to shut down.
INTERRUPTED: list[int] = []
#: Kernel managers of this process whose kernels may still run, each with the thread that started it
#: (see :func:`stop_kernels`): stages that run side by side in threads stop only their own kernel.
_KERNEL_MANAGERS: list[tuple[int, Any]] = []
_KERNEL_MANAGERS_LOCK = threading.Lock()
#: One socket prefix per kernel: jupyter_client picks ipc "ports" as the first free ``<ip>-<n>`` names,
#: which two kernels starting at once in one process would both pick (the kernel creates them later).
_KERNEL_NUMBER = itertools.count()
_SOCKET_RE = re.compile(r"^cmtouch-kernel-(?P<pid>\d+)(-k\d+)?-\d+$")


def socket_kernel_manager() -> type:
    """A kernel manager whose kernels talk over Unix sockets, not TCP.

    With TCP the kernel opens ports on the machine that any local user can reach, and
    ipykernel ≥ 7 prints a warning about it into the log of every stage. The socket files
    go to the temporary directory (short paths: a socket path is limited to ~100 bytes)
    and are removed by jupyter_client when the kernel stops, and by :func:`stop_kernels`
    when it is killed. After an interrupt the kernel is killed at once: asked to shut down
    while a cell runs, it would print a ``ZMQError`` traceback on the way out.
    """
    from jupyter_client.manager import AsyncKernelManager

    class SocketKernelManager(AsyncKernelManager):
        def __init__(self, **kwargs: Any) -> None:
            kwargs.setdefault("transport", "ipc")
            kwargs.setdefault("ip", os.path.join(tempfile.gettempdir(),
                                                 f"cmtouch-kernel-{os.getpid()}-k{next(_KERNEL_NUMBER)}"))
            super().__init__(**kwargs)
            with _KERNEL_MANAGERS_LOCK:
                _KERNEL_MANAGERS.append((threading.get_ident(), self))

        async def start_kernel(self, **kw: Any) -> None:  # type: ignore[override]
            if INTERRUPTED:  # a stage thread that reaches its start after the interrupt killed every kernel
                raise RuntimeError("interrupted: no kernel starts")
            await super().start_kernel(**kw)

        async def shutdown_kernel(self, now: bool = False, restart: bool = False) -> None:  # type: ignore[override]
            await super().shutdown_kernel(now=now or bool(INTERRUPTED), restart=restart)

    return SocketKernelManager


def stop_kernels(every_thread: bool = False) -> None:
    """Kills the kernels that this thread (``every_thread``: this process) started and that still run, and
    removes their files (connection file, sockets): after a stage, and above all after an interrupt, which
    may leave papermill no time to."""
    me = threading.get_ident()
    with _KERNEL_MANAGERS_LOCK:
        mine = [km for owner, km in _KERNEL_MANAGERS if every_thread or owner == me]
        _KERNEL_MANAGERS[:] = [(owner, km) for owner, km in _KERNEL_MANAGERS if not (every_thread or owner == me)]
    for km in mine:
        proc = getattr(getattr(km, "provisioner", None), "process", None)
        if proc is not None and proc.poll() is None:
            proc.kill()
            with contextlib.suppress(Exception):
                proc.wait(timeout=10)
        for cleanup in ("cleanup_connection_file", "cleanup_ipc_files"):
            with contextlib.suppress(Exception):
                getattr(km, cleanup)()
    remove_kernel_sockets()


def remove_kernel_sockets() -> list[Path]:
    """Removes the kernel socket files (``cmtouch-kernel-<pid>-k<kernel>-<n>`` in the temporary directory)
    of this process that no live kernel of it uses, and those of pipelines that are not alive (killed with SIGKILL); returns what it removed.

    Another pipeline's socket is removed only when its pid is gone and nothing listens on it (a pid
    namespace that shares the temporary directory hides live pids)."""
    removed = []
    tmp = Path(tempfile.gettempdir())
    with _KERNEL_MANAGERS_LOCK:
        live = {str(getattr(km, "ip", "")) for _, km in _KERNEL_MANAGERS}  # another thread's running stage
    for path in tmp.glob("cmtouch-kernel-*-*"):
        m = _SOCKET_RE.match(path.name)
        if m is None or str(path).rpartition("-")[0] in live:
            continue
        pid = int(m["pid"])
        try:
            if not stat.S_ISSOCK(path.lstat().st_mode):
                continue
            if pid != os.getpid() and (pid_alive(pid) or _listening(path)):
                continue
            path.unlink()
        except OSError:
            continue
        removed.append(path)
    return removed


def _listening(path: Path) -> bool:
    """Whether a process accepts connections on the Unix socket ``path``."""
    import socket

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        try:
            s.connect(str(path))
        except OSError:
            return False
        return True


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """SIGINT and SIGTERM raise ``KeyboardInterrupt`` in the main thread, once; the kernels are then killed.

    Without it SIGTERM ends the process at once, leaving its kernel's sockets behind. A second
    signal during the clean-up is ignored (it would interrupt the clean-up). ``INTERRUPTED`` holds the
    signal's number, for the exit status (128 + n).
    """
    INTERRUPTED.clear()

    def quiet(signum: int, frame: Any) -> None:
        pass

    def handler(signum: int, frame: Any) -> None:
        INTERRUPTED.append(signum)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, quiet)
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def exit_status() -> int:
    """128 + the number of the signal that interrupted the run (SIGINT when none was caught)."""
    return 128 + (INTERRUPTED[0] if INTERRUPTED else signal.SIGINT)
