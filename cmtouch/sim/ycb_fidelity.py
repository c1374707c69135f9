"""How closely the YCB objects' convex collision parts follow their scans.

The measurements behind docs/ycb.md's fidelity table and the bounds the tests
enforce: sampled deviations in both directions (parts → scan, scan → parts),
the through-holes of the scans (a handle's loop) and whether the parts leave
them open, and the mug's cavity. :func:`collision_report` tabulates them.
The geometry kernels here (exact point–triangle distances, inside tests,
silhouette holes) serve only these checks; building the parts is
:mod:`cmtouch.sim.ycb`'s.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, cKDTree

from cmtouch.data.objects import NUM_YCB_CLASSES, ycb_object_id
from cmtouch.sim.ycb import (
    YCB_MASS_KG,
    CollisionParts,
    YcbScan,
    collision_parts,
    load_scan,
    ycb_file_name,
)


def _point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Exact distances from points p[i] to triangles (a[i], b[i], c[i]) (Ericson, RTCD 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        closest = a + ab * v[:, None] + ac * w[:, None]  # interior of the face
        # Edges.
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        t_bc = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
    on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    closest = np.where(on_bc[:, None], b + (c - b) * t_bc[:, None], closest)
    on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    closest = np.where(on_ac[:, None], a + ac * t_ac[:, None], closest)
    on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    closest = np.where(on_ab[:, None], a + ab * t_ab[:, None], closest)
    # Vertices.
    closest = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, closest)
    closest = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, closest)
    closest = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, closest)
    return np.linalg.norm(p - closest, axis=1)


def _distance_to_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact unsigned distances from points to a triangle mesh.

    The nearest vertex bounds the distance from above; only triangles whose
    bounding sphere comes within that bound are tested exactly.
    """
    tri = vertices[faces]
    centre = tri.mean(axis=1)
    radius = float(np.linalg.norm(tri - centre[:, None], axis=2).max())
    upper, _ = cKDTree(vertices).query(points)
    candidates = cKDTree(centre).query_ball_point(points, upper + radius + 1e-12)
    rows = np.repeat(np.arange(len(points)), [len(c) for c in candidates])
    cols = np.concatenate([np.asarray(c, np.int64) for c in candidates])
    best = upper.copy()
    for start in range(0, len(rows), 1 << 20):
        r, c = rows[start : start + (1 << 20)], cols[start : start + (1 << 20)]
        d = _point_triangle_distance(points[r], tri[c, 0], tri[c, 1], tri[c, 2])
        np.minimum.at(best, r, d)
    return best


