"""Convex collision parts of the YCB scans (CoACD), cached on disk.

MuJoCo collides convex meshes only, so each scan is decomposed into convex
parts with CoACD. The decomposition takes minutes, so it runs once per
(scan bytes, CoACD parameters, CoACD version) and is cached on disk under
`$CMTOUCH_CACHE/ycb/` (default `~/.cache/cmtouch/ycb/`); the package ships
the parts of the default parameters.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull

from cmtouch.files import atomic_write_npz
from cmtouch.sim.ycb_scan import SCAN_CLEANUP, YcbScan, load_scan, read_stl, scan_path, ycb_name


@dataclasses.dataclass(frozen=True)
class CoacdParams:
    """Parameters passed to `coacd.run_coacd` (see the CoACD README).

    `threshold` is CoACD's concavity bound, relative to the bounding-box
    diagonal. CoACD's own hull decimation (`decimate`) cuts box corners by
    up to 13 mm at 64 vertices, so it is off; `simplify_hull` bounds the
    vertex count instead, within a set tolerance.
    """

    threshold: float = 0.05
    max_convex_hull: int = -1
    preprocess_mode: str = "auto"
    preprocess_resolution: int = 50
    resolution: int = 2000
    mcts_nodes: int = 20
    mcts_iterations: int = 60
    mcts_max_depth: int = 3
    pca: bool = False
    merge: bool = True
    decimate: bool = False
    max_ch_vertex: int = 256
    extrude: bool = False
    extrude_margin: float = 0.01
    apx_mode: str = "ch"
    seed: int = 0

    def as_kwargs(self) -> dict[str, object]:
        """The parameters as keyword arguments of `coacd.run_coacd`."""
        return dataclasses.asdict(self)


DEFAULT_COACD = CoacdParams()
# Hull simplification after CoACD (see `simplify_hull`); part of the cache key.
HULL_MAX_VERTICES = 128
HULL_TOLERANCE = 0.5e-3  # metres
# Per-object overrides of DEFAULT_COACD (none needed: every object meets its
# bound with the default, see docs/ycb.md).
COACD_OVERRIDES: dict[str, CoacdParams] = {}


def coacd_params(name_or_id: str | int) -> CoacdParams:
    """Returns the CoACD parameters used for an object."""
    return COACD_OVERRIDES.get(ycb_name(name_or_id), DEFAULT_COACD)


def cache_dir() -> Path:
    """Returns the directory of the cached collision parts.

    `$CMTOUCH_CACHE/ycb` if the variable is set, else `~/.cache/cmtouch/ycb`.
    """
    root = os.environ.get("CMTOUCH_CACHE")
    base = Path(root).expanduser() if root else Path("~/.cache/cmtouch").expanduser()
    return base / "ycb"


#: Collision parts shipped with the package, under the same cache keys
#: (computed by `collision_parts` with the default parameters; a slow test
#: recomputes one object and checks it matches).
SHIPPED_PARTS = Path(__file__).parent / "assets" / "ycb_parts"

# Number of times this process has run CoACD (tests use it to prove cache hits).
COACD_CALLS = 0


@dataclasses.dataclass(frozen=True)
class CollisionParts:
    """Convex collision parts of one object, in the canonical frame.

    Attributes:
      name: short object name.
      vertices: one float64 [V_i, 3] array per part (metres).
      faces: one int32 [F_i, 3] array per part (outward-facing triangles).
      from_cache: whether the parts were read from the disk cache.
      coacd_seconds: wall time CoACD took when the parts were computed.
      path: the cache file.
    """

    name: str
    vertices: tuple[np.ndarray, ...]
    faces: tuple[np.ndarray, ...]
    from_cache: bool
    coacd_seconds: float
    path: Path

    @property
    def num_parts(self) -> int:
        """Number of convex parts."""
        return len(self.vertices)


def _cache_key(scan: YcbScan, params: CoacdParams) -> str:
    payload = json.dumps(
        {
            "scan_sha256": scan.sha256,
            "coacd": params.as_kwargs(),
            "coacd_version": importlib.metadata.version("coacd"),
            "cleanup": SCAN_CLEANUP,
            "hull": [HULL_MAX_VERTICES, HULL_TOLERANCE],
        },
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def _outward_hull(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convex hull of `vertices` with outward-oriented triangles (unused points dropped)."""
    hull = ConvexHull(vertices)
    used = np.unique(hull.simplices)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    faces = remap[hull.simplices]
    verts = vertices[used]
    # Qhull's simplices are unordered; orient each triangle along its facet normal.
    tri = verts[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", normal, hull.equations[:, :3]) < 0
    faces[flip] = faces[flip][:, ::-1]
    return verts.astype(np.float64), faces.astype(np.int32)


def simplify_hull(
    points: np.ndarray, max_vertices: int = HULL_MAX_VERTICES, tolerance: float = HULL_TOLERANCE
) -> np.ndarray:
    """Returns a subset of `points` whose convex hull approximates theirs.

    Greedy furthest-point insertion (as Qhull's `TA`): start from a
    tetrahedron of extreme points and keep adding the point furthest outside
    the current hull until every point is within `tolerance` of it or
    `max_vertices` are used. The result lies inside the original hull.

    Args:
      points: float [N, 3].
      max_vertices: the most vertices kept.
      tolerance: distance (m) below which a point outside is ignored.

    Returns:
      float64 [M, 3], M <= max(max_vertices, 4), the hull vertices kept.
    """
    cand = np.asarray(points, np.float64)
    cand = cand[ConvexHull(cand).vertices]
    if len(cand) <= max_vertices:
        return cand
    a = int(np.argmin(cand[:, 0]))
    b = int(np.argmax(np.linalg.norm(cand - cand[a], axis=1)))
    ab = cand[b] - cand[a]
    c = int(np.argmax(np.linalg.norm(np.cross(cand - cand[a], ab), axis=1)))
    normal = np.cross(ab, cand[c] - cand[a])
    d = int(np.argmax(np.abs((cand - cand[a]) @ normal)))
    chosen = [a, b, c, d]
    while len(chosen) < max_vertices:
        eq = ConvexHull(cand[chosen]).equations
        outside = (cand @ eq[:, :3].T + eq[:, 3]).max(axis=1)
        j = int(np.argmax(outside))
        if outside[j] <= tolerance:
            break
        chosen.append(j)
    return cand[chosen]


def _run_coacd(vertices: np.ndarray, faces: np.ndarray, params: CoacdParams) -> list[np.ndarray]:
    global COACD_CALLS
    import coacd

    coacd.set_log_level("error")
    COACD_CALLS += 1
    parts = coacd.run_coacd(coacd.Mesh(vertices, faces), **params.as_kwargs())
    return [np.asarray(v, np.float64) for v, _ in parts]


def collision_parts(
    name_or_id: str | int,
    *,
    params: CoacdParams | None = None,
    directory: Path | str | None = None,
) -> CollisionParts:
    """Returns the convex collision parts of an object, computing them once.

    The parts are cached in `directory` (default `cache_dir()`) under a key
    made of the scan file's sha256, the CoACD parameters and the CoACD
    version, so a new scan, parameter or CoACD release recomputes them.

    Args:
      name_or_id: any name or id accepted by `ycb_object_id`.
      params: CoACD parameters (default `coacd_params(name_or_id)`).
      directory: cache directory.

    Returns:
      The parts in the canonical frame.

    Raises:
      ValueError: if a cache file is unreadable or inconsistent (delete it to
        recompute).
    """
    scan = load_scan(name_or_id)
    params = params or coacd_params(scan.name)
    file_name = f"{scan.name}-{_cache_key(scan, params)}.npz"
    path = (Path(directory) if directory is not None else cache_dir()) / file_name
    if directory is None and not path.exists() and (SHIPPED_PARTS / file_name).exists():
        # The package ships the parts of the default parameters (same key):
        # CoACD takes ~10 min for all ten objects on 2 cores.
        path = SHIPPED_PARTS / file_name
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as data:
                count = int(data["num_parts"])
                raw = [np.asarray(data[f"part{i}"], np.float64) for i in range(count)]
                seconds = float(data["coacd_seconds"])
        except (OSError, KeyError, ValueError) as err:
            raise ValueError(f"corrupt YCB collision cache {path}: {err}; delete it") from err
        from_cache = True
    else:
        # CoACD runs on the file's own coordinates so that the cached parts
        # depend on the file bytes only; the canonical shift is applied below.
        vertices, faces = read_stl(scan_path(scan.name))
        start = time.perf_counter()
        raw = _run_coacd(vertices, faces, params)
        seconds = time.perf_counter() - start
        raw = [simplify_hull(v) for v in raw]
        arrays = {f"part{i}": v for i, v in enumerate(raw)}
        arrays["num_parts"] = np.array(len(raw))
        arrays["coacd_seconds"] = np.array(seconds)
        atomic_write_npz(path, arrays)
        from_cache = False
    if not raw:
        raise ValueError(f"YCB collision cache {path} holds no parts; delete it")
    return make_parts(scan, raw, from_cache=from_cache, coacd_seconds=seconds, path=path)


def make_parts(
    scan: YcbScan,
    raw_parts: Sequence[np.ndarray],
    *,
    from_cache: bool = False,
    coacd_seconds: float = float("nan"),
    path: Path = Path(),
) -> CollisionParts:
    """Builds `CollisionParts` from part vertices in the scan file's coordinates.

    Args:
      scan: the scan (its offset moves the parts to the canonical frame).
      raw_parts: one [V_i, 3] vertex array per convex part.
      from_cache, coacd_seconds, path: provenance, stored as given.

    Returns:
      The parts in the canonical frame, each as its outward-oriented hull.
    """
    hulls = [_outward_hull(np.asarray(v, np.float64) - scan.offset) for v in raw_parts]
    return CollisionParts(
        name=scan.name,
        vertices=tuple(h[0] for h in hulls),
        faces=tuple(h[1] for h in hulls),
        from_cache=from_cache,
        coacd_seconds=coacd_seconds,
        path=path,
    )
