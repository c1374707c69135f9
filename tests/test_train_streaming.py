"""Frames streamed from the frame cache: the same batches and the same run as in memory, built once, bounded memory;
the reused batch buffers; the deterministic mode; what a CPU run leaves of CUDA; v_steps kept on the host under DDP."""

from __future__ import annotations

import fcntl
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from cmtouch.data.dataset import resolve_dataset
from cmtouch.data.framecache import CachedCamera, FrameCache, build_frame_cache, cache_key, open_frame_cache
from cmtouch.data.synthetic import synthetic_paired_episodes
from cmtouch.data.tfrecord import write_episodes
from cmtouch.train import EpisodeBatches, PretrainConfig, load_train_episodes, prefetched, pretrain
from cmtouch.train.batches import cached_train_episodes

torch.set_num_threads(1)
FIELDS = ("touch", "v_steps", "frames", "episodes")


@pytest.fixture()
def data_dir(tmp_path: Path) -> Path:
    """A manifest-less dataset of 7 train episodes (two shards) and a held-out file, 64×64 frames, 12 steps."""
    d = tmp_path / "data"
    d.mkdir()
    eps = synthetic_paired_episodes(9, 12, seed=0, num_classes=3)
    write_episodes(d / "shard-00000.tfrecord", eps[:4])
    write_episodes(d / "shard-00001.tfrecord", eps[4:7])
    write_episodes(d / "props_all_im64_val.tfrecords", eps[7:])
    return d


def _equal(a, b) -> bool:
    return all(torch.equal(getattr(a, k), getattr(b, k)) for k in FIELDS)


@pytest.mark.parametrize(("vision_steps", "shuffled"), [(3, False), (0, False), (4, True)])
def test_cached_batches_equal_in_memory_batches(data_dir: Path, vision_steps: int, shuffled: bool) -> None:
    ram = load_train_episodes(data_dir, classes=[0, 2], test_per_class=1, split_seed=3)
    cached = cached_train_episodes(data_dir, data_dir / ".frame-cache", [0, 2], 1, 3)
    assert [e["episode_index"] for e in cached] == [e["episode_index"] for e in ram]
    assert all(isinstance(e["camera"], CachedCamera) for e in cached)  # the frames stay on disk
    config = PretrainConfig(batch_size=4, seq_len=10, vision_steps=vision_steps, seed=5, shuffled_pairs=shuffled)
    old, new = EpisodeBatches(ram, config), EpisodeBatches(cached, config)
    for depth in (0, 1, 3):
        for step, batch in prefetched(new, 1, 9, depth, pin=False):
            assert _equal(old.batch(step), batch), (depth, step)
    for step in (0, 4):
        assert _equal(old.batch(step), new.batch(step))
        np.testing.assert_array_equal(np.asarray(cached[1]["camera"]), ram[1]["camera"])  # the memory-mapped view


def test_a_run_from_the_cache_equals_a_run_in_memory(tmp_path: Path, data_dir: Path) -> None:
    base = dict(objective="cmc", steps=4, batch_size=2, seq_len=8, vision_steps=3, ckpt_every=2, latent_dim=16,
                vision_channels=(4,), touch_hidden=(16, 16), head_hidden=16, image_size=64, device="cpu",
                lr=1e-3, test_per_class=1)
    from_disk = pretrain(PretrainConfig(**base, out_dir=str(tmp_path / "disk"), data_dir=str(data_dir)), progress=False)
    in_ram = pretrain(PretrainConfig(**base, out_dir=str(tmp_path / "ram")),
                      load_train_episodes(data_dir, test_per_class=1), progress=False)
    a, b = torch.load(from_disk, weights_only=True), torch.load(in_ram, weights_only=True)
    assert a["history"][:, :2].tolist() == b["history"][:, :2].tolist()  # every loss, bit for bit
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert all(torch.equal(a["normalizer"][k], b["normalizer"][k]) for k in a["normalizer"])
    assert len(list((data_dir / ".frame-cache").glob("frames-*"))) == 1


