"""The one declaration of a pretraining run: :class:`PretrainConfig`.

Each field carries its help text (``metadata['help']``) and, where the values are a closed set, its
``metadata['choices']``: ``cmtouch pretrain``'s flags are generated from these fields
(:mod:`cmtouch.train.arguments`), so the command line adds no second default.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from cmtouch.data.schema import TOUCH_INPUT_KEYS
from cmtouch.models.decoder import PAPER_CHANNELS as DECODER_CHANNELS
from cmtouch.models.touch import PAPER_HIDDEN
from cmtouch.models.vision import PAPER_CHANNELS as VISION_CHANNELS
from cmtouch.objectives.registry import canonical_name, config_problems, learning_rate

PRECISIONS = ("fp32", "bf16", "auto")


def _f(default: Any, help_: str, choices: Sequence[Any] | None = None) -> Any:
    """A dataclass field whose help text (and closed set of values) the CLI and the docs reuse."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable default")
    metadata: dict[str, Any] = {"help": help_}
    if choices is not None:
        metadata["choices"] = tuple(choices)
    return field(default=default, metadata=metadata)


@dataclass(frozen=True)
class PretrainConfig:
    """Everything that defines a pretraining run (each field's ``metadata['help']`` says what it is).

    Defaults are the paper's setting except ``steps`` and ``ckpt_every``.
    """

    objective: str = _f("cmc", "objective: l3, cmdc, tcn, cmc, cpc, cpc_h, gen (paper spellings accepted)")
    out_dir: str = _f("artifacts/pretrain", "directory for ckpt-*.pt, loss.csv and loss.png")
    plot_loss: bool = _f(True, "draw loss.png beside loss.csv at the end (the pipeline's notebooks plot every run's "
                               "curve in one figure instead: a figure costs as much as a smoke run's training)")
    steps: int = _f(1000, "number of optimizer steps (paper: 300000)")
    data_dir: str | None = _f(None, "dataset directory of TFRecord shards (None: episodes passed in memory)")
    test_per_class: int = _f(0, "held-out episodes per class dropped from data_dir (cmtouch.data.splits; 0: none)")
    split_seed: int = _f(0, "seed of the train/test split (the one evaluation uses)")
    classes: tuple[int, ...] | None = _f(None, "object ids to pretrain on, e.g. Set1 (None: all)")
    seed: int = _f(0, "root seed: model init, batches, pairs")
    batch_size: int = _f(16, "sequences per batch B (paper: 16)")
    seq_len: int = _f(200, "steps per sequence T (paper: 200, the whole episode)")
    vision_steps: int = _f(0, "vision steps K sampled per sequence; 0 = all T (paper). Pairs use sampled steps only")
    ckpt_every: int = _f(1000, "checkpoint every N steps (0: only at the end)")
    keep_checkpoints: int = _f(2, "how many periodic checkpoints to keep besides the final one")
    keep_steps: tuple[int, ...] = _f((), "steps whose checkpoints are written and kept (the compute curve; 0 = the untrained init)")
    device: str = _f("auto", "auto (CUDA when present, else CPU), cpu, cuda or cuda:N")
    lr: float | None = _f(None, "Adam learning rate (None: paper's, 1e-3 for gen, 1e-4 otherwise)")
    latent_dim: int = _f(128, "size of vision and touch latents")
    vision_channels: tuple[int, ...] = _f(VISION_CHANNELS, "vision residual block widths")
    touch_hidden: tuple[int, ...] = _f(PAPER_HIDDEN, "touch MLP widths (last = LSTM size = latent_dim)")
    head_hidden: int = _f(256, "hidden width of the L3/CMDC heads")
    decoder_channels: tuple[int, ...] = _f(DECODER_CHANNELS, "CM-GEN decoder conv widths")
    image_size: int = _f(64, "camera frame side (64 in the paper; must match the data)")
    touch_keys: tuple[str, ...] = _f(TOUCH_INPUT_KEYS, "episode keys concatenated into the touch input")
    channels_last: bool = _f(True, "channels_last memory format for the convs (faster, same math)")
    conv_chunk: int = _f(-1, "frames per conv-stack call of the vision encoder (latents for CM-GEN's decoder): "
                             "-1 auto (on a CPU each module's measured CPU_CONV_CHUNK, 20 frames / 40 latents; elsewhere one call), "
                             "0 one call, N > 0 N at a time (same math, float-noise differences)")
    precision: str = _f("fp32", "fp32, bf16 (autocast; faster on CPUs with AMX / on GPUs, not bit-identical), or auto "
                                "(bf16 where the device runs it natively, else fp32; the choice is recorded in the checkpoint)",
                        choices=PRECISIONS)
    num_threads: int = _f(0, "torch intra-op threads (0: torch's default)")
    prefetch: int = _f(2, "batches assembled ahead by a background thread (0: inline)")
    frame_cache: str | None = _f(None, "directory of the data's frame cache, the decoded frames on disk, built once and "
                                       "shared by every rank and run (None: <data_dir>/.frame-cache)")
    deterministic: bool = _f(False, "deterministic kernels: torch.use_deterministic_algorithms, cuDNN's autotuner off, "
                                    "CUBLAS_WORKSPACE_CONFIG=:4096:8 (a CUDA run repeats itself bit for bit on the "
                                    "same GPU and software, somewhat slower; the CPU path is deterministic already)")
    shuffled_pairs: bool = _f(False, "control: each window's frames come from another episode (a fixed derangement "
                                     "of the episodes, same steps), so touch and vision are no longer paired")

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass normalisation)
        set_("objective", canonical_name(self.objective))
        for name in ("vision_channels", "touch_hidden", "decoder_channels"):
            set_(name, tuple(int(c) for c in getattr(self, name)))
        set_("keep_steps", tuple(sorted({int(s) for s in self.keep_steps})))
        set_("touch_keys", tuple(str(k) for k in self.touch_keys))
        if self.classes is not None:
            set_("classes", tuple(int(c) for c in self.classes))
        checks = [
            (self.steps >= 1, f"steps must be >= 1, got {self.steps}"),
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.seq_len >= 2, f"seq_len must be >= 2, got {self.seq_len}"),
            (0 <= self.vision_steps <= self.seq_len, f"vision_steps must be in [0, seq_len={self.seq_len}], got {self.vision_steps}"),
            (self.test_per_class >= 0, f"test_per_class must be >= 0, got {self.test_per_class}"),
            (self.ckpt_every >= 0, f"ckpt_every must be >= 0, got {self.ckpt_every}"),
            (self.keep_checkpoints >= 0, f"keep_checkpoints must be >= 0, got {self.keep_checkpoints}"),
            (self.conv_chunk >= -1, f"conv_chunk must be -1 (auto), 0 (one call) or a positive frame count, got {self.conv_chunk}"),
            (all(0 <= s <= self.steps for s in self.keep_steps), f"keep_steps must lie in [0, steps={self.steps}], got {self.keep_steps}"),
            (self.precision in PRECISIONS, f"precision must be fp32, bf16 or auto, got {self.precision!r}"),
            (re.fullmatch(r"auto|cpu|cuda(:\d+)?", self.device) is not None, f"device must be auto, cpu, cuda or cuda:N, got {self.device!r}"),
            (self.touch_hidden[-1] == self.latent_dim if self.touch_hidden else False,
             f"touch_hidden must end with latent_dim={self.latent_dim}, got {self.touch_hidden}"),
            (self.lr is None or (math.isfinite(self.lr) and self.lr > 0), f"lr must be a finite positive number, got {self.lr}"),
        ]
        checks += [(False, problem) for problem in config_problems(self.objective, self)]  # the objective's own
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"PretrainConfig: {msg}")

    @property
    def k(self) -> int:
        """Vision steps per sequence actually used (``vision_steps`` or T)."""
        return self.vision_steps or self.seq_len

    @property
    def learning_rate(self) -> float:
        """``lr`` or the paper's rate for the objective."""
        return float(self.lr) if self.lr is not None else learning_rate(self.objective)

    def to_dict(self) -> dict[str, Any]:
        """Primitive-only dict (tuples → lists), safe for ``weights_only`` checkpoints and JSON."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PretrainConfig:
        """Inverse of ``to_dict``; unknown keys are an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"PretrainConfig: unknown keys {unknown}; valid: {sorted(names)}")
        return cls(**dict(d))
