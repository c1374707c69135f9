"""Synthetic paired vision/touch episodes for tests and development.

A coloured blob moves smoothly over a 64×64 frame; its position drives the
"touch" channels (five fixed fingertips sense a bump that grows as the blob
comes near), the joint positions are smooth functions of the position and
the joint velocities their finite differences. Vision and touch therefore
share a latent (the blob's trajectory), so every cross-modal objective has
something to learn. Class (``object_id``) sets the blob's size and colour.
The hand also "closes" over the episode: a progress signal t/T brightens
the blob and drives the joints, as a real grasp progresses in both
modalities, so temporal distance is observable (CMDC, CPC). The output
follows the project's episode contract.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cmtouch.data import schema
from cmtouch.seeding import derive_rng

_FINGERTIPS = np.array([[16, 16], [16, 48], [32, 32], [48, 16], [48, 48]], dtype=np.float64)


def synthetic_paired_episodes(
    n: int,
    T: int,
    seed: int,
    num_classes: int = 4,
    image_size: int = 64,
) -> list[dict[str, np.ndarray | int]]:
    """Makes ``n`` deterministic paired episodes.

    Args:
      n: number of episodes.
      T: steps per episode.
      seed: root seed; episode i uses ``derive_rng(seed, i, form="flat")`` so the first
        episodes do not depend on ``n``.
      num_classes: object ids are ``i % num_classes``.
      image_size: frame side (64 for the real encoders).

    Returns:
      List of episode dicts with the official keys ("camera" uint8
      [T, S, S, 3], joints_pos/vel float32 [T, 24], spatial_touch float32
      [T, 15], actions float32 [T, 20], "object_id" int, "orientation_id" -1).
    """
    if n < 0 or T < 1 or num_classes < 1:
        raise ValueError(f"synthetic_paired_episodes: need n >= 0, T >= 1, num_classes >= 1 (got {n}, {T}, {num_classes})")
    s = float(image_size)
    tips = _FINGERTIPS * (s / 64.0)
    yy, xx = np.mgrid[0:image_size, 0:image_size].astype(np.float64)
    episodes: list[dict[str, np.ndarray | int]] = []
    for i in range(n):
        rng = derive_rng(seed, i, form="flat")
        cls = i % num_classes
        t = np.arange(T, dtype=np.float64)
        freq = rng.uniform(0.03, 0.12, size=2)
        phase = rng.uniform(0, 2 * np.pi, size=2)
        # blob centre: smooth Lissajous-like path inside the frame
        pos = s / 2 + (0.3 * s) * np.sin(freq[None] * t[:, None] + phase[None])  # [T, 2] (row, col)
        radius = (0.08 + 0.04 * (cls % 4)) * s
        colour = np.array([(cls * 67) % 256, (cls * 131 + 80) % 256, 200], dtype=np.float64)
        d2 = (yy[None] - pos[:, 0, None, None]) ** 2 + (xx[None] - pos[:, 1, None, None]) ** 2
        mask = np.exp(-d2 / (2 * radius**2))[..., None]  # [T, S, S, 1]
        background = 30.0
        progress = (t / max(T - 1, 1))[:, None, None, None]  # [T, 1, 1, 1] in [0, 1]
        camera = background + mask * (colour * (0.35 + 0.65 * progress) - background)
        camera = np.clip(camera + rng.normal(0, 3, camera.shape), 0, 255).astype(np.uint8)

        dist = np.linalg.norm(pos[:, None, :] - tips[None], axis=-1)  # [T, 5]
        press = np.exp(-((dist / (radius + 6.0)) ** 2))  # contact strength per fingertip
        normal = press * (1.0 + 0.5 * cls / max(num_classes - 1, 1))
        tangential = press[..., None] * (pos[:, None, :] - tips[None]) / (radius + 6.0)
        touch = np.concatenate([normal[..., None], np.abs(tangential)], axis=-1).reshape(T, 15)
        touch += np.abs(rng.normal(0, 0.01, touch.shape))

        mixing = rng.normal(0, 1, size=(5, 24))
        feats = np.stack([np.sin(pos[:, 0] / s * 3), np.cos(pos[:, 1] / s * 3), pos[:, 0] / s, pos[:, 1] / s,
                          2.0 * t / max(T - 1, 1)], axis=1)
        joints_pos = feats @ mixing + rng.normal(0, 0.01, (T, 24))
        joints_vel = np.diff(joints_pos, axis=0, prepend=joints_pos[:1]) * 30.0
        actions = rng.uniform(-1, 1, size=(T, 20))
        episodes.append(
            {
                schema.CAMERA: camera,
                schema.JOINTS_POS: joints_pos.astype(np.float32),
                schema.JOINTS_VEL: joints_vel.astype(np.float32),
                schema.SPATIAL_TOUCH: touch.astype(np.float32),
                schema.ACTIONS: actions.astype(np.float32),
                schema.OBJECT_ID: int(cls),
                schema.ORIENTATION_ID: -1,
                schema.EPISODE_INDEX: int(i),
            }
        )
    return episodes


def random_episode(
    seed: int = 0,
    length: int = 8,
    *,
    object_id: int = 0,
    orientation_id: int | None = None,
    extras: bool = False,
    episode_index: int | None = None,
) -> dict[str, Any]:
    """A random episode that satisfies the contract (for tests and examples).

    Args:
      seed: numpy seed; same seed → same episode.
      length: T.
      object_id: the class id.
      orientation_id: the YCB pose id, or None (props: key absent).
      extras: add ``spatial_touch_grid`` and ``contacts``.
      episode_index: add ``episode_index`` when not None.

    Returns:
      The episode dict.
    """
    rng = np.random.default_rng(seed)
    ep: dict[str, Any] = {schema.CAMERA: rng.integers(0, 256, (length, *schema.CAMERA_SHAPE), dtype=np.uint8)}
    for key in schema.REQUIRED_ARRAYS + (schema.OPTIONAL_ARRAYS if extras else ()):
        spec = schema.ARRAY_SPECS[key]
        if spec.dtype == np.uint8:
            ep[key] = rng.integers(0, 2, (length, spec.dim), dtype=np.uint8)
        else:
            ep[key] = rng.standard_normal((length, spec.dim)).astype(np.float32)
    ep[schema.OBJECT_ID] = int(object_id)
    if orientation_id is not None:
        ep[schema.ORIENTATION_ID] = int(orientation_id)
    if episode_index is not None:
        ep[schema.EPISODE_INDEX] = int(episode_index)
    return ep
