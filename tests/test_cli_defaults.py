"""One declaration per config: the command lines take their defaults from the dataclasses, and the
notebooks' parameter cells agree with them except where a difference is named here, with its reason."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import pytest

from cmtouch.evaluate import cli as fewshot_cli
from cmtouch.evaluate.fewshot import FewShotConfig
from cmtouch.evaluate.run import RunOptions
from cmtouch.pipeline import notebook_defaults
from cmtouch.train import PretrainConfig
from cmtouch.train import cli as pretrain_cli
from cmtouch.train.arguments import Flag, add_config_arguments, config_values, field_helps

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
PRETRAIN_ARGV = ["--objective", "cmc", "--steps", "3", "--out", "run", "--synthetic", "2"]
FEWSHOT_ARGV = ["--experiment", "within", "--objective", "all", "--out", "out"]

# Notebook parameters named like a config field that default to another value, and why.
NOTEBOOK_02_DIFFERS = {
    # The notebook's defaults are a laptop-sized run (the small preset's B × T × K); the config's are the paper's.
    "steps": "a laptop-sized run: 200 steps (the config's 1000 is neither the paper's 300 000)",
    "batch_size": "laptop-sized: 8 sequences (paper and config: 16)",
    "seq_len": "laptop-sized: 50 steps (paper and config: 200)",
    "vision_steps": "laptop-sized: 10 frames per window (paper and config: all T)",
    "ckpt_every": "a checkpoint every 100 of its 200 steps",
    "out_dir": "another thing of the same name: the notebook's figure directory, not a run's checkpoints",
}
NOTEBOOK_03_DIFFERS = {
    # The notebook's classifier recipe is the CPU budget of docs/deviations.md; the config's is the paper's.
    "steps": "the CPU budget: 300 minibatch steps (config: 2000 full-batch steps toward the paper's 50 000)",
    "lr": "the CPU budget's 1e-3 (paper and config: 1e-4)",
    "batch_size": "the CPU budget's minibatch of 64 (config: None, full batch; the notebook spells it 0)",
    "encoder_steps": "a higher cap for scratch / fine-tune, which early-stop on validation",
    "encoder_batch_size": "16 episodes per encoder step (config: 32)",
    "pooling": "the notebook runs within first and chooses the feature on validation (auto); one `cmtouch "
               "fewshot` run pools the paper's last step unless told --pooling auto",
}
# Notebook 03's run parameters named like a RunOptions field that default otherwise, and why.
NOTEBOOK_03_RUN_DIFFERS = {
    "shots": "three shot counts fit the CPU budget (RunOptions: the paper's seven, splits.SHOTS)",
}


def _field_defaults(cls: type) -> dict[str, Any]:
    """Name → default of each field that has one."""
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


def _same(a: Any, b: Any) -> bool:
    """Equal, a list and a tuple of the same items counting as equal (a notebook cell has no tuples)."""
    norm = lambda v: list(v) if isinstance(v, (list, tuple)) else v
    return norm(a) == norm(b)


def _check_notebook(defaults: dict[str, Any], reference: dict[str, Any], differs: dict[str, str]) -> None:
    shared = sorted(set(defaults) & set(reference))
    agree = [n for n in shared if _same(defaults[n], reference[n])]
    assert sorted(set(shared) - set(agree)) == sorted(differs), "a notebook default drifted from its config"
    assert not set(differs) - set(shared), "a named difference no longer exists: remove it"


def test_pretrain_cli_defaults_are_the_config_defaults() -> None:
    args = pretrain_cli.parser().parse_args(PRETRAIN_ARGV)
    defaults = _field_defaults(PretrainConfig)
    assert set(defaults) <= set(vars(args))  # every field is a flag
    optional = {n: d for n, d in defaults.items() if n not in pretrain_cli.REQUIRED}
    assert {n: getattr(args, n) for n in optional} == optional
    config = PretrainConfig(**config_values(PretrainConfig, args))
    assert config == PretrainConfig(objective="cmc", steps=3, out_dir="run")


@pytest.mark.parametrize("missing", ["--objective", "--steps", "--out"])
def test_pretrain_cli_requires_what_and_where(missing: str, capsys: pytest.CaptureFixture[str]) -> None:
    argv = list(PRETRAIN_ARGV)
    i = argv.index(missing)
    del argv[i : i + 2]
    with pytest.raises(SystemExit):
        pretrain_cli.parser().parse_args(argv)
    assert missing in capsys.readouterr().err


def test_pretrain_cli_keeps_its_spellings_and_parses_every_kind() -> None:
    argv = ["--objective", "CM-GEN", "--steps", "5", "--out", "o", "--data", "d", "--batch", "2", "--threads", "1",
            "--classes", "0,1", "2", "--keep-steps", "0", "5", "--precision", "auto", "--no-channels-last",
            "--shuffled-pairs", "--lr", "3e-4", "--touch-hidden", "32,16", "--latent-dim", "16", "--deterministic",
            "--frame-cache", "fc"]
    config = PretrainConfig(**config_values(PretrainConfig, pretrain_cli.parser().parse_args(argv)))
    assert config == PretrainConfig(objective="gen", steps=5, out_dir="o", data_dir="d", batch_size=2, num_threads=1,
                                    classes=(0, 1, 2), keep_steps=(0, 5), precision="auto", channels_last=False,
                                    shuffled_pairs=True, lr=3e-4, touch_hidden=(32, 16), latent_dim=16,
                                    deterministic=True, frame_cache="fc")
    long = ["--objective", "l3", "--steps", "5", "--out-dir", "o", "--data-dir", "d", "--batch-size", "4",
            "--num-threads", "2"]
    args = pretrain_cli.parser().parse_args(long)
    assert (args.out_dir, args.data_dir, args.batch_size, args.num_threads) == ("o", "d", 4, 2)


def test_pretrain_cli_refuses_bad_values(capsys: pytest.CaptureFixture[str]) -> None:
    for extra, said in ([["--precision", "fp16"], "invalid choice: 'fp16'"],
                        [["--classes", "0,x"], "--classes: 'x' is not an integer"]):
        with pytest.raises(SystemExit):
            pretrain_cli.parser().parse_args(PRETRAIN_ARGV + extra)
        assert said in capsys.readouterr().err


def test_fewshot_cli_defaults_are_the_config_and_run_options_defaults() -> None:
    args = fewshot_cli.parser().parse_args(FEWSHOT_ARGV)
    defaults = _field_defaults(FewShotConfig)
    assert {n: getattr(args, n) for n in defaults} == defaults  # every field is a flag with the field's default
    assert FewShotConfig(**config_values(FewShotConfig, args)) == FewShotConfig()
    run = _field_defaults(RunOptions)
    flagged = {n: getattr(args, n) for n in run if n in vars(args) and n not in ("cache",)}
    assert {"shots", "seeds", "root_seed", "pretrain_steps", "pretrain_seeds", "finetune", "probes", "progress",
            "feature_variants", "source_variants"} <= set(flagged)
    assert all(_same(v, run[n]) for n, v in flagged.items()), {n: (v, run[n]) for n, v in flagged.items()}


def test_fewshot_cli_parses_the_config_fields() -> None:
    argv = FEWSHOT_ARGV + ["--steps", "30", "--batch-size", "8", "--pooling", "auto", "--hidden", "64", "--no-refit",
                           "--num-threads", "1", "--lr", "1e-3"]
    config = FewShotConfig(**config_values(FewShotConfig, fewshot_cli.parser().parse_args(argv)))
    assert config == FewShotConfig(steps=30, batch_size=8, pooling="auto", hidden=(64,), refit=False, num_threads=1,
                                   lr=1e-3)


def test_notebook_02_defaults_agree_with_the_pretrain_config() -> None:
    _check_notebook(notebook_defaults(NOTEBOOKS / "02_pretraining.ipynb"), _field_defaults(PretrainConfig),
                    NOTEBOOK_02_DIFFERS)


def test_notebook_03_defaults_agree_with_the_fewshot_config_and_run_options() -> None:
    nb = notebook_defaults(NOTEBOOKS / "03_few_shot.ipynb")
    _check_notebook(nb, _field_defaults(FewShotConfig), NOTEBOOK_03_DIFFERS)
    run = {n: v for n, v in _field_defaults(RunOptions).items() if n != "config"}
    _check_notebook(nb, run, NOTEBOOK_03_RUN_DIFFERS)


def test_generated_flags_take_help_from_metadata_or_the_docstring() -> None:
    @dataclasses.dataclass(frozen=True)
    class Recipe:
        """A recipe.

        Attributes:
          width: how wide, in
            two lines.
          tags: labels.
        """

        width: int = 3
        tags: tuple[str, ...] = ("a",)
        ratio: float | None = dataclasses.field(default=None, metadata={"help": "a ratio (100%)"})
        quiet: bool = True

    assert field_helps(Recipe) == {"width": "how wide, in two lines", "tags": "labels", "ratio": "a ratio (100%)",
                                   "quiet": ""}
    p = argparse.ArgumentParser()
    add_config_arguments(p, Recipe, {"width": Flag(names=("-w", "--width"))})
    assert config_values(Recipe, p.parse_args([])) == {"width": 3, "tags": ("a",), "ratio": None, "quiet": True}
    assert config_values(Recipe, p.parse_args(["-w", "5", "--tags", "x,y", "--ratio", "0.5", "--no-quiet"])) == {
        "width": 5, "tags": ("x", "y"), "ratio": 0.5, "quiet": False}
    assert "a ratio (100%) (default: None)" in " ".join(p.format_help().split())

    @dataclasses.dataclass
    class Nested:
        table: dict[str, int] = dataclasses.field(default_factory=dict)

    with pytest.raises(TypeError, match="table"):
        add_config_arguments(argparse.ArgumentParser(), Nested)