def _signed_distance_to_parts(points: np.ndarray, parts: CollisionParts) -> np.ndarray:
    """min over parts of the signed distance to each convex part.

    Exact outside the union; inside, it is minus the deepest depth in one part,
    a lower bound on the distance to the union's boundary.
    """
    planes = [ConvexHull(v).equations for v in parts.vertices]  # n·x + d <= 0 inside
    # The largest plane value is the exact signed distance inside a convex
    # part and a lower bound on the distance outside it.
    bound = np.stack([(points @ eq[:, :3].T + eq[:, 3]).max(axis=1) for eq in planes], axis=1)
    result = bound.min(axis=1)
    outside = np.flatnonzero(result > 0)
    if not len(outside):
        return result
    bound = bound[outside]
    best = np.full(len(outside), np.inf)

    def exact(part: int, rows: np.ndarray) -> None:
        tri = parts.vertices[part][parts.faces[part]]
        chunk = max(1, (1 << 18) // len(tri))
        for s in range(0, len(rows), chunk):
            r = rows[s : s + chunk]
            p = np.repeat(points[outside[r]], len(tri), axis=0)
            a, b, c = (np.tile(tri[:, j], (len(r), 1)) for j in range(3))
            d = _point_triangle_distance(p, a, b, c).reshape(len(r), len(tri)).min(axis=1)
            best[r] = np.minimum(best[r], d)

    # The part with the smallest bound first gives a tight upper bound, so the
    # other parts rarely need the exact (costlier) test.
    nearest = bound.argmin(axis=1)
    for part in np.unique(nearest):
        exact(int(part), np.flatnonzero(nearest == part))
    for part in range(len(planes)):
        rows = np.flatnonzero((bound[:, part] < best) & (nearest != part))
        if len(rows):
            exact(part, rows)
    result[outside] = best
    return result


def _sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform samples on a triangle mesh, with the face normals."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    face = rng.choice(len(faces), size=count, p=area / area.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[face]
    points = t[:, 0] + (t[:, 1] - t[:, 0]) * u[:, None] + (t[:, 2] - t[:, 0]) * v[:, None]
    return points, cross[face] / np.maximum(area[face], 1e-300)[:, None]


def _inside_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, cell: float = 2e-3) -> np.ndarray:
    """Whether points lie inside a closed mesh (parity of crossings of a ray along +z).

    Triangles are bucketed on an x-y grid so each point tests only the
    triangles above its own cell.
    """
    tri = vertices[faces]
    lo = vertices[:, :2].min(axis=0)
    shape = np.floor((vertices[:, :2].max(axis=0) - lo) / cell).astype(int) + 1
    tmin = np.floor((tri[:, :, :2].min(axis=1) - lo) / cell).astype(int)
    tmax = np.floor((tri[:, :, :2].max(axis=1) - lo) / cell).astype(int)
    tri_chunks, cell_chunks = [], []
    for di in range(int((tmax - tmin)[:, 0].max()) + 1):
        for dj in range(int((tmax - tmin)[:, 1].max()) + 1):
            ok = (tmin[:, 0] + di <= tmax[:, 0]) & (tmin[:, 1] + dj <= tmax[:, 1])
            idx = np.flatnonzero(ok)
            tri_chunks.append(idx)
            cell_chunks.append((tmin[idx, 0] + di) * shape[1] + tmin[idx, 1] + dj)
    bucket_tri, bucket_cell = np.concatenate(tri_chunks), np.concatenate(cell_chunks)
    order = np.argsort(bucket_cell, kind="stable")
    bucket_tri, bucket_cell = bucket_tri[order], bucket_cell[order]
    ij = np.floor((points[:, :2] - lo) / cell).astype(int)
    valid = (ij >= 0).all(axis=1) & (ij < shape).all(axis=1)
    inside = np.zeros(len(points), bool)
    rows = np.flatnonzero(valid)
    key = ij[rows, 0] * shape[1] + ij[rows, 1]
    first = np.searchsorted(bucket_cell, key, side="left")
    last = np.searchsorted(bucket_cell, key, side="right")
    counts = last - first
    pr = np.repeat(rows, counts)
    pt = bucket_tri[np.repeat(first, counts) + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))]
    p, t = points[pr], tri[pt]
    (ax, ay), (bx, by), (cx, cy) = t[:, 0, :2].T, t[:, 1, :2].T, t[:, 2, :2].T
    px, py = p[:, 0], p[:, 1]
    e0 = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
    e1 = (cx - bx) * (py - by) - (cy - by) * (px - bx)
    e2 = (ax - cx) * (py - cy) - (ay - cy) * (px - cx)
    # Half-open edge rule so a ray through a shared edge counts once.
    hit = ((e0 > 0) & (e1 > 0) & (e2 > 0)) | ((e0 < 0) & (e1 < 0) & (e2 < 0))
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        z = t[:, 0, 2] - (n[:, 0] * (px - t[:, 0, 0]) + n[:, 1] * (py - t[:, 0, 1])) / n[:, 2]
    hit &= (n[:, 2] != 0) & (z > p[:, 2])
    crossings = np.bincount(pr[hit], minlength=len(points))
    inside[:] = crossings % 2 == 1
    return inside


