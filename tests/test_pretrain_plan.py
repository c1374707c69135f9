"""The pretraining runs of one objective: the plan, each run's steps and directory, the runs themselves."""

from __future__ import annotations

from pathlib import Path

from cmtouch.pretrain_plan import kept_steps, log_spaced_steps, plan_runs, pretrain_runs, run_dir, run_steps
from cmtouch.train import PretrainConfig, list_checkpoints, load_checkpoint, read_loss_csv


def test_plan_runs_every_seed_for_all_and_the_first_for_the_sets() -> None:
    assert plan_runs(["props", "ycb"], ["all", "set1"], [0, 1]) == [
        ("props", "all", 0), ("props", "all", 1), ("props", "set1", 0),
        ("ycb", "all", 0), ("ycb", "all", 1), ("ycb", "set1", 0)]
    assert plan_runs(["ycb"], ["set2"], [3, 4]) == [("ycb", "set2", 3)]
    assert plan_runs(["ycb"], ["all", "set2"], [3, 4], set_seeds=[3, 4]) == [
        ("ycb", "all", 3), ("ycb", "all", 4), ("ycb", "set2", 3), ("ycb", "set2", 4)]


def test_every_run_keeps_step_0() -> None:
    assert kept_steps("set1", 100, 5) == (0,) and kept_steps("all", 100, 0) == (0,)
    assert kept_steps("all", 2000, 5) == log_spaced_steps(2000, 5) and kept_steps("all", 2000, 5)[0] == 0


def test_run_steps_per_dataset_and_for_the_sets() -> None:
    assert run_steps("props", "all", 200) == 200 and run_steps("props", "set1", 200) == 200
    assert run_steps("props", "all", 200, {"props": 600}) == 600
    assert run_steps("ycb", "all", 200, {"props": 600}, set_steps=50) == 200
    assert run_steps("props", "set2", 200, {"props": 600}, set_steps=50) == 50
    assert run_steps("props", "set2", 200, {"props": 600}) == 600


def test_pretrain_runs_writes_each_run_where_evaluation_looks(tmp_path: Path) -> None:
    recipe = PretrainConfig(objective="cmc", steps=4, batch_size=2, seq_len=8, vision_steps=3, ckpt_every=0,
                            latent_dim=16, vision_channels=(4,), touch_hidden=(16,), head_hidden=8,
                            decoder_channels=(8, 8, 4), image_size=16, lr=1e-3, device="cpu", prefetch=0)
    runs = plan_runs(["props"], ["all", "set1"], [0, 1])
    got = pretrain_runs(recipe, tmp_path, runs, set_steps=2, curve_points=3, synthetic_episodes=4)
    assert list(got) == runs
    for (ds, object_set, seed), ckpt in got.items():
        assert ckpt.parent == run_dir(tmp_path / "pretrain", "cmc", ds, object_set, seed)
        config = load_checkpoint(ckpt)["config"]
        assert (config["steps"], config["seed"]) == ((4 if object_set == "all" else 2), seed)
        assert read_loss_csv(ckpt.parent / "loss.csv")
        assert not (ckpt.parent / "loss.png").exists()  # the notebook draws every run's curve in one figure
    kept = [s for s, _ in list_checkpoints(got["props", "all", 1].parent)]
    assert kept == list(log_spaced_steps(4, 3))
    # Set runs keep their untrained step 0 too: the unseen experiment's paired random encoder.
    assert [s for s, _ in list_checkpoints(got["props", "set1", 0].parent)] == [0, 2]
    again = pretrain_runs(recipe, tmp_path, runs, set_steps=2, curve_points=3, synthetic_episodes=4)
    assert again == got  # finished runs return at once


def test_runs_side_by_side_write_what_one_process_writes(tmp_path: Path) -> None:
    from test_scaling import TINY, tiny_dataset

    for root in ("one", "two"):
        tiny_dataset(tmp_path / root / "data" / "props", "props")
    recipe = PretrainConfig(**{**TINY, "objective": "cmc", "steps": 3})
    runs = plan_runs(["props"], ["all"], [0, 1])
    lines: list[str] = []
    one = pretrain_runs(recipe, tmp_path / "one", runs, curve_points=0)
    two = pretrain_runs(recipe, tmp_path / "two", runs, curve_points=0, workers=2, report=lines.append)
    assert list(two) == runs and len(lines) == 2
    for run in runs:
        a, b = load_checkpoint(one[run])["model"], load_checkpoint(two[run])["model"]
        assert all(bool((a[k] == b[k]).all()) for k in a), run
    assert pretrain_runs(recipe, tmp_path / "two", runs, curve_points=0, workers=2, report=lines.append) == two
