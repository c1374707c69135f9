"""An experiment's units in two processes give the files of one process, byte for byte."""

from __future__ import annotations

import dataclasses

import pytest

from cmtouch.evaluate.run import RunOptions, run_experiment
from tests import golden_experiments as golden


@pytest.mark.slow  # builds the tiny study and runs two experiments twice (in two worker processes once)
def test_two_workers_write_what_one_process_writes(tmp_path):
    golden.build(tmp_path)
    for workers in (1, 2):
        out = tmp_path / f"workers{workers}"
        common = RunOptions(data=tmp_path / "data", checkpoints=tmp_path / "pretrain", out=out, shots=[1, 2], seeds=2,
                            config=golden.FAST, pretrain_seeds=[0, 1], workers=workers)
        # within: four units (two datasets x two pretraining seeds), the feature variants and probes on the first
        # seed; pose: two units and the confusion matrices, summed over the units' cells.
        run_experiment("within", ["cmc", "raw", "scratch", "random"],
                       dataclasses.replace(common, feature_variants=True, probes=True))
        run_experiment("pose", ["cmc", "raw", "random"], common)
    written = {p.name for p in (tmp_path / "workers1").iterdir()}
    assert {"within.csv", "within_episodes.npz", "pose.csv", "pose_confusion.npz"} <= written
    assert golden.compare(tmp_path / "workers1", tmp_path / "workers2") == []
