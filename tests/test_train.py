"""The pretraining loop: determinism, exact resume, checkpoints, CLI, DDP (1 process, gloo)."""

from __future__ import annotations

import dataclasses
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

from cmtouch import train
from cmtouch.data.schema import touch_input
from cmtouch.data.synthetic import synthetic_paired_episodes
from cmtouch.models.touch import Normalizer
from cmtouch.train import EpisodeBatches, ExistingRun, PretrainConfig, load_encoder, pretrain, read_loss_csv

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def episodes() -> list[dict]:
    return synthetic_paired_episodes(5, 14, seed=0, image_size=16)


def tiny(out: Path, objective: str = "l3", **kw) -> PretrainConfig:
    base = dict(
        objective=objective, out_dir=str(out), steps=6, batch_size=3, seq_len=10, vision_steps=4,
        ckpt_every=3, latent_dim=16, vision_channels=(4, 8), touch_hidden=(32, 16), head_hidden=16,
        decoder_channels=(8, 8, 4), image_size=16, device="cpu", lr=1e-3,
    )
    base.update(kw)
    return PretrainConfig(**base)


def _history(path: Path) -> list[tuple[int, float]]:
    ckpt = torch.load(path, weights_only=True)
    return [(int(s), float(l)) for s, l, _ in ckpt["history"].tolist()]


@pytest.mark.parametrize("objective", ["l3", "gen", "cpc_h"])
def test_resume_from_a_periodic_checkpoint_is_bit_exact(tmp_path: Path, episodes: list[dict], objective: str) -> None:
    full = pretrain(tiny(tmp_path / "a", objective, ckpt_every=2, keep_checkpoints=5, prefetch=0), episodes, progress=False)
    # an "interrupted" run: only the step-2 checkpoint survived; resume it elsewhere with prefetching on
    (tmp_path / "b").mkdir()
    shutil.copy(tmp_path / "a" / "ckpt-00000002.pt", tmp_path / "b" / "ckpt-00000002.pt")
    resumed = pretrain(tiny(tmp_path / "b", objective, ckpt_every=2, keep_checkpoints=5, prefetch=2), episodes, progress=False)
    assert _history(full) == _history(resumed)  # every loss identical, bit for bit
    a = torch.load(full, weights_only=True)
    b = torch.load(resumed, weights_only=True)
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert [s for s, _ in _history(full)] == list(range(1, 7))


def test_resume_with_more_steps_continues_exactly(tmp_path: Path, episodes: list[dict]) -> None:
    one_go = pretrain(tiny(tmp_path / "a", "cmdc", steps=6), episodes, progress=False)
    pretrain(tiny(tmp_path / "b", "cmdc", steps=3), episodes, progress=False)
    two_go = pretrain(tiny(tmp_path / "b", "cmdc", steps=6), episodes, progress=False)
    assert _history(one_go) == _history(two_go)
    rows = read_loss_csv(tmp_path / "b" / "loss.csv")
    assert [(s, l) for s, l, _ in rows] == _history(two_go)
    assert all(b[2] >= a[2] for a, b in zip(rows, rows[1:]))  # seconds accumulate across the resume
    assert (tmp_path / "b" / "loss.png").stat().st_size > 0


def test_determinism_and_seed(tmp_path: Path, episodes: list[dict]) -> None:
    a = _history(pretrain(tiny(tmp_path / "a", "cmc", steps=3), episodes, progress=False))
    b = _history(pretrain(tiny(tmp_path / "b", "cmc", steps=3), episodes, progress=False))
    c = _history(pretrain(tiny(tmp_path / "c", "cmc", steps=3, seed=1), episodes, progress=False))
    assert a == b and a != c


def test_checkpoint_contents_and_load_encoder(tmp_path: Path, episodes: list[dict]) -> None:
    cfg = tiny(tmp_path, "tcn", steps=2)
    path = pretrain(cfg, episodes, progress=False)
    ckpt = torch.load(path, weights_only=True)
    assert {"model", "optimizer", "rng", "step", "config", "normalizer", "history"} <= set(ckpt)
    assert ckpt["step"] == 2 and set(ckpt["rng"]) >= {"torch", "numpy", "python"}
    assert PretrainConfig.from_dict(ckpt["config"]) == cfg
    want = Normalizer.from_arrays([touch_input(e) for e in episodes])
    torch.testing.assert_close(ckpt["normalizer"]["mean"], want.mean)
    enc, norm = load_encoder(path)
    assert not enc.training
    for k, v in enc.state_dict().items():
        assert torch.equal(v, ckpt["model"][f"touch.{k}"])
    t = torch.from_numpy(touch_input(episodes[0]))[None]
    assert enc(norm(t)).shape == (1, 14, 16)
    # a finished run returns at once; a different config in the same directory is refused
    mtime = path.stat().st_mtime_ns
    assert pretrain(cfg, episodes, progress=False) == path and path.stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="seed"):
        pretrain(dataclasses.replace(cfg, seed=7), episodes, progress=False)
    with pytest.raises(ValueError, match="cmtouch.pretrain"):
        torch.save({"format": "other"}, tmp_path / "x.pt")
        load_encoder(tmp_path / "x.pt")


