"""What a notebook shows: figures inline, progress bars that read well.

Two cases, told apart automatically (no call needed in a notebook):

* an **interactive** kernel (JupyterLab, Jupyter Notebook, VS Code): figures
  saved with :func:`cmtouch.files.save_figure` are displayed inline, progress
  bars are ipywidgets bars (``tqdm.auto``);
* a **batch** kernel (papermill / nbclient, which execute with
  ``allow_stdin=False``): figures are displayed the same way (they are stored
  in the executed notebook), and progress bars become a *bounded text log* on
  stdout: one summary line per bar when it closes, plus a line at 25/50/75 %
  for a bar that runs longer than a minute. No widget (an executed copy
  holds no widget state, so a widget bar would read "Loading widget..."), no
  carriage-return spam, no red stderr strip.

Outside a kernel (scripts, tests, workers) nothing is displayed and tqdm is
left alone.

Overrides, for the odd case:

* ``CMTOUCH_PROGRESS=widget|text|auto`` (default ``auto``);
* ``CMTOUCH_SHOW_FIGURES=0|1`` (default: show inside a kernel);
* ``with figure_display(False): ...`` (e.g. a function that writes dozens of
  figures, of which the notebook shows a selection).

:func:`setup` runs when :mod:`cmtouch.paths` is first imported inside a kernel
(every notebook imports it in its first code cell); it is idempotent.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from collections.abc import Iterator

_SHOW_OVERRIDE: list[bool] = []  # stack of figure_display() states
_SETUP_DONE = False


def kernel():
    """The running IPython kernel's shell, or None (a plain script, a worker process)."""
    ip = sys.modules.get("IPython")
    if ip is None:
        return None
    try:
        shell = ip.get_ipython()
    except Exception:  # pragma: no cover
        return None
    if shell is None or getattr(shell, "kernel", None) is None:
        return None
    return shell


def is_batch() -> bool:
    """Whether this kernel is driven by papermill / nbclient rather than a person.

    nbclient executes every cell with ``allow_stdin=False``; JupyterLab (and the
    classic notebook, VS Code) with ``allow_stdin=True``. ``$CMTOUCH_PROGRESS``
    (``text`` / ``widget``) overrides the guess.
    """
    mode = os.environ.get("CMTOUCH_PROGRESS", "auto").lower()
    if mode in ("text", "batch"):
        return True
    if mode in ("widget", "interactive"):
        return False
    shell = kernel()
    if shell is None:
        return False
    k = shell.kernel
    allow = getattr(k, "_allow_stdin", None)
    if allow is None:
        try:
            allow = k.get_parent().get("content", {}).get("allow_stdin")
        except Exception:
            allow = None
    return allow is False


def showing_figures() -> bool:
    """Whether :func:`cmtouch.files.save_figure` displays what it saves."""
    if _SHOW_OVERRIDE:
        return _SHOW_OVERRIDE[-1]
    env = os.environ.get("CMTOUCH_SHOW_FIGURES")
    if env is not None and env.strip() != "":
        return env.strip().lower() not in ("0", "false", "no", "off")
    return kernel() is not None


@contextlib.contextmanager
def figure_display(enabled: bool) -> Iterator[None]:
    """Turns the inline display of saved figures on or off inside the block."""
    _SHOW_OVERRIDE.append(bool(enabled))
    try:
        yield
    finally:
        _SHOW_OVERRIDE.pop()


def _png_width(png: bytes) -> int | None:
    if png[:8] != b"\x89PNG\r\n\x1a\n" or len(png) < 24:
        return None
    return int.from_bytes(png[16:20], "big")


def show_png(png: bytes, dpi: float = 150.0) -> None:
    """Displays PNG bytes inline at about the size the inline backend would use (100 px / inch)."""
    from IPython.display import Image, display

    width = _png_width(png)
    display(Image(data=png, format="png", width=max(1, round(width * 100 / dpi)) if width else None))


# ----------------------------------------------------------------------------
# Progress bars.


def _text_tqdm_class():
    """A tqdm that logs a handful of whole lines to stdout (for executed notebooks)."""
    from tqdm.std import tqdm as std_tqdm

    class LogTqdm(std_tqdm):
        """Prints nothing while running, a line at 25/50/75 % once past a minute, one line at the end."""

        def __init__(self, *args, **kwargs):
            kwargs.setdefault("file", sys.stdout)
            kwargs["dynamic_ncols"] = False
            kwargs.setdefault("ncols", 100)
            kwargs["mininterval"] = max(float(kwargs.get("mininterval", 0) or 0), 5.0)
            self._quarters_logged = 0
            super().__init__(*args, **kwargs)

        def _log(self) -> None:
            self.fp.write(str(self).rstrip() + "\n")
            with contextlib.suppress(Exception):
                self.fp.flush()

        def display(self, msg=None, pos=None):  # noqa: D102 - tqdm API
            start = getattr(self, "start_t", None)  # unset while tqdm's __init__ draws the first frame
            if self.disable or not self.total or start is None or self._time() - start < 60:
                return True
            quarter = int(4 * self.n / self.total)
            if 0 < quarter < 4 and quarter > self._quarters_logged:
                self._quarters_logged = quarter
                self._log()
            return True

        def clear(self, nolock=False):  # no carriage returns in a log
            pass

        def close(self):
            if not self.disable:
                self._ema_dt = lambda: 0  # the final line gives the average rate
                self._log()
                self.fp = io.StringIO()  # tqdm's own close would redraw and add newlines
            return super().close()

    LogTqdm.__name__ = LogTqdm.__qualname__ = "tqdm"
    return LogTqdm


def configure_progress() -> str:
    """Points ``tqdm.auto.tqdm`` at the right bar for this kernel; returns ``"widget"``, ``"text"`` or ``"default"``.

    Library code does ``from tqdm.auto import tqdm`` at call time, so the choice
    made here applies to every bar of the notebook.
    """
    if kernel() is None and os.environ.get("CMTOUCH_PROGRESS", "auto").lower() not in ("text", "batch"):
        return "default"
    import tqdm.auto as tauto

    if is_batch():
        cls = _text_tqdm_class()
        mode = "text"
    else:
        try:
            import ipywidgets  # noqa: F401
            from tqdm.notebook import tqdm as cls
        except ImportError:  # no widgets: the plain text bar, without tqdm's IProgress warning
            from tqdm.std import tqdm as cls
        mode = "widget"
    tauto.tqdm = cls
    tauto.trange = lambda *a, **k: cls(range(*a), **k)
    with contextlib.suppress(ImportError):
        import tqdm.autonotebook as tan

        tan.tqdm = cls
        tan.trange = tauto.trange
    return mode


def setup() -> None:
    """Configures figures and progress bars for a notebook kernel (a no-op elsewhere; idempotent)."""
    global _SETUP_DONE
    if _SETUP_DONE or kernel() is None:
        return
    _SETUP_DONE = True
    configure_progress()
    import warnings

    # tqdm's "IProgress not found" (no ipywidgets) is the only warning a clean run would print.
    warnings.filterwarnings("ignore", message="IProgress not found")