def test_the_cache_is_built_once_and_reused(tmp_path: Path, data_dir: Path) -> None:
    files = resolve_dataset(data_dir)
    where = tmp_path / "cache"
    first = open_frame_cache(files, where)
    inode = (first.directory / "frames.u8").stat().st_ino
    assert open_frame_cache(files, where).directory == first.directory
    assert (first.directory / "frames.u8").stat().st_ino == inode  # not rebuilt
    assert len(first) == 7 and first.nbytes == 7 * 12 * 64 * 64 * 3
    assert [p.name for p in where.iterdir() if not p.name.endswith(".lock")] == [first.directory.name]  # no temporary


def test_a_second_builder_waits_for_the_first_and_reuses_its_cache(tmp_path: Path, data_dir: Path) -> None:
    files = resolve_dataset(data_dir)
    where = tmp_path / "cache"
    where.mkdir()
    lock = os.open(where / f".frames-{cache_key(files)}.lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(lock, fcntl.LOCK_EX)  # a builder at work
    opened: list[FrameCache] = []
    waiter = threading.Thread(target=lambda: opened.append(open_frame_cache(files, where)))
    waiter.start()
    time.sleep(0.5)
    assert waiter.is_alive() and not list(where.glob("frames-*")), "the second builder did not wait"
    built = build_frame_cache(files.iter_episodes("train"), where / f"frames-{cache_key(files)}")
    os.close(lock)  # the first builder is done
    waiter.join(timeout=30)
    assert opened and opened[0].directory == built
    assert (built / "frames.u8").stat().st_ino == os.stat(opened[0].directory / "frames.u8").st_ino


def test_a_race_lost_at_the_rename_keeps_the_winners_cache(tmp_path: Path, data_dir: Path) -> None:
    files = resolve_dataset(data_dir)
    final = tmp_path / "cache" / "frames-x"
    episodes = list(files.iter_episodes("train"))
    build_frame_cache(episodes, final)
    inode = (final / "frames.u8").stat().st_ino
    assert build_frame_cache(episodes, final) == final  # another host's builder finishing second
    assert (final / "frames.u8").stat().st_ino == inode and [p.name for p in final.parent.iterdir()] == ["frames-x"]


def test_new_contents_get_a_new_cache_and_the_old_one_goes(tmp_path: Path, data_dir: Path) -> None:
    where = tmp_path / "cache"
    old = open_frame_cache(resolve_dataset(data_dir), where).directory
    write_episodes(data_dir / "shard-00001.tfrecord", synthetic_paired_episodes(3, 12, seed=1, num_classes=3))
    new = open_frame_cache(resolve_dataset(data_dir), where)
    assert new.directory != old and not old.exists()
    fresh = load_train_episodes(data_dir)
    np.testing.assert_array_equal(np.asarray(new.episodes()[-1]["camera"]), fresh[-1]["camera"])


def test_a_damaged_cache_or_an_unwritable_place_is_one_clear_error(tmp_path: Path, data_dir: Path) -> None:
    files = resolve_dataset(data_dir)
    cache = open_frame_cache(files, tmp_path / "cache")
    with open(cache.directory / "frames.u8", "r+b") as f:
        f.truncate(1000)
    with pytest.raises(ValueError, match=r"frames\.u8 is not the .* bytes its index says; delete the directory"):
        open_frame_cache(files, tmp_path / "cache")
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=r"cannot write to .*file/sub.*--frame-cache"):
        open_frame_cache(files, tmp_path / "file" / "sub")


def test_a_killed_builders_leftover_is_removed(tmp_path: Path, data_dir: Path) -> None:
    files = resolve_dataset(data_dir)
    where = tmp_path / "cache"
    stale = where / f".frames-{cache_key(files)}.tmp-999999999-0abc"
    stale.mkdir(parents=True)
    (stale / "frames.u8").write_bytes(b"x")
    os.utime(stale, (time.time() - 3600, time.time() - 3600))
    open_frame_cache(files, where)
    assert not stale.exists()


def test_a_held_batch_is_never_overwritten_by_the_prefetch_thread() -> None:
    source = EpisodeBatches(synthetic_paired_episodes(5, 14, seed=0, image_size=16),
                            PretrainConfig(batch_size=3, seq_len=10, vision_steps=4))
    for step, batch in prefetched(source, 1, 6, depth=2, pin=False):
        time.sleep(0.05)  # the thread runs ahead as far as it may
        assert _equal(batch, source.batch(step)), step


