"""Evaluation reads each checkpoint file once per version, and every caller still gets its own encoder."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from cmtouch.data.synthetic import synthetic_paired_episodes
from cmtouch.evaluate.encoders import load_source_encoder
from cmtouch.train import PretrainConfig, pretrain
from cmtouch.train import checkpoint as ckpt_module


def _run(out: Path, seed: int) -> Path:
    cfg = PretrainConfig(objective="cmc", out_dir=str(out), steps=2, batch_size=3, seq_len=10, vision_steps=4,
                         ckpt_every=0, latent_dim=16, vision_channels=(4,), touch_hidden=(16,), head_hidden=8,
                         image_size=16, device="cpu", lr=1e-3, seed=seed)
    return pretrain(cfg, synthetic_paired_episodes(4, 12, seed=0, image_size=16), progress=False)


def test_one_read_per_file_version_and_fresh_modules(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    a, b = _run(tmp_path / "a", seed=0), _run(tmp_path / "b", seed=1)
    reads: list[str] = []
    real = ckpt_module.load_checkpoint
    monkeypatch.setattr(ckpt_module, "load_checkpoint", lambda p, *x: reads.append(str(p)) or real(p, *x))
    ckpt_module._touch_part.cache_clear()

    first, second = load_source_encoder(a), load_source_encoder(a)
    assert reads == [str(a.resolve())]
    assert first.touch_steps == 2 * 3 * 10 and first.encoder is not second.encoder
    with torch.no_grad():  # a caller that changes its encoder (fine-tuning) changes no one else's
        next(first.encoder.parameters()).add_(1.0)
    fresh = load_source_encoder(a)
    assert all(torch.equal(p, q) for p, q in zip(second.encoder.parameters(), fresh.encoder.parameters()))
    assert not torch.equal(next(first.encoder.parameters()), next(fresh.encoder.parameters()))

    shutil.copy2(b, tmp_path / "copy.pt")
    (tmp_path / "copy.pt").replace(a)  # a rewritten file (a new inode, as atomic writes make) is read again
    again = load_source_encoder(a)
    assert len(reads) == 2
    want = torch.load(b, weights_only=True)["model"]
    assert all(torch.equal(v, want[f"touch.{k}"]) for k, v in again.encoder.state_dict().items())
