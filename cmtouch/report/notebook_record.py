"""A record to read without running anything: a preset's executed notebooks, committed.

:func:`export_record` copies the executed notebooks of ``runs/<preset>/`` into
``figures/<preset>/notebooks/`` (GitHub and JupyterLab render them with their
pictures), cleaned for reading and for git:

* consecutive stream outputs are merged, carriage-return redraws collapsed to
  their last state, and a stream longer than ``max_stream_lines`` keeps its
  head and tail;
* widget views (which need a live kernel) and their saved state are dropped,
  as are per-cell timing metadata (they would change every run);
* images stay; if the record exceeds ``max_total_mb``, the largest PNGs are
  downscaled until it fits, and a record that still does not fit is an error;
* paths are the repository's, not the writing machine's: the injected
  ``artifacts_dir`` / ``out_dir`` (and every output line that names them or
  the checkout they ran in) become relative to the repository, or the
  preset's defaults (``artifacts/<preset>``, ``figures/<preset>``) when they
  lay outside it, so the record names no directory a reader does not have.

An ``index.md`` beside them lists each notebook with its size, image count and
run time. Only files this function writes are replaced or removed there.

From the command line: ``python -m cmtouch.report.notebook_record --preset small``.
"""

from __future__ import annotations

import argparse
import base64
import copy
import io
import json
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

from cmtouch.files import atomic_write_text
from cmtouch.paths import ROOT, figures_dir
from cmtouch.paths import runs_dir as default_runs_dir

WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"
WIDGET_STATE = "application/vnd.jupyter.widget-state+json"
MARKER = "<!-- written by cmtouch.report.notebook_record -->"


class RecordTooLarge(RuntimeError):
    """The cleaned notebooks do not fit the size budget even with downscaled images."""


@dataclass
class NotebookSummary:
    name: str
    bytes: int
    images: int
    seconds: float | None
    parameters: dict = field(default_factory=dict)


def _text(value) -> str:
    return "".join(value) if isinstance(value, list) else str(value)


def _collapse_cr(text: str) -> str:
    """What a terminal would show: each line's text after its last carriage return."""
    lines = []
    for line in text.split("\n"):
        if "\r" in line:
            parts = [p for p in line.split("\r") if p.strip()]
            line = parts[-1] if parts else ""
        lines.append(line)
    return "\n".join(lines)


