"""The ten YCB objects of the simulated touch task: ids, meshes, collision parts, poses.

The scans, in an upright canonical frame, are in :mod:`cmtouch.sim.ycb_scan`
(names and masses too), their convex collision parts (CoACD, cached on disk)
in :mod:`cmtouch.sim.ycb_parts`; this module poses an object and attaches it
to a MuJoCo scene, and holds the names of all three.

Poses (SPEC §7): orientation = R_z(rotation) · R_x(tilt) applied to the
upright frame; pose id = rotation index × 5 + tilt index with rotations
[-150, -120, ..., 150, 180] degrees and tilts [-30, -15, 0, 15, 30] degrees.

The checks of how closely the parts follow the scans (measured in docs/ycb.md)
are in :mod:`cmtouch.sim.ycb_fidelity`.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from cmtouch.data.objects import pose_angles
from cmtouch.sim.ycb_parts import (
    COACD_OVERRIDES,
    DEFAULT_COACD,
    HULL_MAX_VERTICES,
    HULL_TOLERANCE,
    SHIPPED_PARTS,
    CoacdParams,
    CollisionParts,
    cache_dir,
    coacd_params,
    collision_parts,
    make_parts,
    simplify_hull,
)
from cmtouch.sim.ycb_scan import (
    YCB_FILE_NAMES,
    YCB_MASS_KG,
    YcbScan,
    load_scan,
    scan_path,
    ycb_file_name,
    ycb_mass,
    ycb_name,
)

__all__ = [
    "COACD_OVERRIDES", "COLLISION_CONDIM", "COLLISION_FRICTION", "COLLISION_GROUP", "DEFAULT_COACD", "DEFAULT_RGBA",
    "HULL_MAX_VERTICES", "HULL_TOLERANCE", "SHIPPED_PARTS", "VISUAL_GROUP", "YCB_FILE_NAMES", "YCB_MASS_KG",
    "CoacdParams", "CollisionParts", "YcbScan", "attach_ycb", "cache_dir", "coacd_params", "collision_parts",
    "load_scan", "make_parts", "pose_lift", "pose_matrix", "pose_quat", "scan_path", "simplify_hull",
    "ycb_file_name", "ycb_mass", "ycb_name",
]

# --------------------------------------------------------------------------
# Poses.
# --------------------------------------------------------------------------

def pose_matrix(pose_id: int) -> np.ndarray:
    """Returns the 3×3 rotation R_z(rotation) · R_x(tilt) of a pose."""
    rot, tilt = (np.deg2rad(a) for a in pose_angles(pose_id))
    cz, sz, cx, sx = np.cos(rot), np.sin(rot), np.cos(tilt), np.sin(tilt)
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return rz @ rx


def pose_quat(pose_id: int) -> np.ndarray:
    """Returns the unit quaternion (w, x, y, z; MuJoCo's convention) of a pose."""
    rot, tilt = (np.deg2rad(a) for a in pose_angles(pose_id))
    qz = np.array([np.cos(rot / 2), 0.0, 0.0, np.sin(rot / 2)])
    qx = np.array([np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0])
    quat = np.empty(4)
    mujoco.mju_mulQuat(quat, qz, qx)
    return quat


@functools.cache
def _scan_hull_points(name: str) -> np.ndarray:
    vertices = load_scan(name).vertices
    return vertices[ConvexHull(vertices).vertices]


def pose_lift(name_or_id: str | int, pose_id: int) -> float:
    """Returns the z offset that puts a posed object's lowest point at z = 0.

    The scene places the object's frame at table level and adds this lift, so
    a tilted object rests on the table instead of sinking into it. Computed
    on the scan (the parts deviate by a few mm, see docs/ycb.md).

    Args:
      name_or_id: any name or id accepted by `ycb_object_id`.
      pose_id: 0..59.

    Returns:
      The lift in metres (0 for untilted poses, since the canonical frame
      already has its lowest point at z = 0).
    """
    rotation = pose_matrix(pose_id)
    points = _scan_hull_points(ycb_name(name_or_id))
    return float(-(points @ rotation.T)[:, 2].min())


# --------------------------------------------------------------------------
# MjSpec.
# --------------------------------------------------------------------------

# Rubber fingertips on cardboard/plastic: a high sliding friction keeps
# grasps from slipping; torsional/rolling as MuJoCo's defaults.
COLLISION_FRICTION: tuple[float, float, float] = (1.0, 0.005, 0.0001)
COLLISION_CONDIM = 3
VISUAL_GROUP = 2
COLLISION_GROUP = 3
DEFAULT_RGBA: tuple[float, float, float, float] = (0.75, 0.6, 0.45, 1.0)


def _unique_name(spec: mujoco.MjSpec, base: str) -> str:
    taken = {m.name for m in spec.meshes} | {g.name for g in spec.geoms}
    if base not in taken:
        return base
    k = 1
    while f"{base}_{k}" in taken:
        k += 1
    return f"{base}_{k}"


def _part_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    tri = vertices[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def attach_ycb(
    spec: mujoco.MjSpec,
    body: mujoco.MjsBody,
    name_or_id: str | int,
    *,
    rgba: Sequence[float] | None = None,
    friction: Sequence[float] = COLLISION_FRICTION,
    condim: int = COLLISION_CONDIM,
    directory: Path | str | None = None,
) -> list[str]:
    """Adds a YCB object's visual mesh and convex collision parts to `body`.

    The object is rigidly fixed to `body`'s frame (no joint), in the canonical
    frame: the caller poses `body` (e.g. `quat=pose_quat(i)` and
    `pos=(x, y, table_z + pose_lift(name, i))`).

    The visual geom does not collide (contype = conaffinity = 0, group 2) and
    has no mass; the collision geoms (group 3) carry the object's real mass,
    split in proportion to the parts' volumes.

    Args:
      spec: the spec that receives the mesh assets.
      body: the body the geoms are added to (usually static).
      name_or_id: any name or id accepted by `ycb_object_id`.
      rgba: colour of the visual geom (default `DEFAULT_RGBA`).
      friction: sliding, torsional, rolling friction of the collision geoms.
      condim: contact dimensionality of the collision geoms (1, 3, 4 or 6).
      directory: collision-part cache directory (default `cache_dir()`).

    Returns:
      The names of the added geoms: the visual geom first, then the parts.

    Raises:
      ValueError: on a bad rgba, friction or condim.
    """
    if condim not in (1, 3, 4, 6):
        raise ValueError(f"condim must be 1, 3, 4 or 6, got {condim}")
    rgba = DEFAULT_RGBA if rgba is None else tuple(float(c) for c in rgba)
    if len(rgba) != 4:
        raise ValueError(f"rgba needs 4 numbers, got {rgba}")
    friction = tuple(float(f) for f in friction)
    if len(friction) != 3 or min(friction) < 0:
        raise ValueError(f"friction needs 3 non-negative numbers, got {friction}")
    scan = load_scan(name_or_id)
    parts = collision_parts(scan.name, directory=directory)
    mass = YCB_MASS_KG[scan.name]
    volumes = np.array([_part_volume(v, f) for v, f in zip(parts.vertices, parts.faces)])
    base = f"ycb_{scan.name}"

    names: list[str] = []
    mesh_name = _unique_name(spec, f"{base}_visual")
    visual = spec.add_mesh(name=mesh_name)
    visual.uservert = scan.vertices.ravel().tolist()
    visual.userface = scan.faces.ravel().tolist()
    # Some scans are not watertight; the visual geom has no mass anyway.
    visual.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    geom = body.add_geom(
        name=mesh_name,
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=mesh_name,
        contype=0,
        conaffinity=0,
        group=VISUAL_GROUP,
        rgba=list(rgba),
        mass=0.0,
    )
    names.append(geom.name)
    for i, (verts, faces) in enumerate(zip(parts.vertices, parts.faces)):
        part_name = _unique_name(spec, f"{base}_col{i:02d}")
        mesh = spec.add_mesh(name=part_name)
        mesh.uservert = verts.ravel().tolist()
        mesh.userface = faces.ravel().tolist()
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
        geom = body.add_geom(
            name=part_name,
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=part_name,
            group=COLLISION_GROUP,
            condim=condim,
            friction=list(friction),
            mass=float(mass * volumes[i] / volumes.sum()),
            rgba=[0.5, 0.5, 0.5, 0.3],
        )
        names.append(geom.name)
    return names
