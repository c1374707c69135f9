"""Data informativeness: classifier inputs from stored episodes, the curve, its figure and command line."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from cmtouch.data.schema import TOUCH_INPUT_KEYS  # noqa: E402
from cmtouch.data.tfrecord import iter_episodes, write_episodes  # noqa: E402
from cmtouch.evaluate import informativeness as ev_inf  # noqa: E402


def _stored_episodes(labels: list[int], steps: int = 5) -> list[dict]:
    rng = np.random.default_rng(0)
    return [{"shadowhand_motor/joints_pos": rng.normal(size=(steps, 24)).astype(np.float32),
             "shadowhand_motor/joints_vel": rng.normal(size=(steps, 24)).astype(np.float32),
             "shadowhand_motor/spatial_touch": rng.normal(size=(steps, 15)).astype(np.float32),
             "camera": np.zeros((steps, 64, 64, 3), np.uint8), "actions": np.zeros((steps, 20), np.float32),
             "object_id": c} for c in labels]


def test_informativeness_inputs_count_each_class_in_reading_order(tmp_path):
    labels = [4, 4, 4, 9, 9, 4]  # a class's episodes need not be contiguous
    episodes = _stored_episodes(labels)
    write_episodes(tmp_path / "a.tfrecord", episodes)
    data = ev_inf.informativeness_inputs(iter_episodes(str(tmp_path / "a.tfrecord"), keys=TOUCH_INPUT_KEYS, check_dims=False))
    assert data["labels"].tolist() == labels and data["labels"].dtype == np.int64
    assert data["index"].tolist() == [0, 1, 2, 0, 1, 3]
    assert data["inputs"].shape == (6, 5, 63) and data["inputs"].dtype == np.float32
    # The touch encoder's input: joints_pos, joints_vel, spatial_touch concatenated per step, as stored.
    expected = np.concatenate([episodes[3][k] for k in TOUCH_INPUT_KEYS], 1)
    assert np.array_equal(data["inputs"][3], expected)
    only_touch = ev_inf.informativeness_inputs(episodes, keys=["shadowhand_motor/spatial_touch"])
    assert only_touch["inputs"].shape == (6, 5, 15)
    with pytest.raises(ValueError, match="no episodes"):
        ev_inf.informativeness_inputs([])


def test_usable_shots_need_the_test_split_and_the_shots_in_every_class():
    labels = np.array([0] * 5 + [1] * 3)
    assert ev_inf.usable_shots(labels, [1, 2, 3], n_test=1) == [1, 2]
    assert ev_inf.usable_shots(labels, [5], n_test=1) == []
    assert ev_inf.usable_shots(np.array([], int), [1], n_test=0) == []


def test_plot_curves_means_over_seeds_and_draws_every_part(tmp_path):
    curve = pd.DataFrame({"shots": [1, 1, 10, 10], "seed": [0, 1, 0, 1], "accuracy": [0.2, 0.4, 0.6, 0.8]})
    fig = ev_inf.plot_curves([("raw", curve, "o-")], 0.1)
    ax = fig.axes[0]
    line = ax.lines[0]
    assert list(line.get_xdata()) == [1, 10] and np.allclose(line.get_ydata(), [0.3, 0.7])
    assert ax.get_xscale() == "log" and [t.get_text() for t in ax.get_legend().get_texts()] == ["raw", "chance"]
    fig = ev_inf.plot_curves([("raw", curve, "o-")], 0.1, ev_inf.PlotOptions(
        percent=True, reference=("paper", {1: 0.5}), goal=(0.8, 1.0), title="t", marker_size=4))
    ax = fig.axes[0]
    assert np.allclose(ax.lines[0].get_ydata(), [30, 70]) and ax.get_ylim() == (0, 100)
    assert list(ax.lines[1].get_ydata()) == [50] and np.allclose(ax.lines[2].get_ydata(), 10)
    assert ax.lines[0].get_markersize() == 4 and ax.get_title() == "t" and len(ax.patches) == 1


def test_plot_curves_chance_line_is_dotted_black_unless_styled():
    curve = pd.DataFrame({"shots": [1, 10], "seed": [0, 0], "accuracy": [0.2, 0.6]})
    chance = ev_inf.plot_curves([("raw", curve, "o-")], 0.1).axes[0].lines[-1]
    assert chance.get_linestyle() == ":" and matplotlib.colors.to_hex(chance.get_color()) == "#000000"
    # The CLI and docs/informativeness_figure.py keep the grey line their figures always had.
    styled = ev_inf.plot_curves([("raw", curve, "o-")], 0.1,
                                ev_inf.PlotOptions(chance_style={"color": "grey", "ls": ":", "lw": 1}))
    chance = styled.axes[0].lines[-1]
    assert matplotlib.colors.to_hex(chance.get_color()) == "#808080" and chance.get_linewidth() == 1
    assert chance.get_linestyle() == ":" and chance.get_label() == "chance"


def test_informativeness_curve_on_separable_data():
    rng = np.random.default_rng(0)
    labels = np.repeat([3, 7], 12)
    x = rng.normal(size=(24, 6, 63)).astype(np.float32)
    x[labels == 7] += 2.0  # class 7 is shifted in every input
    data = {"inputs": x, "labels": labels, "index": np.tile(np.arange(12), 2)}
    raw = ev_inf.ClassifierRecipe(classifier="raw", raw_steps=200)
    df = ev_inf.informativeness_curve(data, shots=(1, 2), n_test=4, recipe=raw)
    assert list(df["shots"]) == [1, 2] and (df["n_classes"] == 2).all()
    assert df["accuracy"].iloc[-1] == 1.0
    with pytest.raises(ValueError, match="shots"):
        ev_inf.informativeness_curve(data, shots=(20,), n_test=4, recipe=raw)
    with pytest.raises(ValueError, match="classifier"):
        ev_inf.ClassifierRecipe(classifier="svm")


def test_informativeness_fits_in_two_processes_equal_one_process():
    # The collection notebook's curve runs its (shots, seed) fits in its workers: the same numbers.
    rng = np.random.default_rng(1)
    labels = np.repeat([0, 1, 2], 8)
    x = rng.normal(size=(24, 5, 63)).astype(np.float32)
    x[labels == 1] += 1.0
    data = {"inputs": x, "labels": labels, "index": np.tile(np.arange(8), 3)}
    recipe = ev_inf.ClassifierRecipe(classifier="encoder", encoder_steps=8)
    one = ev_inf.informativeness_curve(data, shots=(1, 2, 4), n_test=3, seeds=(0, 1), recipe=recipe)
    two = ev_inf.informativeness_curve(data, shots=(1, 2, 4), n_test=3, seeds=(0, 1), recipe=recipe, workers=2)
    pd.testing.assert_frame_equal(one, two)
    assert len(set(one["accuracy"])) > 1  # the fits differ, so a mixed-up order would show


@pytest.mark.slow  # collects and trains the informativeness probes (~7 s)
def test_informativeness_cli_writes_curve_csv_and_plot(tmp_path, capsys):
    args = ["--classes", "0,1", "--per-class", "3", "--test", "1", "--shots", "1,2", "--classifier", "raw",
            "--policy", "scripted", "--episode-steps", "6", "--out", str(tmp_path)]
    assert ev_inf.main(args) == 0
    df = pd.read_csv(tmp_path / "informativeness_props_raw.csv")
    assert list(df["shots"]) == [1, 2] and (df["n_classes"] == 2).all()
    assert df["accuracy"].between(0, 1).all() and "frac_ge1" in df
    assert (tmp_path / "informativeness_props_raw.png").stat().st_size > 0
    with pytest.raises(SystemExit):
        ev_inf.main([a if a != "1,2" else "5" for a in args])  # 5 shots + 1 test need 6 episodes a class
