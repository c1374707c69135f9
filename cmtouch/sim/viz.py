"""Pictures of the simulation: object gallery, film strips, touch and joint traces."""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

from cmtouch import display as _display

if _display.kernel() is None:  # scripts and workers render off-screen; a notebook keeps its inline backend
    matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cmtouch.files import save_figure  # noqa: E402,F401  (re-exported for notebooks)
from cmtouch.sim.env import HandPhysics  # noqa: E402
from cmtouch.sim.hand import FINGERS  # noqa: E402
from cmtouch.sim.scene import build_scene, object_top, parse_key  # noqa: E402

_display.setup()

UPRIGHT_POSE = 27  # YCB pose id of rotation 0°, tilt 0°


def render_object(key: str, size: int = 160, pose_id: int | None = None) -> np.ndarray:
    """Renders one object under the open hand from the study's camera.

    Args:
      key: object key (``"prop:3"``, ``"ycb:mug"``).
      size: image side in pixels.
      pose_id: YCB pose (default upright); ignored for props.

    Returns:
      uint8 [size, size, 3].
    """
    dataset, cid = parse_key(key)
    phys = HandPhysics(build_scene(key))
    pose = (UPRIGHT_POSE if pose_id is None else pose_id) if dataset == "ycb" else -1
    if dataset == "ycb":
        from cmtouch.sim import ycb

        quat = ycb.pose_quat(pose)
    else:
        quat = np.array([1.0, 0.0, 0.0, 0.0])
    phys.reset_with_object(np.array([0.0, 0.0, -object_top(dataset, cid, pose)]), quat)
    image = phys.render(size)
    phys.close()
    return image


def gallery(keys: Sequence[str], titles: Sequence[str] | None = None, size: int = 160, cols: int = 8) -> plt.Figure:
    """A grid of objects under the hand, one render per key (with progress bar)."""
    from tqdm.auto import tqdm  # at call time: the bar cmtouch.display chose for this kernel

    rows = int(np.ceil(len(keys) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 1.6, rows * 1.75), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for i, key in enumerate(tqdm(keys, desc="gallery", leave=False)):
        ax = axes.flat[i]
        ax.imshow(render_object(key, size))
        ax.set_title(titles[i] if titles else key, fontsize=7)
    fig.tight_layout()
    return fig


def film_strip(frames: np.ndarray, every: int = 20, label: str = "t") -> plt.Figure:
    """One row of frames taken every ``every`` steps."""
    idx = list(range(0, len(frames), every))
    fig, axes = plt.subplots(1, len(idx), figsize=(1.4 * len(idx), 1.6), squeeze=False)
    for ax, t in zip(axes[0], idx):
        ax.imshow(frames[t])
        ax.set_title(f"{label}={t}", fontsize=7)
        ax.axis("off")
    fig.tight_layout()
    return fig


def touch_traces(touch: np.ndarray, hz: float = 30.0) -> plt.Figure:
    """Per-fingertip touch over an episode: normal and the two tangential channels.

    Args:
      touch: [T, 15] reduced touch (``shadowhand_motor/spatial_touch``).
      hz: control rate, for the time axis.
    """
    t = np.arange(len(touch)) / hz
    touch = np.asarray(touch).reshape(len(touch), len(FINGERS), 3)
    fig, axes = plt.subplots(len(FINGERS), 1, figsize=(7, 6), sharex=True)
    for f, ax in enumerate(axes):
        for c, (name, style) in enumerate(zip(("normal", "tangential 1", "tangential 2"), ("-", "--", ":"))):
            ax.plot(t, touch[:, f, c], style, label=name, lw=1.2)
        ax.set_ylabel(f"{FINGERS[f]} (N)", fontsize=8)
    axes[0].legend(fontsize=7, ncol=3, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("fingertip touch (|force| summed over the 4×4 taxels)", fontsize=9)
    fig.tight_layout()
    return fig


def joint_traces(positions: np.ndarray, names: Sequence[str], hz: float = 30.0) -> plt.Figure:
    """Joint angles over an episode, grouped by finger."""
    t = np.arange(len(positions)) / hz
    groups = {"wrist": "WR", "first": "FF", "middle": "MF", "ring": "RF", "little": "LF", "thumb": "TH"}
    fig, axes = plt.subplots(2, 3, figsize=(10, 4.5), sharex=True)
    for ax, (title, prefix) in zip(axes.flat, groups.items()):
        for j, name in enumerate(names):
            short = name.split(":")[-1]
            if short.startswith(prefix):
                ax.plot(t, positions[:, j], label=short, lw=1.1)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=6)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].set_ylabel("angle (rad)")
    fig.tight_layout()
    return fig
