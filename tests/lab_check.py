"""The notebooks as a person sees them: JupyterLab serves one, headless Chromium renders it.

``python tests/lab_check.py NOTEBOOK.ipynb [...]`` starts JupyterLab from
``.venv`` on a free port (its own temporary Jupyter dirs, a token, no kernel
started), opens each notebook in Chromium (``--headless --dump-dom`` with a
virtual-time budget) and counts the images JupyterLab rendered in the output
areas against the image outputs the notebook holds. Exit status 0 when every
notebook shows every image. ``make lab-check`` runs it through pytest
(``tests/test_lab_browser.py``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage"]


def chromium() -> str | None:
    """The Chromium binary, or None (``apt-get install -y chromium``)."""
    for name in (os.environ.get("CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def image_count(nb_path: Path) -> int:
    """Image outputs the notebook holds."""
    nb = json.loads(Path(nb_path).read_text())
    return sum(1 for c in nb["cells"] for o in c.get("outputs", []) if any(k.startswith("image/") for k in o.get("data", {})))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def jupyterlab(root_dir: Path, timeout: float = 120.0):
    """A JupyterLab server on ``root_dir``; yields ``(base_url, token)``."""
    port, token = _free_port(), "cmtouch-lab-check"
    tmp = Path(tempfile.mkdtemp(prefix="cmtouch-lab-"))
    env = {**os.environ, "JUPYTER_CONFIG_DIR": str(tmp / "config"), "JUPYTER_RUNTIME_DIR": str(tmp / "runtime"),
           "IPYTHONDIR": str(tmp / "ipython"), "JUPYTERLAB_WORKSPACES_DIR": str(tmp / "workspaces"),
           "JUPYTERLAB_SETTINGS_DIR": str(tmp / "settings")}
    jupyter = Path(sys.executable).parent / "jupyter"
    cmd = [str(jupyter), "lab", "--no-browser", f"--port={port}", "--ip=127.0.0.1",
           f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={root_dir}",
           "--ServerApp.disable_check_xsrf=True", f"--LabApp.workspaces_dir={tmp / 'workspaces'}"]
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        cmd.append("--allow-root")  # CI containers run as root
    log = open(tmp / "server.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + timeout
        while True:
            try:
                with urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=5) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.time() > deadline:
                log.flush()
                raise RuntimeError(f"JupyterLab did not start:\n{(tmp / 'server.log').read_text()[-3000:]}")
            time.sleep(0.5)
        yield base, token
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=20)
        except (ProcessLookupError, PermissionError):
            pass
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
        shutil.rmtree(tmp, ignore_errors=True)


def render(url: str, budget_ms: int = 60000, timeout: float = 240.0) -> str:
    """The DOM Chromium builds for ``url`` after ``budget_ms`` of virtual time."""
    binary = chromium()
    if binary is None:
        raise FileNotFoundError("chromium not found (apt-get install -y chromium)")
    with tempfile.TemporaryDirectory(prefix="cmtouch-chromium-") as profile:
        cmd = [binary, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--virtual-time-budget={budget_ms}",
               "--window-size=1280,4000", "--dump-dom", url]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0 and not done.stdout:
        raise RuntimeError(f"chromium failed ({done.returncode}): {done.stderr[-2000:]}")
    return done.stdout


OUTPUT_IMG = re.compile(r'<div[^>]*class="[^"]*jp-RenderedImage[^"]*"[^>]*>\s*<img\b[^>]*src="data:image/', re.S)


def rendered_images(dom: str) -> int:
    """``<img>`` elements JupyterLab rendered inside output areas (``jp-RenderedImage``)."""
    return len(OUTPUT_IMG.findall(dom))


def check(notebooks: list[Path], budget_ms: int = 60000) -> dict[str, tuple[int, int]]:
    """``{name: (images held, images rendered)}`` for notebooks in one directory, as JupyterLab shows them."""
    notebooks = [Path(p).resolve() for p in notebooks]
    root = notebooks[0].parent
    found = {}
    with jupyterlab(root) as (base, token):
        for nb in notebooks:
            rel = nb.relative_to(root).as_posix()
            dom = render(f"{base}/lab/tree/{rel}?token={token}&reset", budget_ms)
            found[nb.name] = (image_count(nb), rendered_images(dom))
    return found


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    bad = 0
    for name, (held, shown) in check([Path(a) for a in argv]).items():
        ok = held > 0 and shown >= held
        bad += not ok
        print(f"{'ok  ' if ok else 'FAIL'} {name}: {shown} of {held} images rendered by JupyterLab")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