def test_keeps_only_recent_checkpoints(tmp_path: Path, episodes: list[dict]) -> None:
    pretrain(tiny(tmp_path, "cmc", steps=6, ckpt_every=1, keep_checkpoints=2), episodes, progress=False)
    assert sorted(p.name for p in tmp_path.glob("ckpt-*.pt")) == ["ckpt-00000004.pt", "ckpt-00000005.pt", "ckpt-00000006.pt"]


def test_episode_batches(episodes: list[dict]) -> None:
    src = EpisodeBatches(episodes, PretrainConfig(batch_size=4, seq_len=10, vision_steps=3))
    a, b, c = src.batch(5), src.batch(5), src.batch(6)
    assert torch.equal(a.touch, b.touch) and torch.equal(a.v_steps, b.v_steps)
    assert not torch.equal(a.v_steps, c.v_steps) or not torch.equal(a.touch, c.touch)
    assert a.touch.shape == (4, 10, 63) and a.v_steps.shape == (4, 3) and a.frames.shape == (4, 3, 16, 16, 3)
    assert bool((a.v_steps[:, 1:] > a.v_steps[:, :-1]).all())  # sorted, distinct
    for i in range(4):
        ep = episodes[int(a.episodes[i])]
        t_all = touch_input(ep)
        start = int(np.flatnonzero((t_all[:, None, :] == a.touch[i, 0].numpy()).all(-1))[0])
        np.testing.assert_array_equal(a.touch[i].numpy(), t_all[start : start + 10])
        np.testing.assert_array_equal(a.frames[i].numpy(), ep["camera"][start + a.v_steps[i].numpy()])
    full = EpisodeBatches(episodes, PretrainConfig(batch_size=2, seq_len=10)).batch(0)
    assert torch.equal(full.v_steps, torch.arange(10).expand(2, 10))
    with pytest.raises(ValueError, match="seq_len"):
        EpisodeBatches(episodes, PretrainConfig(batch_size=2, seq_len=20))
    other_rank = EpisodeBatches(episodes, PretrainConfig(batch_size=4, seq_len=10, vision_steps=3), rank=1).batch(5)
    assert not torch.equal(other_rank.touch, a.touch)


def test_shuffled_pairs_take_frames_from_a_fixed_derangement(episodes: list[dict]) -> None:
    config = PretrainConfig(batch_size=4, seq_len=10, vision_steps=3)
    paired = EpisodeBatches(episodes, config)
    shuffled = EpisodeBatches(episodes, dataclasses.replace(config, shuffled_pairs=True))
    perm = shuffled.frame_source
    assert sorted(perm.tolist()) == list(range(len(episodes))) and not np.any(perm == np.arange(len(episodes)))
    np.testing.assert_array_equal(perm, EpisodeBatches(episodes, dataclasses.replace(config, shuffled_pairs=True)).frame_source)
    a, b = paired.batch(3), shuffled.batch(3)
    # Same windows and steps; only where the frames come from differs.
    assert torch.equal(a.touch, b.touch) and torch.equal(a.v_steps, b.v_steps) and torch.equal(a.episodes, b.episodes)
    for i in range(4):
        e = int(b.episodes[i])
        t_all = touch_input(episodes[e])
        start = int(np.flatnonzero((t_all[:, None, :] == b.touch[i, 0].numpy()).all(-1))[0])
        np.testing.assert_array_equal(b.frames[i].numpy(), episodes[int(perm[e])]["camera"][start + b.v_steps[i].numpy()])
    with pytest.raises(ValueError, match="shuffled_pairs"):
        EpisodeBatches(episodes[:1], PretrainConfig(batch_size=1, seq_len=10, vision_steps=3, shuffled_pairs=True))


