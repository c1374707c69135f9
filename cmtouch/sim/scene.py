"""Composes a scene: the palm-down hand, one object on its frame, a camera.

An object is named by a string key, ``"prop:<class id>"`` or
``"ycb:<object id or name>"`` (:func:`object_key`). Each key compiles to its
own :class:`mujoco.MjModel`: props and YCB objects differ in geometry and,
for soft props, in degrees of freedom. The object's frame is a static body
(``object``), so the object is fixed to it; :mod:`cmtouch.sim.env` moves and
turns that frame per episode by editing the model's ``body_pos`` and
``body_quat``.

World layout: the object's top sits at about z = 0 under the fingers'
workspace (the object frame is lowered by the object's height); the hand
hangs palm down above it with the fingers pointing along +x; the camera
looks from the side (−y) at the object's top, where the fingers touch it
(:data:`CAMERA_TARGET`), so the fingers close around the object in view instead of in front of it (a
front-left view from above was occluded by the flexing hand after ~1 s).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import mujoco
import numpy as np

from cmtouch.data.objects import ycb_object_id
from cmtouch.sim import props as props_lib
from cmtouch.sim.hand import HandMount, hand_spec

#: Control rate (Hz) and physics substeps per control step. 16 substeps of
#: 2.08 ms: the largest step at which no MuJoCo warning fired for any object.
CONTROL_HZ = 30.0
SUBSTEPS = 16
TIMESTEP = 1.0 / CONTROL_HZ / SUBSTEPS
OBJECT_BODY = "object"
CAMERA = "camera"
#: Camera position (m, world frame).
CAMERA_POS = (0.02, -0.24, 0.01)
#: The point the camera looks at (m, world frame): where the fingers meet the
#: object's top, which sits at z ≈ 0 for every object and pose. Aiming at the
#: object frame's origin (its base) put the hand out of view above tall YCB
#: objects (bleach, cracker box, mustard, pitcher, sugar box).
CAMERA_TARGET = (0.02, 0.0, -0.02)
CAMERA_TARGET_BODY = "camera_target"
IMAGE_SIZE = 64


@dataclass
class Scene:
    """A compiled scene and what the environment needs to know about it.

    Attributes:
      key: the object key (``"prop:7"``, ``"ycb:4"``).
      dataset: ``"props"`` or ``"ycb"``.
      class_id: the object's class id within its dataset.
      model: the compiled model.
      object_geoms: geom ids belonging to the object.
      object_flexes: flex ids belonging to the object (soft props).
      height: the object's top above its frame in the upright pose (metres).
    """

    key: str
    dataset: str
    class_id: int
    model: mujoco.MjModel
    object_geoms: np.ndarray
    object_flexes: np.ndarray
    height: float
    extra: dict = field(default_factory=dict)


def object_key(dataset: str, obj: int | str) -> str:
    """Normalises an object reference to its key.

    Args:
      dataset: ``"props"`` or ``"ycb"``.
      obj: a class id, or (YCB) an object name.

    Returns:
      ``"prop:<id>"`` or ``"ycb:<id>"``.

    Raises:
      ValueError: on an unknown dataset or object.
    """
    if dataset == "props":
        return f"prop:{props_lib.prop(int(obj)).class_id}"
    if dataset == "ycb":
        return f"ycb:{ycb_object_id(obj)}"
    raise ValueError(f"unknown dataset {dataset!r}; valid: props, ycb")


def parse_key(key: str) -> tuple[str, int]:
    """Splits an object key into (dataset, class id)."""
    kind, _, value = key.partition(":")
    if kind == "prop":
        return "props", props_lib.prop(int(value)).class_id
    if kind == "ycb":
        return "ycb", ycb_object_id(value if not value.isdigit() else int(value))
    raise ValueError(f"unknown object key {key!r}; expected 'prop:<id>' or 'ycb:<id or name>'")


def build_scene(key: str | None, mount: HandMount = HandMount()) -> Scene:
    """Builds and compiles the scene for one object.

    Args:
      key: an object key, or ``None`` for the hand alone (tests, free-space
        velocity tracking).
      mount: the hand's mount.

    Returns:
      The compiled :class:`Scene`.
    """
    spec = hand_spec(TIMESTEP, mount)
    world = spec.worldbody
    light = world.add_light()
    light.name = "key_light"
    light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    light.pos, light.dir = (0.0, 0.0, 1.0), (0.2, 0.3, -1.0)
    light.castshadow = False
    light.diffuse, light.ambient, light.specular = (0.7, 0.7, 0.7), (0.35, 0.35, 0.35), (0.1, 0.1, 0.1)
    # A visual-only floor for context in the camera image (no collisions).
    tex = spec.add_texture()
    tex.name, tex.type = "cmtouch_floor_tex", mujoco.mjtTexture.mjTEXTURE_2D
    tex.builtin, tex.width, tex.height = mujoco.mjtBuiltin.mjBUILTIN_CHECKER, 64, 64
    tex.rgb1, tex.rgb2 = (0.55, 0.55, 0.52), (0.45, 0.45, 0.42)
    mat = spec.add_material()
    mat.name = "cmtouch_floor_mat"
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "cmtouch_floor_tex"
    mat.texrepeat = (8, 8)
    floor = world.add_geom()
    floor.name, floor.type, floor.size = "cmtouch_floor", mujoco.mjtGeom.mjGEOM_PLANE, (1.0, 1.0, 0.05)
    floor.pos, floor.material = (0.0, 0.0, -0.25), "cmtouch_floor_mat"
    floor.contype = floor.conaffinity = 0
    body = world.add_body()
    body.name = OBJECT_BODY
    target = world.add_body()  # static, empty: only the camera's aim point
    target.name, target.pos = CAMERA_TARGET_BODY, CAMERA_TARGET
    cam = world.add_camera()
    cam.name = CAMERA
    cam.pos = CAMERA_POS
    cam.mode = mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY
    cam.targetbody = CAMERA_TARGET_BODY
    cam.fovy = 45.0
    dataset, class_id, height = "none", -1, 0.0
    if key is not None:
        dataset, class_id = parse_key(key)
        if dataset == "props":
            p = props_lib.prop(class_id)
            props_lib.attach_prop(spec, body, p)
            height = p.height
        else:
            from cmtouch.sim import ycb

            ycb.attach_ycb(spec, body, class_id)
            height = object_top("ycb", class_id, -1)
    model = spec.compile()
    obj_id = model.body(OBJECT_BODY).id
    in_object = _subtree_mask(model, obj_id)
    geoms = np.flatnonzero(in_object[model.geom_bodyid])
    flexes = np.array(
        [f for f in range(model.nflex)
         if mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_FLEX, f).startswith("object/")],
        dtype=int,
    )
    return Scene(key or "none", dataset, class_id, model, geoms, flexes, height)


@cache
def object_top(dataset: str, class_id: int, pose_id: int = -1) -> float:
    """Height (m) of an object's highest point above its frame's origin.

    Args:
      dataset: ``"props"`` or ``"ycb"``.
      class_id: the object's class id.
      pose_id: YCB pose id (−1: upright, the canonical frame); props ignore it.

    Returns:
      The height; the environment lowers the frame by it so that every
      object's top is at the same place under the fingers.
    """
    if dataset == "props":
        return props_lib.prop(class_id).height
    from cmtouch.sim import ycb

    vertices = np.asarray(ycb.load_scan(class_id).vertices)
    rotation = np.eye(3) if pose_id < 0 else ycb.pose_matrix(pose_id)
    return float((vertices @ rotation.T)[:, 2].max())


def _subtree_mask(model: mujoco.MjModel, root: int) -> np.ndarray:
    mask = np.zeros(model.nbody, dtype=bool)
    for b in range(model.nbody):
        a = b
        while a > 0 and a != root:
            a = model.body_parentid[a]
        mask[b] = a == root
    return mask