def _outer_part_samples(parts: CollisionParts, count: int, rng: np.random.Generator, depth: float = 0.5e-3) -> np.ndarray:
    """Samples on the boundary of the union of the parts.

    A sample on part i is dropped when it lies more than `depth` inside
    another part: it is then on a face between parts, not on the union's
    outer surface.
    """
    areas = np.array([ConvexHull(v).area for v in parts.vertices])
    counts = np.maximum(1, np.round(count * areas / areas.sum()).astype(int))
    planes = [ConvexHull(v).equations for v in parts.vertices]
    kept = []
    for i, (verts, faces) in enumerate(zip(parts.vertices, parts.faces)):
        points, _ = _sample_surface(verts, faces, int(counts[i]), rng)
        inside_other = np.zeros(len(points), bool)
        for j, eq in enumerate(planes):
            if j != i:
                inside_other |= (points @ eq[:, :3].T + eq[:, 3]).max(axis=1) < -depth
        kept.append(points[~inside_other])
    return np.concatenate(kept)


def _surface_cloud(vertices: np.ndarray, faces: np.ndarray, cell: float) -> np.ndarray:
    """Dense surface points: the used vertices plus 4 area-weighted samples per cell² of area."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    count = int(4 * area.sum() / cell**2) + 1
    points, _ = _sample_surface(vertices, faces, count, np.random.default_rng(0))
    return np.concatenate([vertices[np.unique(faces)], points])


def _silhouette_holes(cloud: np.ndarray, axis: int, cell: float = 1e-3, min_radius: float = 3e-3) -> list[tuple[np.ndarray, float]]:
    """Holes of a surface's silhouette seen along `axis` (through-holes, e.g. a handle's loop).

    The surface is given as a dense point cloud (`_surface_cloud`, at least
    4 points per cell² of projected area); a one-cell closing fills sampling
    gaps, which only hides holes far narrower than `min_radius`.

    Returns:
      (centre, radius) per hole whose inscribed radius is at least
      `min_radius`: the centre is the hole's innermost cell, as a 3-vector
      whose `axis` coordinate is 0; the radius is in metres.
    """
    keep = [k for k in range(3) if k != axis]
    p2 = cloud[:, keep]
    lo = p2.min(axis=0) - 2 * cell
    shape = tuple(int(n) for n in np.ceil((p2.max(axis=0) + 2 * cell - lo) / cell))
    covered = np.zeros(shape, bool)
    ij = np.clip(((p2 - lo) / cell).astype(int), 0, np.array(shape) - 1)
    covered[ij[:, 0], ij[:, 1]] = True
    covered |= ndimage.binary_closing(covered, iterations=1, border_value=0)
    labels, count = ndimage.label(~covered)
    border = set(np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])))
    holes = []
    for lab in range(1, count + 1):
        if lab in border:
            continue
        depth = ndimage.distance_transform_edt(labels == lab) * cell
        if depth.max() < min_radius:
            continue
        i, j = np.unravel_index(np.argmax(depth), depth.shape)
        centre = np.zeros(3)
        centre[keep] = lo + (np.array([i, j]) + 0.5) * cell
        holes.append((centre, float(depth.max())))
    return holes


def _view_frames() -> list[np.ndarray]:
    """Orthonormal frames whose first row is a viewing direction: z, then 12 horizontal ones."""
    frames = [np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])]
    for k in range(12):  # 0, 15, ..., 165 degrees (a line and its reverse are the same view)
        a = np.deg2rad(15.0 * k)
        frames.append(np.array([[np.cos(a), np.sin(a), 0.0], [-np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]))
    return frames


@functools.cache
def scan_holes(name_or_id: str | int) -> tuple[tuple[np.ndarray, np.ndarray, float], ...]:
    """Returns the through-holes of a scan's silhouettes (a handle's loop, ...).

    Silhouettes are taken along z and along 12 horizontal directions (every
    15 degrees), so a hole seen from several directions appears once per view.

    Returns:
      (direction, centre, inscribed radius in m) per hole of radius >= 3 mm:
      the line centre + t·direction passes through the hole without touching
      the scan. Found: the mug's handle, the pitcher's handle and the
      scissors' two loops.
    """
    scan = load_scan(name_or_id)
    cloud = _surface_cloud(scan.vertices, scan.faces, 1e-3)
    holes = []
    for frame in _view_frames():
        for centre, radius in _silhouette_holes(cloud @ frame.T, axis=0):
            holes.append((frame[0].copy(), centre @ frame, radius))
    return tuple(holes)


def _line_clearance(parts: CollisionParts, centre: np.ndarray, direction: np.ndarray, lo: float, hi: float, step: float = 0.5e-3) -> float:
    """Smallest distance (m) from the segment centre + t·direction, t ∈ [lo, hi], to the parts (< 0: blocked)."""
    t = np.arange(lo, hi + step / 2, step)
    points = centre[None] + t[:, None] * direction[None]
    return float(_signed_distance_to_parts(points, parts).min())


@dataclasses.dataclass(frozen=True)
class PartsFidelity:
    """How closely the collision parts follow the scan (distances in mm).

    Attributes:
      parts_to_scan_mm: max over samples on the parts' outer surface of the
        distance to the scan surface.
      scan_to_parts_mm: max over samples on the scan of the distance to the
        parts' union (exact outside the union, a lower bound inside).
      parts_to_scan_p99_mm, scan_to_parts_p99_mm: the 99th percentiles.
      holes: number of through-hole views of the scan (`scan_holes`: holes
        of radius >= 3 mm in its silhouettes along z and 12 horizontal
        directions; one hole seen from several directions counts per view).
      holes_open: how many of them the parts leave open (the line through
        the hole's centre misses every part).
      min_hole_clearance_mm: the smallest clearance of those lines (nan if
        no holes).
      cavity_clearance_mm: mug only (nan otherwise): the smallest distance
        from the cavity's axis (30 %..95 % of the height) to the parts;
        positive means the cavity is hollow.
    """

    parts_to_scan_mm: float
    scan_to_parts_mm: float
    parts_to_scan_p99_mm: float
    scan_to_parts_p99_mm: float
    holes: int
    holes_open: int
    min_hole_clearance_mm: float
    cavity_clearance_mm: float

    @property
    def hausdorff_mm(self) -> float:
        """The symmetric (sampled) Hausdorff distance."""
        return max(self.parts_to_scan_mm, self.scan_to_parts_mm)


def mug_cavity_axis(scan: YcbScan | None = None) -> np.ndarray:
    """Returns (x, y) of the mug cavity's axis in the canonical frame.

    Found as the hole of the top-down silhouette of the mug's upper part (the
    rim ring seen from above), so it does not assume the mug is centred.
    """
    scan = scan or load_scan("mug")
    height = scan.vertices[:, 2].max()
    top = scan.faces[(scan.vertices[scan.faces][:, :, 2] > 0.6 * height).all(axis=1)]
    holes = _silhouette_holes(_surface_cloud(scan.vertices, top, 1e-3), axis=2)
    if not holes:
        raise ValueError("no cavity found in the mug scan's upper half")
    centre, _ = max(holes, key=lambda h: h[1])
    return centre[:2]


def parts_fidelity(name_or_id: str | int, parts: CollisionParts | None = None, *, samples: int = 20000, seed: int = 0) -> PartsFidelity:
    """Measures how closely an object's collision parts follow its scan.

    Args:
      name_or_id: any name or id accepted by `ycb_object_id`.
      parts: the parts to measure (default `collision_parts(name_or_id)`).
      samples: surface samples on each side.
      seed: seed of the surface sampling.

    Returns:
      The deviations and the hole checks.
    """
    scan = load_scan(name_or_id)
    parts = parts or collision_parts(scan.name)
    rng = np.random.default_rng(seed)
    outer = _outer_part_samples(parts, samples, rng)
    # Union-surface points inside the scan are recesses, which the scan-to-parts
    # direction measures; here only the parts' bulges out of the scan count.
    outer = outer[~_inside_mesh(outer, scan.vertices, scan.faces)]
    to_scan = _distance_to_surface(outer, scan.vertices, scan.faces) if len(outer) else np.zeros(1)
    scan_points, _ = _sample_surface(scan.vertices, scan.faces, samples, rng)
    to_parts = np.abs(_signed_distance_to_parts(scan_points, parts))
    clearances = []
    for direction, centre, _ in scan_holes(scan.name):
        reach = scan.vertices @ direction
        clearances.append(_line_clearance(parts, centre, direction, reach.min() - 5e-3, reach.max() + 5e-3))
    cavity = float("nan")
    if scan.name == "mug":
        xy = mug_cavity_axis(scan)
        height = scan.vertices[:, 2].max()
        cavity = _line_clearance(parts, np.array([xy[0], xy[1], 0.0]), np.array([0.0, 0.0, 1.0]), 0.3 * height, 0.95 * height)
    mm = 1e3
    return PartsFidelity(
        parts_to_scan_mm=float(to_scan.max() * mm),
        scan_to_parts_mm=float(to_parts.max() * mm),
        parts_to_scan_p99_mm=float(np.percentile(to_scan, 99) * mm),
        scan_to_parts_p99_mm=float(np.percentile(to_parts, 99) * mm),
        holes=len(clearances),
        holes_open=int(sum(c > 0 for c in clearances)),
        min_hole_clearance_mm=float(min(clearances) * mm) if clearances else float("nan"),
        cavity_clearance_mm=cavity * mm,
    )


# Upper bounds (mm) on `PartsFidelity.hausdorff_mm` that the tests enforce:
# the value measured with the default parameters (docs/ycb.md), rounded up,
# plus 2 mm for sampling and CoACD run-to-run variation.
DEVIATION_BOUND_MM: dict[str, float] = {
    "banana": 6.0,
    "bleach": 8.0,
    "cracker_box": 8.0,
    "driller": 7.0,
    "mug": 6.0,
    "mustard_bottle": 6.0,
    "pitcher": 9.0,
    "potted_meat": 5.0,
    "scissors": 7.0,
    "sugar_box": 4.0,
}


def collision_report(names: Sequence[str | int] | None = None, *, samples: int = 20000, seed: int = 0):
    """Tabulates the collision parts of the objects and their fidelity.

    Args:
      names: objects to report (default all ten, in id order).
      samples: surface samples per side for the deviations.
      seed: sampling seed.

    Returns:
      A pandas DataFrame, one row per object: id, name, mass, scan extents,
      part and hull-vertex counts, CoACD seconds (when the parts were
      computed), the deviations of `PartsFidelity` (mm) and its hole checks.
    """
    import pandas as pd  # Only the report needs pandas.

    rows = []
    for key in names if names is not None else range(NUM_YCB_CLASSES):
        scan = load_scan(key)
        parts = collision_parts(scan.name)
        fid = parts_fidelity(scan.name, parts, samples=samples, seed=seed)
        counts = [len(v) for v in parts.vertices]
        rows.append(
            {
                "id": ycb_object_id(scan.name),
                "name": scan.name,
                "file": ycb_file_name(scan.name),
                "mass_kg": YCB_MASS_KG[scan.name],
                "size_mm": "x".join(f"{e * 1e3:.0f}" for e in scan.extents),
                "parts": parts.num_parts,
                "max_hull_vertices": max(counts),
                "hull_vertices": sum(counts),
                "coacd_s": parts.coacd_seconds,
                "parts_to_scan_mm": fid.parts_to_scan_mm,
                "scan_to_parts_mm": fid.scan_to_parts_mm,
                "parts_to_scan_p99_mm": fid.parts_to_scan_p99_mm,
                "scan_to_parts_p99_mm": fid.scan_to_parts_p99_mm,
                "hausdorff_mm": fid.hausdorff_mm,
                "holes": fid.holes,
                "holes_open": fid.holes_open,
                "min_hole_clearance_mm": fid.min_hole_clearance_mm,
                "cavity_clearance_mm": fid.cavity_clearance_mm,
            }
        )
    return pd.DataFrame(rows)
