"""The 48 props: 4 shapes × 6 sizes × {rigid, soft}, and their class ids.

Class id (defined once, here): ``class_id = (shape * 6 + size) * 2 + soft``

  * ``shape``: 0 cube, 1 sphere, 2 cylinder, 3 ellipsoid;
  * ``size``: index into :data:`SIZES` = 0.030 … 0.055 m;
  * ``soft``: 0 rigid, 1 soft (deformable).

So ids 0..11 are cubes (0 = rigid 3 cm cube, 1 = soft 3 cm cube, …), 12..23
spheres, 24..35 cylinders, 36..47 ellipsoids. The authors' function is not
published (SPEC §2); the paper's Set1/Set2 lists are applied to these ids.

The size ``s`` sets (SPEC: "a height and/or a radius"; values in metres):
  * cube: edge length ``s``;
  * sphere: diameter ``s``;
  * cylinder: diameter ``s`` and height ``s`` (axis vertical);
  * ellipsoid: diameters ``s × 0.7 s × 0.5 s`` (x × y × z).

Every prop is modelled with its bottom centre at its frame's origin.

Soft props are MuJoCo ``flexcomp`` (``dim="3"``) volumes with the
``trilinear`` dof model — 8 nodes at the bounding box's corners, whose
motion interpolates the whole mesh — and the bottom four nodes pinned to the
frame, so the prop stays fixed to its frame while its top and sides give way.
Measured on this machine (docs/deviations.md): trilinear costs ~1.5× a rigid
prop per substep and indents 2–4 mm under a ~1.5 N press with Young's modulus
1–3·10⁴ Pa; ``quadratic`` and ``full`` went unstable at the control timestep
and cost 5–10×. The paper's soft props were capsule composites, a mechanism
MuJoCo 4 no longer has.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np

SHAPES: tuple[str, ...] = ("cube", "sphere", "cylinder", "ellipsoid")
SIZES: tuple[float, ...] = (0.030, 0.035, 0.040, 0.045, 0.050, 0.055)
NUM_PROPS = len(SHAPES) * len(SIZES) * 2
ELLIPSOID_RATIOS = (1.0, 0.7, 0.5)

#: Soft material: Young's modulus (Pa), Poisson ratio, damping. Chosen by
#: measurement so a fingertip press indents every soft prop by ≥ 2 mm.
SOFT_YOUNG = 1.2e4
SOFT_POISSON = 0.3
SOFT_DAMPING = 0.002
SOFT_MASS = 0.05
PROP_FRICTION = (1.0, 0.005, 0.0001)
PROP_RGBA_RIGID = (0.25, 0.45, 0.85, 1.0)
PROP_RGBA_SOFT = (0.9, 0.35, 0.3, 1.0)


@dataclass(frozen=True)
class Prop:
    """One prop class.

    Attributes:
      class_id: 0..47, see the module docstring.
      shape: one of :data:`SHAPES`.
      size_index: index into :data:`SIZES`.
      soft: whether the prop deforms.
    """

    class_id: int
    shape: str
    size_index: int
    soft: bool

    @property
    def size(self) -> float:
        """The size parameter ``s`` in metres."""
        return SIZES[self.size_index]

    @property
    def extents(self) -> np.ndarray:
        """Full extents (x, y, z) of the prop's bounding box, metres."""
        s = self.size
        if self.shape == "ellipsoid":
            return np.array([s * r for r in ELLIPSOID_RATIOS])
        return np.array([s, s, s])

    @property
    def height(self) -> float:
        """Height of the prop's top above its frame (metres)."""
        return float(self.extents[2])

    @property
    def name(self) -> str:
        """A readable name, e.g. ``soft_cube_30mm``."""
        return f"{'soft' if self.soft else 'rigid'}_{self.shape}_{round(self.size * 1000)}mm"


def class_id(shape: str | int, size_index: int, soft: bool) -> int:
    """The class id of a prop.

    Args:
      shape: a name in :data:`SHAPES` or its index.
      size_index: 0..5, index into :data:`SIZES`.
      soft: True for the deformable version.

    Returns:
      The class id in 0..47.

    Raises:
      ValueError: on an unknown shape or size index.
    """
    s = SHAPES.index(shape) if isinstance(shape, str) and shape in SHAPES else shape
    if not isinstance(s, int) or not 0 <= s < len(SHAPES):
        raise ValueError(f"unknown prop shape {shape!r}; valid: {', '.join(SHAPES)}")
    if not 0 <= int(size_index) < len(SIZES):
        raise ValueError(f"prop size index {size_index} out of range 0..{len(SIZES) - 1}")
    return (s * len(SIZES) + int(size_index)) * 2 + int(bool(soft))


