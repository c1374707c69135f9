"""Controlled fingertip presses, for tests, notebooks and calibration.

:func:`press_fingertip` places an object under one fingertip of the
straight, palm-down hand and flexes that finger's knuckle into it, so the
sensor, softness and contact models can be checked against known geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cmtouch.sim.env import HandPhysics
from cmtouch.sim.hand import FINGERS, distal_geom
from cmtouch.sim.scene import build_scene


@dataclass
class PressResult:
    """What a press measured.

    Attributes:
      grid: [5,4,4,3] taxel forces at the end of the press.
      contacts: [5] object-contact flags.
      indentation: how far (m) the object's surface was pushed in under the
        fingertip: the deepest contact penetration plus the largest
        displacement of the object's flex vertices from rest (zero for a
        rigid prop, whose only give is the contact model's penetration).
      force: normal force (N) read by the pressing fingertip.
    """

    grid: np.ndarray
    contacts: np.ndarray
    indentation: float
    force: float


def press_fingertip(key: str, finger: str = "mf", offset: tuple[float, float] = (0.0, 0.0),
                    knuckle_angle: float = 0.25, steps: int = 45, gap: float = 0.002) -> PressResult:
    """Presses one fingertip down onto an object's top.

    Args:
      key: object key (``"prop:<id>"`` …); the object's top must be flat
        or convex under the fingertip.
      finger: which fingertip presses (the others stay straight, above).
      offset: (along the finger, across the finger) shift (m) of the object
        from under the pad's centre, to press different spots of the pad.
      knuckle_angle: final flexion (rad) of the finger's knuckle (J2; the
        thumb uses THJ3).
      steps: control steps of the press.
      gap: initial clearance (m) between the pad and the object's top.

    Returns:
      A :class:`PressResult`.
    """
    scene = build_scene(key)
    phys = HandPhysics(scene)
    m, d = phys.model, phys.data
    # Start far away to read the free hand's pose, then place the object.
    phys.reset_with_object(np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    for _ in range(20):  # let the fingers settle under gravity
        phys.step_velocity(np.zeros(m.nu))
    g = m.geom(distal_geom(finger)).id
    centre = d.geom_xpos[g].copy()
    axis = d.geom_xmat[g].reshape(3, 3)[:, 2]  # the capsule's axis (along the finger)
    across = np.cross(axis, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    radius = m.geom_size[g, 0]
    lowest = centre[2] - radius
    xy = centre[:2] + 0.004 * axis[:2] + offset[0] * axis[:2] + offset[1] * across[:2]
    top = lowest - gap
    frame = np.array([xy[0], xy[1], top - scene.height])
    phys.place_object(frame)
    rest = d.flexvert_xpos.copy()
    joint = "THJ3" if finger == "th" else f"{finger.upper()}J2"
    a = phys.actuator_names.index(f"robot0:A_{joint}")
    start = phys.target[a]
    for t in range(steps):
        v = np.zeros(m.nu)
        v[a] = (knuckle_angle - start) / (steps * 0.5) * 30.0 if t < steps // 2 else 0.0
        phys.step_velocity(v)
    grid, contacts = phys.touch_grid()
    mine = [k for k in range(d.ncon) if g in d.contact.geom[k]]
    penetration = max([0.0] + [-float(d.contact.dist[k]) for k in mine])
    deformation = float(np.linalg.norm(d.flexvert_xpos - rest, axis=1).max()) if rest.size else 0.0
    force = float(grid[FINGERS.index(finger), ..., 0].sum())
    return PressResult(grid, contacts, penetration + deformation, force)


__all__ = ["press_fingertip", "PressResult", "FINGERS"]