def test_config_validation() -> None:
    assert PretrainConfig(objective="CM-CPC-H").objective == "cpc_h"
    assert PretrainConfig(objective="gen").learning_rate == 1e-3 and PretrainConfig(objective="l3").learning_rate == 1e-4
    assert all(f.metadata.get("help") for f in dataclasses.fields(PretrainConfig))
    for kw, msg in [
        (dict(vision_steps=300), "vision_steps"),
        (dict(objective="tcn", vision_steps=1), "tcn"),
        (dict(objective="gen", image_size=16), "decoder"),
        (dict(precision="fp8"), "precision"),
        (dict(device="tpu"), "device"),
        (dict(touch_hidden=(32, 64)), "latent_dim"),
        (dict(objective="byol"), "valid: l3"),
    ]:
        with pytest.raises(ValueError, match=msg):
            PretrainConfig(**kw)
    with pytest.raises(ValueError, match="unknown keys"):
        PretrainConfig.from_dict({"objective": "l3", "bogus": 1})
    with pytest.raises(dataclasses.FrozenInstanceError):
        PretrainConfig().steps = 3  # type: ignore[misc]


def test_frame_size_must_match(tmp_path: Path, episodes: list[dict]) -> None:
    with pytest.raises(ValueError, match="image_size"):
        pretrain(tiny(tmp_path, "cmc", image_size=32), episodes, progress=False)


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # paper-size modules, a tiny batch
    argv = ["--objective", "CM-CPC", "--synthetic", "3", "--steps", "2", "--out", str(tmp_path / "run"),
            "--batch", "2", "--seq-len", "25", "--vision-steps", "2", "--ckpt-every", "1", "--device", "cpu",
            "--no-progress", "--classes", "0,1"]
    assert train.main(argv) == 0
    out = capsys.readouterr().out.strip()
    assert out.endswith("ckpt-00000002.pt") and Path(out).exists()
    ckpt = torch.load(out, weights_only=True)
    assert ckpt["config"]["classes"] == [0, 1] and ckpt["config"]["objective"] == "cpc"
    assert train.main(["--objective", "simclr", "--synthetic", "2", "--steps", "1", "--out", str(tmp_path / "x")]) == 2
    assert "valid: l3" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["--objective", "l3", "--steps", "1", "--out", str(tmp_path / "y")])  # no data source


def test_load_train_episodes_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="tfrecord"):
        train.load_train_episodes(tmp_path)


def test_ddp_single_process_gloo_matches_plain(tmp_path: Path, episodes: list[dict], monkeypatch: pytest.MonkeyPatch) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for k, v in {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": "0", "WORLD_SIZE": "1", "LOCAL_RANK": "0"}.items():
        monkeypatch.setenv(k, v)
    plain = _history(pretrain(tiny(tmp_path / "plain", "cpc", steps=3), episodes, progress=False))
    ddp = _history(pretrain(tiny(tmp_path / "ddp", "cpc", steps=3), episodes, progress=False, distributed=True))
    assert not torch.distributed.is_initialized()  # the group is torn down
    assert [s for s, _ in ddp] == [1, 2, 3]
    np.testing.assert_allclose([l for _, l in ddp], [l for _, l in plain], rtol=1e-6)


def test_load_train_episodes_from_tfrecords(tmp_path: Path) -> None:
    from cmtouch.data.tfrecord import write_episodes

    eps = synthetic_paired_episodes(9, 12, seed=0, num_classes=3)
    write_episodes(tmp_path / "shard-00000.tfrecord", eps[:5])
    (tmp_path / "sub").mkdir()
    write_episodes(tmp_path / "sub" / "shard-00001.tfrecord", eps[5:])
    write_episodes(tmp_path / "props_all_im64_val.tfrecords", eps[:2])  # held out by name
    loaded = train.load_train_episodes(tmp_path)
    assert sorted(e["episode_index"] for e in loaded) == list(range(9))
    one = next(e for e in loaded if e["episode_index"] == 4)
    np.testing.assert_array_equal(one["camera"], eps[4]["camera"])
    np.testing.assert_array_equal(touch_input(one), touch_input(eps[4]))
    split = train.load_train_episodes(tmp_path, classes=[0, 2], test_per_class=1, split_seed=3)
    assert sorted(int(e["object_id"]) for e in split) == [0, 0, 2, 2]
    again = train.load_train_episodes(tmp_path, classes=[0, 2], test_per_class=1, split_seed=3)
    assert [e["episode_index"] for e in split] == [e["episode_index"] for e in again]
    with pytest.raises(ValueError, match="classes"):
        train.load_train_episodes(tmp_path, classes=[7])
    cfg = tiny(tmp_path / "run", "cmc", steps=2, seq_len=8, image_size=64, vision_channels=(4,), data_dir=str(tmp_path),
               test_per_class=1)
    assert pretrain(cfg, progress=False).exists()


def test_changed_config_is_moved_aside_not_lost(tmp_path):
    from cmtouch.data.synthetic import synthetic_paired_episodes
    from cmtouch.train import PretrainConfig, list_checkpoints, pretrain

    eps = synthetic_paired_episodes(4, 12, 0)
    base = dict(objective="tcn", out_dir=str(tmp_path / "run"), steps=2, batch_size=2, seq_len=8,
                vision_steps=4, ckpt_every=0, device="cpu", touch_hidden=(16, 16), latent_dim=16,
                vision_channels=(4, 4, 4, 4), head_hidden=16)
    pretrain(PretrainConfig(**base), eps, progress=False)
    changed = PretrainConfig(**{**base, "seq_len": 10})
    with pytest.raises(ValueError, match="different config"):
        pretrain(changed, eps, progress=False)
    pretrain(changed, eps, existing=ExistingRun(on_config_change="replace"), progress=False)
    assert list_checkpoints(tmp_path / "run.replaced-1")  # the old run is kept
    assert list_checkpoints(tmp_path / "run")


def test_rng_state_of_a_cpu_run_holds_no_cuda_state_and_restores_any_saved_one() -> None:
    from cmtouch.train.checkpoint import rng_state, set_rng_state

    state = rng_state(torch.device("cpu"))
    assert "cuda" not in state
    expected = torch.rand(3)
    torch.set_rng_state(state["torch"])
    # A checkpoint written on 8 GPUs resumes on a CPU (or on one GPU): only states that exist are restored.
    set_rng_state({**state, "cuda": [torch.zeros(16, dtype=torch.uint8)] * 8}, torch.device("cpu"))
    assert torch.equal(torch.rand(3), expected)


def test_cuda_requested_on_a_cpu_build_says_how_to_install(monkeypatch) -> None:
    from cmtouch.train.distributed import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.version, "cuda", None)
    with pytest.raises(ValueError, match="CPU build.*make install TORCH="):
        resolve_device(PretrainConfig(device="cuda"), 0)