def prop(class_id_: int) -> Prop:
    """The prop of a class id (inverse of :func:`class_id`).

    Raises:
      ValueError: if the id is outside 0..47.
    """
    if not isinstance(class_id_, (int, np.integer)) or not 0 <= int(class_id_) < NUM_PROPS:
        raise ValueError(f"prop class id {class_id_!r} out of range 0..{NUM_PROPS - 1}")
    c = int(class_id_)
    soft = bool(c % 2)
    shape, size_index = divmod(c // 2, len(SIZES))
    return Prop(c, SHAPES[shape], size_index, soft)


def all_props() -> list[Prop]:
    """All 48 props in class-id order."""
    return [prop(c) for c in range(NUM_PROPS)]


def attach_prop(spec: mujoco.MjSpec, body: mujoco.MjsBody, p: Prop) -> None:
    """Adds a prop's geometry to a static body of a spec.

    Args:
      spec: the scene spec (soft props add a flex to it).
      body: the object's frame body; the prop's bottom centre is its origin.
      p: the prop.
    """
    half = p.extents / 2.0
    if not p.soft:
        geom = body.add_geom()
        geom.name = "object/geom"
        geom.rgba = PROP_RGBA_RIGID
        geom.friction = PROP_FRICTION
        geom.condim = 3
        geom.contype, geom.conaffinity = 0, 1
        geom.pos = (0.0, 0.0, half[2])
        if p.shape == "cube":
            geom.type, geom.size = mujoco.mjtGeom.mjGEOM_BOX, half
        elif p.shape == "sphere":
            geom.type, geom.size = mujoco.mjtGeom.mjGEOM_SPHERE, (half[0], 0, 0)
        elif p.shape == "cylinder":
            geom.type, geom.size = mujoco.mjtGeom.mjGEOM_CYLINDER, (half[0], half[2], 0)
        else:
            geom.type, geom.size = mujoco.mjtGeom.mjGEOM_ELLIPSOID, half
        return
    count = _soft_count(p.shape)
    spacing = p.extents / (np.array(count) - 1)
    flex_type = {"cube": "box", "sphere": "ellipsoid", "cylinder": "cylinder", "ellipsoid": "ellipsoid"}[p.shape]
    pins = "".join(f'<pin id="{i}"/>' for i in _bottom_nodes(flex_type, count, tuple(spacing)))
    child = mujoco.MjSpec.from_string(
        _flex_xml(flex_type, count, spacing, pins, pos=(0.0, 0.0, half[2]))
    )
    frame = body.add_frame()
    spec.attach(child, frame=frame, prefix="object/")


def _soft_count(shape: str) -> tuple[int, int, int]:
    # Grid resolution of the flex's surface mesh: fine enough for smooth
    # contact on curved props, coarse enough to keep collisions cheap.
    return {"cube": (4, 4, 4), "sphere": (6, 6, 6), "cylinder": (6, 6, 4), "ellipsoid": (6, 6, 5)}[shape]


def _flex_xml(flex_type: str, count, spacing, pins: str, pos=(0.0, 0.0, 0.0)) -> str:
    c = " ".join(str(int(v)) for v in count)
    s = " ".join(f"{v:.6g}" for v in spacing)
    p = " ".join(f"{v:.6g}" for v in pos)
    r, g, b, a = PROP_RGBA_SOFT
    return f"""<mujoco><worldbody><body name="soft_root" pos="{p}">
  <flexcomp name="soft" type="{flex_type}" count="{c}" spacing="{s}" dim="3" dof="trilinear"
            radius="0.0005" mass="{SOFT_MASS}" rgba="{r} {g} {b} {a}">
    <elasticity young="{SOFT_YOUNG}" poisson="{SOFT_POISSON}" damping="{SOFT_DAMPING}"/>
    <contact condim="3" solref="0.005 1" selfcollide="none" contype="0" conaffinity="1"
             friction="{PROP_FRICTION[0]} {PROP_FRICTION[1]} {PROP_FRICTION[2]}"/>
    {pins}
  </flexcomp></body></worldbody></mujoco>"""


@cache
def _bottom_nodes(flex_type: str, count: tuple[int, int, int], spacing: tuple[float, ...]) -> tuple[int, ...]:
    """Indices of the trilinear nodes on the prop's bottom face.

    The node order is MuJoCo's; rather than assume it, compile the bare flex
    once and read the node bodies' heights.
    """
    model = mujoco.MjModel.from_xml_string(_flex_xml(flex_type, count, np.array(spacing), ""))
    z = model.flex_node0[:, 2]  # the nodes' rest positions, in MuJoCo's node order
    bottom = tuple(int(k) for k in np.flatnonzero(z <= z.min() + 1e-9))
    if len(bottom) != 4:
        raise RuntimeError(f"expected 4 bottom nodes in a trilinear flex, found {len(bottom)}")
    return bottom