def test_deterministic_mode_sets_and_restores_the_kernel_settings(tmp_path: Path) -> None:
    from cmtouch.train.distributed import deterministic_kernels

    before = (torch.are_deterministic_algorithms_enabled(), torch.backends.cudnn.benchmark)
    with deterministic_kernels(True):
        assert torch.are_deterministic_algorithms_enabled() and not torch.backends.cudnn.benchmark
        assert torch.backends.cudnn.deterministic and os.environ["CUBLAS_WORKSPACE_CONFIG"] in (":4096:8", ":16:8")
    assert (torch.are_deterministic_algorithms_enabled(), torch.backends.cudnn.benchmark) == before
    eps = synthetic_paired_episodes(4, 12, seed=0, image_size=16)
    base = dict(objective="cpc", steps=3, batch_size=2, seq_len=10, vision_steps=4, latent_dim=16,
                vision_channels=(4, 8), touch_hidden=(16, 16), head_hidden=16, image_size=16, device="cpu")
    runs = [torch.load(pretrain(PretrainConfig(**base, out_dir=str(tmp_path / str(d)), deterministic=d), eps,
                                progress=False), weights_only=True) for d in (False, True)]
    assert runs[0]["history"][:, :2].tolist() == runs[1]["history"][:, :2].tolist()  # the CPU path was already


def test_a_cpu_run_leaves_cuda_uninitialised(tmp_path: Path) -> None:
    """Meaningful on a CUDA build of torch: saving a CPU run's RNG state must not start CUDA."""
    if torch.cuda.is_initialized():
        pytest.skip("CUDA was initialised earlier in this process")
    eps = synthetic_paired_episodes(3, 10, seed=0, image_size=16)
    cfg = PretrainConfig(objective="tcn", out_dir=str(tmp_path), steps=2, batch_size=2, seq_len=8, vision_steps=4,
                         latent_dim=16, vision_channels=(4,), touch_hidden=(16, 16), head_hidden=16, image_size=16,
                         device="cpu")
    ckpt = torch.load(pretrain(cfg, eps, progress=False), weights_only=True)
    assert "cuda" not in ckpt["rng"] and not torch.cuda.is_initialized()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_an_8_gpu_checkpoints_rng_resumes_on_one_gpu() -> None:
    from cmtouch.train.checkpoint import rng_state, set_rng_state

    gpu = torch.device("cuda:0")
    state = rng_state(gpu)
    expected = torch.rand(3, device=gpu)
    set_rng_state({**state, "cuda": state["cuda"] * 8}, gpu)
    assert torch.equal(torch.rand(3, device=gpu), expected)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_ddp_on_a_gpu_leaves_v_steps_on_the_host(monkeypatch: pytest.MonkeyPatch) -> None:
    import socket

    import torch.distributed as dist

    from cmtouch.train.distributed import DistInfo, data_parallel

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", str(port))
    dist.init_process_group("nccl", rank=0, world_size=1)
    seen: list[torch.device] = []

    class Probe(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(1))

        def forward(self, x: torch.Tensor, v_steps: torch.Tensor) -> torch.Tensor:
            seen.append(v_steps.device)
            return (self.w * x).sum()

    try:
        model = data_parallel(Probe().cuda(), DistInfo(0, 1, 0, True))
        model(torch.ones(2, device="cuda"), torch.arange(2)).backward()
    finally:
        dist.destroy_process_group()
    assert seen == [torch.device("cpu")]


@pytest.mark.parametrize("max_span", [1024, 2])
def test_read_rows_equals_indexing_the_mapped_frames(tmp_path: Path, max_span: int,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """One read straight into place, one read of the span and a gather, or (rows spread wider) one read a run."""
    from cmtouch.data import framecache

    monkeypatch.setattr(framecache, "MAX_SPAN", max_span)
    cache = FrameCache(build_frame_cache(synthetic_paired_episodes(2, 12, seed=0, image_size=8), tmp_path / "f"))
    for rows in ([3, 4, 5], [0, 2, 3, 9], [13, 14, 20, 23], [7]):
        rows_ = np.array(rows)
        out = np.empty((len(rows_), 8, 8, 3), np.uint8)
        cache.read_rows(out, rows_)
        np.testing.assert_array_equal(out, np.asarray(cache.frames)[rows_])
