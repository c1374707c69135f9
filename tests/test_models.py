"""Encoders, decoder, normaliser and synthetic data (cmtouch.models)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from cmtouch.data.schema import TOUCH_INPUT_KEYS, touch_input
from cmtouch.data.synthetic import synthetic_paired_episodes
from cmtouch.models.decoder import Decoder
from cmtouch.models.touch import Normalizer, TouchEncoder
from cmtouch.models.vision import ResidualBlock, VisionEncoder

torch.set_num_threads(1)


def test_vision_encoder_paper_shapes_and_layout() -> None:
    torch.manual_seed(0)
    enc = VisionEncoder()
    widths = [(b.conv1.in_channels, b.conv1.out_channels, b.conv2.out_channels, b.conv3.out_channels) for b in enc.blocks]
    assert widths == [(3, 8, 8, 8), (8, 16, 16, 16), (16, 32, 32, 32), (32, 64, 64, 64)]
    assert all(c.kernel_size == (3, 3) and c.stride == (1, 1) for b in enc.blocks for c in (b.conv1, b.conv2, b.conv3))
    assert enc.out.in_features == 64 * 4 * 4 and enc.out.out_features == 128
    frames = torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8)
    v = enc(frames)
    assert v.shape == (2, 3, 128) and v.dtype == torch.float32
    # flat input gives the same per-frame result (no memory across frames)
    torch.testing.assert_close(enc(frames.reshape(6, 64, 64, 3)).reshape(2, 3, 128), v)
    torch.testing.assert_close(enc(frames[:, :1]), v[:, :1])


def test_vision_channels_last_matches_contiguous() -> None:
    torch.manual_seed(0)
    a = VisionEncoder(32, (4, 8), channels_last=True)
    b = VisionEncoder(32, (4, 8), channels_last=False)
    b.load_state_dict(a.state_dict())
    frames = torch.randint(0, 256, (5, 64, 64, 3), dtype=torch.uint8)
    torch.testing.assert_close(a(frames), b(frames), rtol=1e-4, atol=1e-5)


def test_residual_block_formula() -> None:
    torch.manual_seed(0)
    blk = ResidualBlock(3, 4)
    x = torch.randn(2, 3, 9, 9)
    h = F.relu(blk.conv1(x))
    y = F.relu(h + blk.conv3(F.relu(blk.conv2(h))))
    want = F.max_pool2d(y, 3, 2, padding=1)
    torch.testing.assert_close(blk(x), want)
    assert blk(x).shape == (2, 4, 5, 5)


def test_vision_rejects_bad_frames() -> None:
    enc = VisionEncoder(16, (4,))
    with pytest.raises(ValueError, match="64, 64, 3"):
        enc(torch.zeros(2, 32, 32, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="at least one"):
        VisionEncoder(16, ())


def test_touch_encoder_paper_shapes_skip_and_causality() -> None:
    torch.manual_seed(0)
    enc = TouchEncoder()
    assert [l.out_features for l in enc.mlp] == [256, 256, 256, 128] and enc.mlp[0].in_features == 63
    assert enc.lstm.hidden_size == 128
    t = torch.randn(2, 7, 63)
    x = enc(t)
    assert x.shape == (2, 7, 128)
    h = t
    for i, layer in enumerate(enc.mlp):
        h = layer(h)
        h = F.relu(h) if i < 3 else h
    torch.testing.assert_close(x, enc.lstm(h)[0] + h)
    t2 = t.clone()
    t2[:, 4:] += 1.0
    x2 = enc(t2)
    torch.testing.assert_close(x2[:, :4], x[:, :4])  # the past does not see the future
    assert not torch.allclose(x2[:, 4:], x[:, 4:])
    with pytest.raises(ValueError, match="63"):
        enc(torch.randn(2, 7, 10))


def test_touch_input_and_normalizer() -> None:
    ep = synthetic_paired_episodes(1, 12, seed=3, image_size=16)[0]
    t = touch_input(ep)
    assert t.shape == (12, 63) and t.dtype == np.float32
    np.testing.assert_array_equal(t[:, :24], ep[TOUCH_INPUT_KEYS[0]])
    with pytest.raises(ValueError, match="joints_vel"):
        touch_input({k: v for k, v in ep.items() if k != TOUCH_INPUT_KEYS[1]})

    rng = np.random.default_rng(0)
    a, b = rng.normal(5, 2, (30, 4)), rng.normal(5, 2, (20, 4))
    a[:, 3] = b[:, 3] = 7.0  # a constant dimension
    norm = Normalizer.from_arrays([a, b])
    both = np.concatenate([a, b])
    np.testing.assert_allclose(norm.mean.numpy(), both.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.std.numpy()[:3], both.std(0)[:3], rtol=1e-5)
    assert float(norm.std[3]) == 1.0
    z = norm(torch.from_numpy(both).float())
    np.testing.assert_allclose(z[:, :3].mean(0).numpy(), 0, atol=1e-5)
    assert set(norm.state_dict()) == {"mean", "std"}
    with pytest.raises(ValueError, match="D changed"):
        Normalizer.from_arrays([a, b[:, :2]])
    with pytest.raises(ValueError, match="no data"):
        Normalizer.from_arrays([])
    with pytest.raises(ValueError, match="positive"):
        Normalizer(np.zeros(2), np.zeros(2))


def test_decoder_paper_shapes() -> None:
    torch.manual_seed(0)
    dec = Decoder()
    assert dec.fc.out_features == 2 * 2 * 256
    assert [c.out_channels for c in dec.convs] == [256, 128, 64, 32, 16]
    assert dec.out.out_channels == 3 and dec.out.kernel_size == (3, 3)
    y = dec(torch.randn(2, 3, 128))
    assert y.shape == (2, 3, 64, 64, 3)
    small = Decoder(8, (8, 4), channels_last=False)
    other = Decoder(8, (8, 4), channels_last=True)
    other.load_state_dict(small.state_dict())
    x = torch.randn(3, 8)
    assert small(x).shape == (3, 8, 8, 3)
    torch.testing.assert_close(small(x), other(x), rtol=1e-4, atol=1e-5)


def test_synthetic_episodes_contract_and_determinism() -> None:
    eps = synthetic_paired_episodes(3, 10, seed=1)
    again = synthetic_paired_episodes(5, 10, seed=1)
    other = synthetic_paired_episodes(3, 10, seed=2)
    ep = eps[0]
    assert ep["camera"].shape == (10, 64, 64, 3) and ep["camera"].dtype == np.uint8
    assert ep["shadowhand_motor/joints_pos"].shape == (10, 24)
    assert ep["shadowhand_motor/joints_vel"].shape == (10, 24)
    assert ep["shadowhand_motor/spatial_touch"].shape == (10, 15)
    assert ep["actions"].shape == (10, 20) and ep["actions"].dtype == np.float32
    assert [e["object_id"] for e in eps] == [0, 1, 2]
    for a, b in zip(eps, again):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(eps[0]["camera"], other[0]["camera"])
    # the frames move: vision carries the time-varying latent touch depends on
    assert np.abs(ep["camera"][0].astype(int) - ep["camera"][-1].astype(int)).mean() > 1


def test_flush_denormals_zeroes_denormal_floats():
    from cmtouch.models.runtime import flush_denormals

    if not flush_denormals():
        pytest.skip("this CPU cannot flush denormals")
    tiny = torch.tensor([1e-39], dtype=torch.float32)  # below float32's smallest normal (1.2e-38)
    assert float(tiny * 1.0) == 0.0
    assert float(torch.tensor([1e-30]) * 1.0) > 0.0  # normal floats are untouched


def test_configure_cpu_pins_threads_and_flushes_denormals():
    from cmtouch.models.runtime import configure_cpu

    before = torch.get_num_threads()
    try:
        configure_cpu(1)
        assert torch.get_num_threads() == 1
        configure_cpu(0)  # 0 leaves the setting alone
        assert torch.get_num_threads() == 1
        if torch.set_flush_denormal(True):
            assert float(torch.tensor([1e-39]) * 1.0) == 0.0
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("chunk", [1, 3, 4, 7])
def test_conv_chunks_match_one_call(chunk: int) -> None:
    """Encoding or decoding a few frames per conv call gives one call's outputs and gradients (to 1e-6)."""
    torch.manual_seed(0)
    enc = VisionEncoder(16, (4, 8, 8))
    dec = Decoder(16, (8, 4, 4))
    frames = torch.randint(0, 256, (7, 64, 64, 3), dtype=torch.uint8)
    z = torch.randn(7, 16)

    def run(module: torch.nn.Module, inp: torch.Tensor, c: int) -> tuple[torch.Tensor, list[torch.Tensor]]:
        module.conv_chunk = c
        module.zero_grad()
        out = module(inp)
        out.square().mean().backward()
        return out.detach(), [p.grad.clone() for p in module.parameters()]

    for module, inp in ((enc, frames), (dec, z)):
        out1, grads1 = run(module, inp, 0)
        out2, grads2 = run(module, inp, chunk)
        torch.testing.assert_close(out2, out1, rtol=1e-6, atol=1e-6)
        for a, b in zip(grads2, grads1):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