def _bound_lines(text: str, max_lines: int) -> str:
    lines = text.split("\n")
    trailing = text.endswith("\n")
    if trailing:
        lines = lines[:-1]
    if len(lines) <= max_lines:
        return text
    head, tail = lines[: max_lines // 2], lines[-(max_lines - max_lines // 2 - 1):]
    cut = len(lines) - len(head) - len(tail)
    out = head + [f"[… {cut} lines left out of the record …]"] + tail
    return "\n".join(out) + ("\n" if trailing else "")


def clean_outputs(outputs: list[dict], max_stream_lines: int = 40) -> list[dict]:
    """Merges streams, collapses redraws, bounds long logs, drops widget views."""
    cleaned: list[dict] = []
    for out in outputs:
        out = copy.deepcopy(out)
        kind = out.get("output_type")
        if kind == "stream":
            text = _text(out.get("text", ""))
            if cleaned and cleaned[-1].get("output_type") == "stream" and cleaned[-1].get("name") == out.get("name"):
                cleaned[-1]["text"] = _text(cleaned[-1]["text"]) + text
                continue
            out["text"] = text
            cleaned.append(out)
            continue
        if kind in ("display_data", "execute_result"):
            data = out.get("data", {})
            if WIDGET_VIEW in data:
                data.pop(WIDGET_VIEW)
                if set(data) <= {"text/plain"}:
                    # A progress bar's text fallback: keep it as a log line.
                    text = _text(data.get("text/plain", "")).strip()
                    if text:
                        cleaned.append({"output_type": "stream", "name": "stdout", "text": text + "\n"})
                    continue
        cleaned.append(out)
    for out in cleaned:
        if out.get("output_type") == "stream":
            out["text"] = _bound_lines(_collapse_cr(_text(out["text"])), max_stream_lines)
    return cleaned


def path_substitutions(nb: dict, preset: str | None) -> dict[str, str]:
    """Absolute path prefix → what the record shows instead (see the module's docstring).

    From the injected parameters: ``artifacts_dir`` and ``out_dir`` relative
    to the repository when under it, else the preset's defaults; the checkout
    they ran in (the directory above ``figures/<preset>``), and this
    repository, become the empty prefix.
    """
    meta = nb.get("metadata", {}).get("papermill")
    params = meta.get("parameters", {}) if isinstance(meta, dict) else {}
    preset = preset or params.get("preset")
    subs: dict[str, str] = {str(ROOT) + os.sep: ""}
    defaults = {"artifacts_dir": f"artifacts/{preset}", "out_dir": f"figures/{preset}"}
    for key, default in defaults.items():
        value = params.get(key) if isinstance(params, dict) else None
        if not (isinstance(value, str) and os.path.isabs(value)) or not preset:
            continue
        value = value.rstrip("/")
        inside = value == str(ROOT) or value.startswith(str(ROOT) + os.sep)
        subs[value] = os.path.relpath(value, ROOT) if inside else default
        if value.endswith("/" + default):  # the checkout (or rerun directory) the stage ran in
            subs.setdefault(value[: -len(default)], "")
    return subs


def _substitute(text: str, subs: dict[str, str]) -> str:
    for old in sorted(subs, key=len, reverse=True):  # the longest prefix first
        text = text.replace(old, subs[old])
    return text


def make_portable(nb: dict, preset: str | None = None) -> dict:
    """A copy of ``nb`` whose injected parameters and outputs name no absolute path of the writing machine."""
    nb = copy.deepcopy(nb)
    subs = path_substitutions(nb, preset)

    def fix(value):
        if isinstance(value, str):
            return _substitute(value, subs)
        if isinstance(value, list):
            return [fix(v) for v in value]
        if isinstance(value, dict):
            return {k: fix(v) for k, v in value.items()}
        return value

    meta = nb.get("metadata", {}).get("papermill")
    if isinstance(meta, dict) and isinstance(meta.get("parameters"), dict):
        meta["parameters"] = fix(meta["parameters"])
    for cell in nb.get("cells", []):
        if "injected-parameters" in cell.get("metadata", {}).get("tags", []):
            cell["source"] = fix(cell.get("source", ""))
        for out in cell.get("outputs", []):
            for key in ("text", "evalue", "traceback"):
                if key in out:
                    out[key] = fix(out[key])
            data = out.get("data")
            if isinstance(data, dict):
                for mime in ("text/plain", "text/html", "text/markdown"):
                    if mime in data:
                        data[mime] = fix(data[mime])
    return nb


def clean_notebook(nb: dict, max_stream_lines: int = 40, preset: str | None = None) -> dict:
    """A copy of an executed notebook, cleaned for reading (see the module's docstring)."""
    nb = make_portable(nb, preset)
    nb.get("metadata", {}).pop("widgets", None)
    for cell in nb.get("cells", []):
        meta = cell.get("metadata", {})
        meta.pop("execution", None)
        pm = meta.get("papermill")
        if isinstance(pm, dict):
            for key in ("start_time", "end_time", "duration"):
                pm.pop(key, None)
        if cell.get("cell_type") == "code":
            cell["outputs"] = clean_outputs(cell.get("outputs", []), max_stream_lines)
    pm = nb.get("metadata", {}).get("papermill")
    if isinstance(pm, dict):
        for key in ("start_time", "end_time", "input_path", "output_path"):
            pm.pop(key, None)
    return nb


def image_outputs(nb: dict) -> list[dict]:
    """The ``data`` dicts of every output that holds an image."""
    found = []
    for cell in nb.get("cells", []):
        for out in cell.get("outputs", []):
            data = out.get("data", {})
            if any(k.startswith("image/") for k in data):
                found.append(data)
    return found


WARNING_RE = re.compile(r"\b\w*Warning\b[:(]|^\s*warnings\.warn|\bWARNING\b", re.M)


def output_problems(nb: dict, max_streams: int = 20) -> list[str]:
    """What a reader of an executed notebook should not meet: errors, warnings, long logs, widget views.

    Returns:
      One line per problem (``cell N: ...``); empty for a clean notebook.
    """
    problems = []
    for i, cell in enumerate(nb.get("cells", [])):
        if cell.get("cell_type") != "code":
            continue
        outs = cell.get("outputs", [])
        streams = [o for o in outs if o.get("output_type") == "stream"]
        if len(streams) > max_streams:
            problems.append(f"cell {i}: {len(streams)} stream outputs (more than {max_streams})")
        lines = sum(_text(o.get("text", "")).count("\n") for o in streams)
        if lines > max_streams:
            problems.append(f"cell {i}: {lines} stream lines (more than {max_streams})")
        for o in outs:
            kind = o.get("output_type")
            if kind == "error":
                problems.append(f"cell {i}: error {o.get('ename')}: {o.get('evalue')}")
            elif kind == "stream" and WARNING_RE.search(_text(o.get("text", ""))):
                text = _text(o.get("text", ""))
                line = next(ln for ln in text.splitlines() if WARNING_RE.search(ln + "\n"))
                problems.append(f"cell {i}: a warning in {o.get('name')}: {line.strip()[:160]}")
            elif WIDGET_VIEW in o.get("data", {}):
                problems.append(f"cell {i}: a widget view (shows as 'Loading widget...' without a kernel)")
    return problems


def _dump(nb: dict) -> str:
    return json.dumps(nb, indent=1, ensure_ascii=False) + "\n"


def _downscale_png(b64: str, factor: float) -> str:
    from PIL import Image

    raw = base64.b64decode(b64)
    with Image.open(io.BytesIO(raw)) as im:
        w, h = im.size
        im = im.convert("RGBA" if im.mode in ("RGBA", "LA", "P") else "RGB")
        im = im.resize((max(1, int(w * factor)), max(1, int(h * factor))), Image.LANCZOS)
        buf = io.BytesIO()
        im.save(buf, format="PNG", optimize=True)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _fit(notebooks: dict[str, dict], budget: int) -> dict[str, str]:
    """Serialised notebooks within ``budget`` bytes, downscaling the largest images if needed."""
    texts = {name: _dump(nb) for name, nb in notebooks.items()}
    for _ in range(12):
        total = sum(len(t.encode("utf-8")) for t in texts.values())
        if total <= budget:
            return texts
        pngs = sorted(((len(d["image/png"]), name, d) for name, nb in notebooks.items()
                       for d in image_outputs(nb) if isinstance(d.get("image/png"), str)),
                      key=lambda t: -t[0])
        if not pngs:
            break
        excess, shrunk = total - budget, 0
        for size, _name, data in pngs:
            if shrunk >= excess or size < 20_000:
                break
            new = _downscale_png(data["image/png"], 0.7)
            shrunk += size - len(new)
            data["image/png"] = new
        if shrunk == 0:
            break
        texts = {name: _dump(nb) for name, nb in notebooks.items()}
    total = sum(len(t.encode("utf-8")) for t in texts.values())
    if total > budget:
        raise RecordTooLarge(f"the notebook record takes {total / 1e6:.1f} MB, over the {budget / 1e6:.1f} MB budget")
    return texts


def _stage_order(runs: Path) -> list[Path]:
    return sorted(p for p in runs.glob("*.ipynb") if not p.name.startswith("."))


def export_record(preset: str, runs_dir: str | Path | None = None, dest: str | Path | None = None, *,
                  max_total_mb: float = 25.0, max_stream_lines: int = 40, html: bool = False) -> list[NotebookSummary]:
    """Copies ``runs/<preset>/*.ipynb`` into ``figures/<preset>/notebooks/``, cleaned and size-checked.

    Args:
      preset: the preset's name (for the default directories and the index).
      runs_dir: the executed notebooks (default ``runs/<preset>``).
      dest: the record's directory (default ``figures/<preset>/notebooks``).
      max_total_mb: budget for all notebooks together (images are downscaled to fit).
      max_stream_lines: a longer stream output keeps its head and tail.
      html: also export each notebook to a standalone ``.html`` beside it
        (nbconvert, images embedded; counts against the budget).

    Returns:
      One summary per notebook, in run order.

    Raises:
      FileNotFoundError: no executed notebook in ``runs_dir``.
      RecordTooLarge: the record does not fit ``max_total_mb``.
    """
    runs = Path(runs_dir) if runs_dir else default_runs_dir(preset)
    out = Path(dest) if dest else figures_dir(preset) / "notebooks"
    sources = _stage_order(runs)
    if not sources:
        raise FileNotFoundError(f"no executed notebooks in {runs}")
    cleaned = {p.name: clean_notebook(json.loads(p.read_text(encoding="utf-8")), max_stream_lines, preset)
               for p in sources}
    budget = int(max_total_mb * 1e6)
    texts = _fit(cleaned, budget if not html else budget // 2)
    out.mkdir(parents=True, exist_ok=True)
    summaries = []
    for name, text in texts.items():
        atomic_write_text(out / name, text)
        nb = cleaned[name]
        pm = nb.get("metadata", {}).get("papermill", {})
        stage_record = runs / ".stages" / f"{Path(name).stem}.json"
        seconds = None
        if stage_record.is_file():
            seconds = json.loads(stage_record.read_text()).get("seconds")
        summaries.append(NotebookSummary(name, len(text.encode("utf-8")), len(image_outputs(nb)), seconds,
                                         dict(pm.get("parameters", {}))))
        if html:
            _export_html(out / name)
    wanted = set(texts) | {Path(n).stem + ".html" for n in texts if html}
    for old in list(out.glob("*.ipynb")) + list(out.glob("*.html")):
        if old.name not in wanted:
            old.unlink()  # a stage this run no longer has
    _write_index(out, preset, summaries, html)
    total = sum(p.stat().st_size for p in out.iterdir() if p.is_file())
    if total > budget:
        raise RecordTooLarge(f"{out} holds {total / 1e6:.1f} MB, over the {max_total_mb:g} MB budget")
    return summaries


def _export_html(path: Path) -> Path:
    import nbformat
    from nbconvert import HTMLExporter

    body, _ = HTMLExporter(template_name="lab").from_notebook_node(nbformat.read(str(path), as_version=4))
    return atomic_write_text(path.with_suffix(".html"), body)


def _write_index(out: Path, preset: str, summaries: list[NotebookSummary], html: bool) -> Path:
    lines = [MARKER, f"# The `{preset}` preset's executed notebooks", "",
             f"Written by `make reproduce PRESET={preset}` (`cmtouch.report.notebook_record`): the notebooks of "
             f"`runs/{preset}/` with their outputs, cleaned for reading. Open one here (GitHub renders it) "
             "or in JupyterLab; nothing needs to run.", "",
             "| notebook | parameters | images | run time | size |", "| --- | --- | --- | --- | --- |"]
    skip = {"preset", "artifacts_dir", "out_dir"}
    for s in summaries:
        params = ", ".join(f"{k}={v}" for k, v in s.parameters.items() if k not in skip)
        if len(params) > 120:
            params = params[:117] + "..."
        link = f"[{s.name}]({s.name})" + (f" ([html]({Path(s.name).stem}.html))" if html else "")
        run_time = "" if s.seconds is None else (f"{s.seconds / 60:.1f} min" if s.seconds >= 90 else f"{s.seconds:.0f} s")
        lines.append(f"| {link} | {params.replace('|', '/')} | {s.images} | {run_time} | {s.bytes / 1e6:.2f} MB |")
    return atomic_write_text(out / "index.md", "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cmtouch.report.notebook_record",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--runs-dir", type=Path)
    parser.add_argument("--dest", type=Path)
    parser.add_argument("--max-total-mb", type=float, default=25.0)
    parser.add_argument("--html", action="store_true", help="also write standalone HTML exports")
    args = parser.parse_args(argv)
    try:
        summaries = export_record(args.preset, args.runs_dir, args.dest, max_total_mb=args.max_total_mb,
                                  html=args.html)
    except (FileNotFoundError, RecordTooLarge) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    for s in summaries:
        print(f"{s.name}: {s.images} images, {s.bytes / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