def test_auto_precision_is_bf16_only_where_the_cpu_has_bf16_instructions(monkeypatch) -> None:
    from cmtouch.train import resolve_precision

    cpu = torch.device("cpu")
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    # oneDNN says yes on AVX-512 CPUs that only emulate bf16; auto must not follow it there.
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: True, raising=False)
    assert resolve_precision("auto", cpu) == "fp32"
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert resolve_precision("auto", cpu) == "bf16" and resolve_precision("fp32", cpu) == "fp32"


@pytest.mark.parametrize("objective", ["cmc", "gen"])
def test_conv_chunks_auto_on_cpu_and_one_call_loss_to_float_noise(objective: str, episodes: list[dict]) -> None:
    """``conv_chunk = -1`` (the default) splits the conv stack at the module's measured CPU size (20 frames, 40
    latents) on a CPU and runs one call elsewhere, and a chunked step's loss is one call's to float noise from
    the same init and batch."""
    from cmtouch.models.vision import run_in_chunks
    from cmtouch.train.model import CrossModalModel

    cfg = tiny(Path("unused"), objective, batch_size=5, seq_len=12, vision_steps=10)  # 50 frames / latents a step
    assert cfg.conv_chunk == -1
    source = EpisodeBatches(episodes, cfg)
    torch.manual_seed(0)
    chunked_model = CrossModalModel(cfg, Normalizer.from_arrays(source.touch))
    one_call_model = CrossModalModel(dataclasses.replace(cfg, conv_chunk=0), Normalizer.from_arrays(source.touch))
    one_call_model.load_state_dict(chunked_model.state_dict())
    conv = chunked_model.objective.decoder if objective == "gen" else chunked_model.vision
    assert conv.conv_chunk == -1 and conv.CPU_CONV_CHUNK < 5 * 10  # the call is split on a CPU
    first = conv.convs[0] if objective == "gen" else conv.blocks[0]
    calls: list[int] = []
    first.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    b = source.batch(1)
    batch = (b.touch, b.v_steps, b.frames)
    with torch.no_grad():
        chunked = chunked_model(*batch, torch.Generator().manual_seed(0)).item()
        one_call = one_call_model(*batch, torch.Generator().manual_seed(0)).item()
    assert calls == [conv.CPU_CONV_CHUNK] * (50 // conv.CPU_CONV_CHUNK) + [50 % conv.CPU_CONV_CHUNK] * (50 % conv.CPU_CONV_CHUNK > 0)
    assert chunked == pytest.approx(one_call, rel=1e-5, abs=1e-6)
    meta = []  # off a CPU (here the meta device) -1 is one call
    run_in_chunks(lambda t: meta.append(t.shape[0]) or t, torch.empty(50, 3, device="meta"), -1, conv.CPU_CONV_CHUNK)
    assert meta == [50]
