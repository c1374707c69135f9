"""What notebooks show: figures inline only in a kernel, bounded progress logs, the committed record."""

import io
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from cmtouch import display  # noqa: E402
from cmtouch.files import save_figure  # noqa: E402
from cmtouch.report import notebook_record as rec  # noqa: E402


def test_save_figure_outside_a_kernel_saves_and_displays_nothing(tmp_path, capsys):
    fig, ax = plt.subplots()
    ax.plot([0, 1])
    paths = save_figure(fig, tmp_path / "f")
    assert [p.name for p in paths] == ["f.png", "f.pdf"] and all(p.stat().st_size > 500 for p in paths)
    assert display.kernel() is None and capsys.readouterr().out == ""
    assert not plt.fignum_exists(fig.number)


def test_the_text_progress_bar_logs_one_line_per_short_bar(monkeypatch):
    monkeypatch.setenv("CMTOUCH_PROGRESS", "text")
    cls = display._text_tqdm_class()
    buf = io.StringIO()
    for _ in cls(range(500), desc="work", file=buf):
        pass
    lines = buf.getvalue().splitlines()
    assert len(lines) == 1 and "work" in lines[0] and "500/500" in lines[0] and "\r" not in buf.getvalue()
    buf = io.StringIO()
    with cls(total=4, desc="leave=False", leave=False, file=buf) as bar:
        bar.update(4)
    assert buf.getvalue().count("\n") == 1


def test_the_text_progress_bar_logs_quarters_of_a_long_bar(monkeypatch):
    cls = display._text_tqdm_class()
    buf = io.StringIO()
    clock = iter(range(0, 10_000, 10))
    bar = cls(total=100, desc="long", file=buf, mininterval=0)
    monkeypatch.setattr(bar, "_time", lambda: bar.start_t + next(clock))
    for _ in range(100):
        bar.update(1)
    bar.close()
    lines = buf.getvalue().splitlines()
    assert 2 <= len(lines) <= 4, lines  # 25/50/75 % (past a minute) + the final line
    assert "100/100" in lines[-1]


def test_figure_display_context_and_environment_override(monkeypatch):
    assert display.showing_figures() is False  # no kernel here
    with display.figure_display(True):
        assert display.showing_figures() is True
        with display.figure_display(False):
            assert display.showing_figures() is False
    monkeypatch.setenv("CMTOUCH_SHOW_FIGURES", "1")
    assert display.showing_figures() is True


def _nb(outputs):
    return {"cells": [{"cell_type": "code", "metadata": {"execution": {"x": 1}}, "outputs": outputs, "source": ""}],
            "metadata": {"widgets": {"state": {}}, "papermill": {"parameters": {"a": 1}, "start_time": "t"}},
            "nbformat": 4, "nbformat_minor": 5}


def test_record_cleaning_merges_streams_and_drops_widgets():
    outs = [{"output_type": "stream", "name": "stderr", "text": f"bar {i}%\r"} for i in range(100)]
    outs += [{"output_type": "display_data", "metadata": {},
              "data": {"text/plain": "gallery: 100%", rec.WIDGET_VIEW: {"model_id": "x"}}}]
    outs += [{"output_type": "stream", "name": "stdout", "text": "".join(f"line {i}\n" for i in range(100))}]
    nb = rec.clean_notebook(_nb(outs), max_stream_lines=10)
    cell = nb["cells"][0]
    assert "widgets" not in nb["metadata"] and "execution" not in cell["metadata"]
    assert nb["metadata"]["papermill"] == {"parameters": {"a": 1}}
    assert cell["outputs"][0]["text"] == "bar 99%"
    assert cell["outputs"][1]["text"].startswith("gallery: 100%")
    text = cell["outputs"][1]["text"]
    assert text.count("\n") <= 11 and "left out of the record" in text
    assert rec.output_problems(_nb(outs)) != []
    assert rec.output_problems(_nb([{"output_type": "stream", "name": "stderr",
                                     "text": "x.py:3: UserWarning: careful\n"}])) == [
        "cell 0: a warning in stderr: x.py:3: UserWarning: careful"]


def test_export_record_writes_an_index_and_fits_the_budget(tmp_path):
    import base64

    fig, ax = plt.subplots(figsize=(8, 8))
    ax.imshow(__import__("numpy").random.default_rng(0).random((300, 300)))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=150)
    plt.close(fig)
    png = base64.b64encode(buf.getvalue()).decode()
    runs = tmp_path / "runs"
    runs.mkdir()
    for name in ("00_a", "01_b"):
        nb = _nb([{"output_type": "display_data", "metadata": {}, "data": {"image/png": png, "text/plain": "x"}}])
        (runs / f"{name}.ipynb").write_text(json.dumps(nb))
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "old.ipynb").write_text("{}")
    size = 2 * len(png)
    summaries = rec.export_record("t", runs, tmp_path / "rec", max_total_mb=size * 0.8 / 1e6)
    assert [s.name for s in summaries] == ["00_a.ipynb", "01_b.ipynb"] and all(s.images == 1 for s in summaries)
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == ["00_a.ipynb", "01_b.ipynb", "index.md"]
    assert sum(p.stat().st_size for p in (tmp_path / "rec").iterdir()) <= size * 0.8
    import pytest

    with pytest.raises(rec.RecordTooLarge):
        rec.export_record("t", runs, tmp_path / "rec2", max_total_mb=0.001)
