"""The Shadow Dexterous Hand, loaded from gymnasium-robotics' installed assets.

The MJCF and meshes are read from the installed ``gymnasium_robotics`` package
(never copied into this repository): a small wrapper document ``<include>``s
the package's ``shared.xml``, ``shared_asset.xml`` and ``robot.xml``, and the
result is edited through :class:`mujoco.MjSpec` — mounted palm down, shadows
off, the forearm's visual mesh hidden from the camera (it is out of view and
costs ~2 ms a frame on llvmpipe).

The model has 24 joints and 20 position actuators; each finger's distal (J0)
and middle (J1) joints are coupled by the package's tendons. Velocity control
(the paper's) is built on those servos in :mod:`cmtouch.sim.env`.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

#: Finger prefixes in the order of every per-fingertip array: first, middle,
#: ring, little finger, thumb.
FINGERS: tuple[str, ...] = ("ff", "mf", "rf", "lf", "th")
NUM_FINGERS = len(FINGERS)
NUM_JOINTS = 24
NUM_ACTUATORS = 20
MOUNT_BODY = "robot0:hand mount"


def distal_body(finger: str) -> str:
    """Name of a finger's distal (fingertip) body."""
    return f"robot0:{finger}distal"


def distal_geom(finger: str) -> str:
    """Name of a finger's distal collision capsule."""
    return f"robot0:C_{finger}distal"


def touch_site(finger: str) -> str:
    """Name of the package's touch-pad site on a fingertip."""
    return f"robot0:Tch_{finger}tip"


def asset_dir() -> Path:
    """Returns gymnasium-robotics' ``envs/assets`` folder without importing it.

    Importing ``gymnasium_robotics`` registers dozens of environments and
    prints deprecation notices; we only need its files.

    Raises:
      RuntimeError: if the package is not installed.
    """
    found = importlib.util.find_spec("gymnasium_robotics")
    if found is None or not found.submodule_search_locations:
        raise RuntimeError(
            "gymnasium-robotics is not installed: it provides the Shadow Hand model "
            "(pip install gymnasium-robotics, or `make install`)"
        )
    root = Path(list(found.submodule_search_locations)[0]) / "envs" / "assets"
    if not (root / "hand" / "robot.xml").is_file():
        raise RuntimeError(f"Shadow Hand MJCF not found under {root}/hand")
    return root


def palm_down_quat() -> np.ndarray:
    """Orientation of the hand mount that puts the palm facing world −z.

    In the hand's own frame the fingers extend along +z and the palm (the
    touch pads) faces −y. We map hand +z → world +x (fingers point forward)
    and hand +y → world +z (palm faces down).

    Returns:
      A unit quaternion (w, x, y, z).
    """
    # Columns: images of the hand's x, y, z axes in world coordinates.
    rot = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    return quat


@dataclass(frozen=True)
class HandMount:
    """Where the hand hangs over the object.

    Attributes:
      pos: world position of the package's mount body (metres). The default
        puts the fingertips' workspace over an object centred at the origin.
      quat: world orientation of the mount (w, x, y, z); default palm down.
    """

    pos: tuple[float, float, float] = (-0.38, -0.015, 0.05)
    quat: tuple[float, float, float, float] = tuple(palm_down_quat())


def hand_spec(timestep: float, mount: HandMount = HandMount()) -> mujoco.MjSpec:
    """Builds a spec holding only the hand, mounted palm down.

    Args:
      timestep: the physics timestep in seconds.
      mount: where and how the hand is mounted.

    Returns:
      An uncompiled :class:`mujoco.MjSpec`; callers add the object, sensors
      and camera, then compile.
    """
    root = asset_dir()
    xml = f"""<mujoco model="cmtouch">
  <compiler angle="radian" meshdir="{root}/stls/hand" texturedir="{root}/textures"/>
  <include file="{root}/hand/shared.xml"/>
  <asset><include file="{root}/hand/shared_asset.xml"/></asset>
  <worldbody><include file="{root}/hand/robot.xml"/></worldbody>
</mujoco>"""
    spec = mujoco.MjSpec.from_string(xml)
    spec.option.timestep = timestep
    # Flex elasticity is only integrated stably by the discrete-time
    # integrator in MuJoCo 4; rigid and soft scenes share it so that the
    # hand's dynamics do not differ between object classes.
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_DISCRETE
    spec.visual.quality.shadowsize = 0  # the package asks for 4096: ~70 ms a frame on llvmpipe
    body = spec.body(MOUNT_BODY)
    body.pos = np.asarray(mount.pos, dtype=float)
    body.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
    body.quat = np.asarray(mount.quat, dtype=float)
    # Hide the forearm's visual mesh (out of the camera's view anyway).
    spec.geom("robot0:V_forearm").group = 5
    return spec
