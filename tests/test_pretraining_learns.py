"""Pretraining that learns (issue: paper-faithful init): the init itself, and every objective's loss
falling on a tiny *real* dataset (4 props × 3 train episodes of 50 steps, batches of 4 × 20, K = 5)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from cmtouch.models.init import FORGET_GATE_BIAS
from cmtouch.models.touch import TouchEncoder
from cmtouch.models.vision import VisionEncoder
from cmtouch.objectives.registry import OBJECTIVES
from cmtouch.train import PretrainConfig, load_train_episodes, pretrain, read_loss_csv

TRUNC_STD = 0.8796  # std of a standard normal truncated at ±2


@pytest.fixture(scope="module")
def tiny_props(tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    """4 props × (1 test + 3 train) episodes of 50 steps with frames, collected by the real simulator."""
    from cmtouch.collect.config import CollectConfig
    from cmtouch.collect.runner import collect

    d = tmp_path_factory.mktemp("tiny-props")
    collect(CollectConfig(dataset="props", classes=(0, 13, 26, 47), per_class=4, test_per_class=1,
                          episode_steps=50, workers=1), d, progress=False)
    return load_train_episodes(d)


def test_linear_conv_lstm_follow_the_sonnet_defaults() -> None:
    torch.manual_seed(0)
    enc = TouchEncoder()
    for layer in enc.mlp:
        std = float(layer.weight.detach().std())
        assert std == pytest.approx(TRUNC_STD / math.sqrt(layer.in_features), rel=0.06)
        assert float(layer.weight.detach().abs().max()) <= 2.0 / math.sqrt(layer.in_features) + 1e-6
        assert torch.count_nonzero(layer.bias) == 0
    h = enc.lstm.hidden_size
    assert torch.all(enc.lstm.bias_ih_l0[h : 2 * h] == FORGET_GATE_BIAS)  # forget gate (i, f, g, o)
    assert torch.count_nonzero(enc.lstm.bias_ih_l0[:h]) == 0 and torch.count_nonzero(enc.lstm.bias_hh_l0) == 0
    conv = VisionEncoder().blocks[0].conv1
    assert float(conv.weight.detach().std()) == pytest.approx(TRUNC_STD / math.sqrt(3 * 9), rel=0.1)


def _latent_spread(frames: torch.Tensor, init: bool) -> float:
    torch.manual_seed(0)
    v = VisionEncoder()
    if not init:  # PyTorch's defaults, for contrast
        for m in v.modules():
            if isinstance(m, (nn.Linear, nn.Conv2d)):
                m.reset_parameters()
    with torch.no_grad():
        z = v(frames)
    return float(z.std(0).mean() / z.norm(dim=1).mean())


@pytest.mark.slow  # its fixture collects 16 real episodes with frames (~11 s)
def test_vision_latents_of_distinct_frames_differ_at_init(tiny_props: list[dict]) -> None:
    # 10 real frames of one episode, 5 steps apart: the hand moves over the prop.
    frames = torch.from_numpy(np.asarray(tiny_props[0]["camera"])[::5][:10].copy())
    paper, default = _latent_spread(frames, True), _latent_spread(frames, False)
    # Relative spread (per-dimension std over frames / latent norm), measured: paper init 0.0175,
    # PyTorch's bias-dominated defaults 0.0037 (4.7× less). Margins: > 0.01 and > 3× the default.
    assert paper > 0.01, paper
    assert paper > 3 * default, (paper, default)


def test_last_step_remembers_more_than_the_last_few_inputs() -> None:
    # Forget bias 1: the gradient of out[199] w.r.t. the input 10 steps back, relative to the last
    # input's, measured 0.021 with the paper init and 0.0012 with PyTorch's defaults (20 steps back:
    # 0.0034 vs 1.6e-5).
    def ratio(paper_init: bool) -> float:
        torch.manual_seed(0)
        enc = TouchEncoder()
        if not paper_init:
            for m in enc.modules():
                if isinstance(m, (nn.Linear, nn.LSTM)):
                    m.reset_parameters()
        x = torch.randn(1, 200, 63, requires_grad=True)
        enc(x)[0, -1].sum().backward()
        assert x.grad is not None
        g = x.grad[0].norm(dim=1)
        return float(g[189] / g[199])

    paper, default = ratio(True), ratio(False)
    assert paper > 0.01 and paper > 10 * default, (paper, default)


@pytest.mark.slow
@pytest.mark.parametrize("objective", OBJECTIVES)
def test_every_objective_loss_falls_within_200_steps(tmp_path: Path, tiny_props: list[dict], objective: str) -> None:
    config = PretrainConfig(objective=objective, out_dir=str(tmp_path / objective), steps=200, batch_size=4, seq_len=20,
                            vision_steps=5, ckpt_every=0, num_threads=1)
    pretrain(config, tiny_props, progress=False)
    loss = np.array([r[1] for r in read_loss_csv(tmp_path / objective / "loss.csv")])
    start, end = loss[:10].mean(), loss[-20:].mean()
    assert end < 0.97 * start, f"{objective}: loss {start:.4f} → {end:.4f} (needs ≥ 3 % lower)"
