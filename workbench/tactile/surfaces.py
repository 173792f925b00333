"""Object surfaces and exact closest-point queries (pure: numpy, scipy, trimesh).

The online loop (Fig. 2b, Fig. 4a) gets a finger's object-frame contact by projecting
its palm-frame contact onto the object surface placed at the prior pose: the closest
point on the surface. This module answers that query in the object frame.

- :class:`Cylinder`, :class:`Box`, :class:`Sphere`: closed-form, vectorized over points.
- :class:`MeshSurface`: any triangle mesh, exact (the answer of a brute force over all
  faces), through a KD-tree over face centroids with a radius bound that guarantees the
  closest face is among the candidates; much faster than
  ``trimesh.proximity.closest_point`` for a few points. (trimesh breaks near-ties between
  faces with an absolute tolerance of 1e-8 on *squared* distances, so at millimetre
  distances it can return a point that is not the closest.)

Every query takes ``ps_object`` (N, 3) [m] and returns ``(ps, normals)``: the closest
points on the *boundary* (N, 3) [m] and unit outward normals (N, 3). Points inside the
solid go to the nearest boundary point. Where the normal is not unique (an edge, a
corner, the axis of a cylinder, the centre of a sphere) a deterministic one is chosen,
as each class documents.
"""

from __future__ import annotations

import errno
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import SceneError

if TYPE_CHECKING:  # trimesh is imported lazily so `import workbench` stays fast
    import trimesh

Array = NDArray[np.float64]

__all__ = [
    "Box",
    "Cylinder",
    "MeshSurface",
    "Sphere",
    "Surface",
    "surface_from_spec",
]

MESH_SUFFIXES = (".stl", ".obj", ".ply")


@runtime_checkable
class Surface(Protocol):
    """An object's surface in its own frame (what the tracker projects contacts onto)."""

    @property
    def kind(self) -> str:
        """ "cylinder" | "box" | "sphere" | "mesh"."""
        ...

    def closest_points(self, ps_object: ArrayLike) -> tuple[Array, Array]:
        """Closest boundary points (N, 3) [m] and unit outward normals (N, 3)."""
        ...

    def to_trimesh(self) -> trimesh.Trimesh:
        """A triangle mesh of the surface in the object frame (for rendering and viewing)."""
        ...

    def characteristic_size(self) -> float:
        """A size [m] that noise given as a percentage refers to."""
        ...


# --------------------------------------------------------------------------- helpers


def _check_points(ps: ArrayLike, name: str = "ps_object") -> Array:
    a = np.asarray(ps, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {a.shape}")
    if not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
        raise ValueError(f"{name}: expected finite values, rows {bad.tolist()} hold NaN or inf")
    return a


def _check_size(value: Any, name: str, owner: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name}: expected a positive number [m], got {value!r}") from None
    if not np.isfinite(v) or v <= 0.0:
        raise ValueError(f"{owner}.{name}: expected a positive finite size [m], got {value!r}")
    return v


def _closest_in_box(P: Array, half: Array) -> tuple[Array, Array]:
    """Closest boundary point of the axis-aligned box [-half, half] (any dimension D).

    P (N, D), half (D,). Outside points: the clamp, normal along (p - q). Inside or on
    the boundary: the nearest face (lowest axis index on ties), normal that face's
    outward normal; a coordinate exactly 0 goes to the + face.
    """
    q = np.clip(P, -half, half)
    diff = P - q
    dist = np.hypot.reduce(diff, axis=1)  # no under/overflow for tiny or huge values
    outside = dist > 0.0
    sign = np.where(P >= 0.0, 1.0, -1.0)
    k = np.argmin(half - np.abs(P), axis=1)
    rows = np.arange(P.shape[0])
    q_in = P.copy()
    q_in[rows, k] = sign[rows, k] * half[k]
    n = np.zeros_like(P)
    n[rows, k] = sign[rows, k]
    if outside.any():
        q = np.where(outside[:, None], q, q_in)
        n = np.where(outside[:, None], diff / np.where(outside, dist, 1.0)[:, None], n)
    else:
        q = q_in
    return q, n


#: Up to this many points, primitives answer on Python floats: for the handful of contacts
#: of one tracker update, numpy's per-call overhead costs more than the arithmetic.
SMALL_N = 8


def _small_points(ps: ArrayLike, name: str = "ps_object") -> list[list[float]] | None:
    """The points as Python lists when there are few and they are finite, else None."""
    if isinstance(ps, np.ndarray) and ps.ndim == 2 and ps.shape[1] == 3 and 0 < len(ps) <= SMALL_N:
        Pl = ps.astype(np.float64, copy=False).tolist()
        if math.isfinite(sum(map(sum, Pl))):
            return Pl
    return None


def _cylinder_small(Pl: list[list[float]], r: float, h: float) -> tuple[Array, Array]:
    """:meth:`Cylinder.closest_points` on Python floats, with the same tie rules."""
    qs, ns = [], []
    for x, y, z in Pl:
        rho = math.hypot(x, y)
        if rho == 0.0:
            ux, uy = 1.0, 0.0
        else:
            ux, uy = x / rho, y / rho
        dr = rho - r
        dz = abs(z) - h
        sz = 1.0 if z >= 0.0 else -1.0
        drp = dr if dr > 0.0 else 0.0
        dzp = dz if dz > 0.0 else 0.0
        out = drp > 0.0 or dzp > 0.0
        side = dr >= dz
        cap_in = not (side or out)
        if out:
            nr, nz = drp, dzp
        else:
            nr, nz = float(side), float(cap_in)
        norm = math.hypot(nr, nz)
        nr /= norm
        nz = nz * sz / norm
        rq = r if (side and not out) else min(rho, r)
        zq = sz * h if cap_in else min(max(z, -h), h)
        qs.append((rq * ux, rq * uy, zq))
        ns.append((nr * ux, nr * uy, nz))
    return np.array(qs), np.array(ns)


def _box_small(Pl: list[list[float]], half: tuple[float, float, float]) -> tuple[Array, Array]:
    """:func:`_closest_in_box` in 3-D on Python floats, with the same tie rules."""
    qs, ns = [], []
    for p in Pl:
        q = [min(max(p[i], -half[i]), half[i]) for i in range(3)]
        d = [p[i] - q[i] for i in range(3)]
        dist = math.hypot(d[0], d[1], d[2])
        if dist > 0.0:
            qs.append(q)
            ns.append([d[0] / dist, d[1] / dist, d[2] / dist])
            continue
        gaps = [half[i] - abs(p[i]) for i in range(3)]
        k = 0 if gaps[0] <= gaps[1] and gaps[0] <= gaps[2] else (1 if gaps[1] <= gaps[2] else 2)
        sign = 1.0 if p[k] >= 0.0 else -1.0
        q = list(p)
        q[k] = sign * half[k]
        n = [0.0, 0.0, 0.0]
        n[k] = sign
        qs.append(q)
        ns.append(n)
    return np.array(qs), np.array(ns)


# ------------------------------------------------------------------------ primitives


@dataclass(frozen=True)
class Cylinder:
    """Solid cylinder, axis z, centred at the origin.

    radius, height: [m], positive (height is the full length along z).
    Closest points in closed form on the (rho, z) half-plane rectangle.
    Ties: on the rim (equally near the side and a cap) the side wins; a point on the axis
    takes the radial direction +x; z exactly 0 goes to the +z cap.
    """

    radius: float
    height: float
    kind: str = field(default="cylinder", init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius", _check_size(self.radius, "radius", "Cylinder"))
        object.__setattr__(self, "height", _check_size(self.height, "height", "Cylinder"))

    def closest_points(self, ps_object: ArrayLike) -> tuple[Array, Array]:
        """Closest points on the cylinder's boundary (N, 3) [m] and outward normals (N, 3)."""
        Pl = _small_points(ps_object)
        if Pl is not None:
            return _cylinder_small(Pl, self.radius, 0.5 * self.height)
        P = _check_points(ps_object)
        r, h = self.radius, 0.5 * self.height
        x, y, z = P.T.copy()  # contiguous rows: small strided arrays are slow
        rho = np.hypot(x, y)
        axis = rho == 0.0
        inv = 1.0 / np.where(axis, 1.0, rho)
        ux = np.where(axis, 1.0, x * inv)
        uy = y * inv
        dr = rho - r  # > 0 outside the side
        dz = np.abs(z) - h  # > 0 beyond a cap
        sz = np.where(z >= 0.0, 1.0, -1.0)
        drp = np.maximum(dr, 0.0)
        dzp = np.maximum(dz, 0.0)
        out = (drp > 0.0) | (dzp > 0.0)
        side = dr >= dz  # inside: the side is at least as near as the cap
        cap_in = ~(side | out)
        nr = np.where(out, drp, side)  # outside: along (p - q) in the (rho, z) plane
        nz = np.where(out, dzp, cap_in)
        norm = np.hypot(nr, nz)
        nr /= norm
        nz *= sz / norm
        rq = np.where(side & ~out, r, np.minimum(rho, r))
        zq = np.where(cap_in, sz * h, np.clip(z, -h, h))
        ps = np.stack([rq * ux, rq * uy, zq], axis=1)
        return ps, np.stack([nr * ux, nr * uy, nz], axis=1)

    def to_trimesh(self, *, sections: int = 64) -> trimesh.Trimesh:
        import trimesh

        return trimesh.creation.cylinder(radius=self.radius, height=self.height, sections=sections)

    def characteristic_size(self) -> float:
        """The diameter [m]."""
        return 2.0 * self.radius


@dataclass(frozen=True)
class Box:
    """Solid box centred at the origin, faces normal to the axes.

    extents: (3,) full side lengths [m], positive.
    Ties: a point equally near several faces goes to the face of the lowest axis
    (x, then y, then z); a coordinate exactly 0 goes to the + face. Outside an edge or
    corner the normal points from the closest point to the query point.
    """

    extents: tuple[float, float, float]
    kind: str = field(default="box", init=False, repr=False)

    def __post_init__(self) -> None:
        e = np.asarray(self.extents, dtype=object).ravel()
        if e.shape != (3,):
            raise ValueError(f"Box.extents: expected 3 side lengths [m], got {self.extents!r}")
        ext = tuple(_check_size(v, f"extents[{i}]", "Box") for i, v in enumerate(e))
        object.__setattr__(self, "extents", ext)

    def closest_points(self, ps_object: ArrayLike) -> tuple[Array, Array]:
        """Closest points on the box's boundary (N, 3) [m] and outward normals (N, 3)."""
        Pl = _small_points(ps_object)
        if Pl is not None:
            e = self.extents
            return _box_small(Pl, (0.5 * e[0], 0.5 * e[1], 0.5 * e[2]))
        P = _check_points(ps_object)
        return _closest_in_box(P, 0.5 * np.asarray(self.extents))

    def to_trimesh(self) -> trimesh.Trimesh:
        import trimesh

        return trimesh.creation.box(extents=self.extents)

    def characteristic_size(self) -> float:
        """The largest side length [m]."""
        return float(max(self.extents))


@dataclass(frozen=True)
class Sphere:
    """Solid sphere of ``radius`` [m] centred at the origin. The centre maps to +z."""

    radius: float
    kind: str = field(default="sphere", init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius", _check_size(self.radius, "radius", "Sphere"))

    def closest_points(self, ps_object: ArrayLike) -> tuple[Array, Array]:
        """Closest points on the sphere (N, 3) [m] and outward normals (N, 3)."""
        P = _check_points(ps_object)
        r = np.hypot.reduce(P, axis=1)  # no under/overflow for tiny or huge values
        centre = r == 0.0
        n = P / np.where(centre, 1.0, r)[:, None]
        if centre.any():
            n[centre] = (0.0, 0.0, 1.0)
        return self.radius * n, n

    def to_trimesh(self, *, subdivisions: int = 4) -> trimesh.Trimesh:
        import trimesh

        return trimesh.creation.icosphere(subdivisions=subdivisions, radius=self.radius)

    def characteristic_size(self) -> float:
        """The diameter [m]."""
        return 2.0 * self.radius


# ----------------------------------------------------------------------------- mesh


def _split_to_size(
    tri: Array, max_edge: float, *, max_pieces: int
) -> tuple[Array, NDArray[np.intp]]:
    """Cut triangles (F, 3, 3) into pieces with no edge longer than ``max_edge``.

    A triangle whose longest edge is ``l > max_edge`` is cut into ``2n - 1`` pieces
    (``n = ceil(l / max_edge)``) by ``n - 1`` lines parallel to its shortest edge; long
    slivers (CAD exports, cylinder sides) thus cost pieces linear in their length, and
    pieces still too wide are cut again. Stops early rather than exceed ``max_pieces``.
    Returns the pieces (P, 3, 3) and their original face indices (P,): the pieces tile
    the faces (up to rounding), so closest points over them are closest points over the
    faces.
    """
    parent = np.arange(len(tri))
    for _ in range(64):
        e = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2)  # edge i: v_i -> v_i+1
        longest = e.max(axis=1)
        split = longest > max_edge
        if not split.any():
            break
        n = np.ceil(longest[split] / max_edge).astype(np.intp)
        counts = 2 * n - 1
        if len(tri) - int(split.sum()) + int(counts.sum()) > max_pieces:
            break
        s = tri[split]
        rows = np.arange(len(s))
        j = e[split].argmin(axis=1)  # shortest edge A -> B, apex C opposite
        A, B, C = s[rows, j], s[rows, (j + 1) % 3], s[rows, (j + 2) % 3]
        owner = np.repeat(rows, counts)
        k = np.arange(int(counts.sum())) - (np.cumsum(counts) - counts)[owner]
        i = np.where(k == 0, 0, (k - 1) // 2 + 1)  # strip index from the apex
        upper = (k > 0) & ((k - 1) % 2 == 1)
        nn = n[owner].astype(np.float64)
        Co, CA, CB = C[owner], (A - C)[owner], (B - C)[owner]
        f0 = (i / nn)[:, None]
        f1 = ((i + 1) / nn)[:, None]
        P0, P1 = Co + f0 * CA, Co + f1 * CA  # on C -> A
        Q0, Q1 = Co + f0 * CB, Co + f1 * CB  # on C -> B
        up = upper[:, None]
        new = np.stack([P0, np.where(up, Q1, P1), np.where(up, Q0, Q1)], axis=1)
        tri = np.concatenate([tri[~split], new])
        parent = np.concatenate([parent[~split], parent[split][owner]])
    return tri, parent


def _planar_constants(tri: Array) -> dict[str, Array]:
    """Per-triangle constants for :func:`_pair_distances`, as contiguous arrays.

    a (F, 3): origin vertex; e1, e2, n (F, 3): an in-plane orthonormal frame and the
    plane normal; for the three edges in (e1, e2) coordinates (F, 3) each: start ox, oy,
    direction dx, dy (outward normal (dy, -dx), the 2D triangle being counter-clockwise)
    and il = 1 / |direction|^2 (0 for a zero-length edge); solid (F,): whether the
    triangle has an interior (zero-area triangles have only edges).
    """
    a = tri[:, 0]
    ab, ac = tri[:, 1] - a, tri[:, 2] - a
    cr = np.cross(ab, ac)
    twice_area = np.linalg.norm(cr, axis=1)
    lab = np.linalg.norm(ab, axis=1)
    lac = np.linalg.norm(ac, axis=1)
    scale = np.maximum(np.maximum(lab, lac), np.linalg.norm(ac - ab, axis=1))
    flat = twice_area <= 1e-14 * scale**2
    # e1 along ab (for a zero-area triangle: along its longer edge from a, or any axis)
    e1 = np.where((flat & (lac > lab))[:, None], ac, ab)
    l1 = np.linalg.norm(e1, axis=1)
    e1 = np.where((l1 > 0)[:, None], e1 / np.where(l1 > 0, l1, 1.0)[:, None], [1.0, 0.0, 0.0])
    nrm = cr / np.where(flat, 1.0, twice_area)[:, None]
    if flat.any():  # any unit vector normal to e1
        e = e1[flat]
        helper = np.where((np.abs(e[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        h = np.cross(e, helper)
        nrm[flat] = h / np.linalg.norm(h, axis=1, keepdims=True)
    e2 = np.cross(nrm, e1)
    rel = tri - a[:, None, :]
    vx = np.einsum("fj,fkj->fk", e1, rel)  # (F, 3) 2D vertices
    vy = np.einsum("fj,fkj->fk", e2, rel)
    dx = np.roll(vx, -1, axis=1) - vx  # edge i: v_i -> v_{i+1}
    dy = np.roll(vy, -1, axis=1) - vy
    len2 = dx * dx + dy * dy
    il = np.where(len2 > 0, 1.0 / np.where(len2 > 0, len2, 1.0), 0.0)
    out = {"a": a, "e1": e1, "e2": e2, "n": nrm, "ox": vx, "oy": vy, "dx": dx, "dy": dy}
    out = {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in out.items()}
    out["il"] = np.ascontiguousarray(il)
    out["solid"] = ~flat
    return out


def _pair_distances(
    K: dict[str, Array], P: Array, pi: NDArray[np.intp], fi: NDArray[np.intp]
) -> tuple[Array, Array]:
    """Exact squared distances (M,) from points P[pi] to triangles fi, and the closest
    points' in-plane coordinates (M, 2): the height above the triangle's plane plus the
    2D distance to the triangle (0 inside, else to the nearest of its edge segments).
    Every operand is a contiguous gather (small strided arrays are slow in numpy)."""
    v = P[pi] - K["a"][fi]
    x = np.einsum("ij,ij->i", K["e1"][fi], v)
    y = np.einsum("ij,ij->i", K["e2"][fi], v)
    h = np.einsum("ij,ij->i", K["n"][fi], v)
    dx = K["dx"][fi]
    dy = K["dy"][fi]
    Xx = x[:, None] - K["ox"][fi]
    Xy = y[:, None] - K["oy"][fi]
    t = (Xx * dx + Xy * dy) * K["il"][fi]
    np.clip(t, 0.0, 1.0, out=t)
    Yx = Xx - t * dx  # from the edge's closest point to (x, y)
    Yy = Xy - t * dy
    e2 = Yx * Yx + Yy * Yy
    inside = ((Xx * dy - Xy * dx).max(axis=1) <= 0.0) & K["solid"][fi]
    je = np.argmin(e2, axis=1)
    rows = np.arange(len(fi))
    d2 = h * h + np.where(inside, 0.0, e2[rows, je])
    qx = np.where(inside, x, x - Yx[rows, je])
    qy = np.where(inside, y, y - Yy[rows, je])
    return d2, np.stack([qx, qy], axis=1)


def _pair_points(K: dict[str, Array], fi: NDArray[np.intp], qxy: Array) -> Array:
    """Object-frame points (M, 3) from in-plane coordinates (M, 2) on triangles fi."""
    return K["a"][fi] + qxy[:, :1] * K["e1"][fi] + qxy[:, 1:] * K["e2"][fi]


def _build_bvh(pieces: Array) -> tuple[list[Array], list[Array], NDArray[np.intp]]:
    """A balanced binary tree of axis-aligned boxes over triangles (P, 3, 3).

    Built top-down: at level L the triangles (sorted) form 2^L contiguous segments
    ``[floor(j P / 2^L), floor((j + 1) P / 2^L))``; each is sorted along the longest
    axis of its centroids and halved. Returns per level the boxes' lower and upper
    corners (2^L, 3) (empty leaves hold +inf / -inf) and the triangle of each leaf at
    the last level (-1 when empty).
    """
    n = len(pieces)
    depth = max(0, int(np.ceil(np.log2(n)))) if n > 1 else 0
    cent = pieces.mean(axis=1)
    order = np.arange(n)
    for level in range(depth):
        nseg = 1 << level
        bounds = (np.arange(nseg + 1) * n) // nseg
        seg = np.repeat(np.arange(nseg), np.diff(bounds))
        c = cent[order]
        extent = np.maximum.reduceat(c, bounds[:-1]) - np.minimum.reduceat(c, bounds[:-1])
        key = c[np.arange(n), np.argmax(extent, axis=1)[seg]]
        order = order[np.lexsort((key, seg))]
    nleaf = 1 << depth
    bounds = (np.arange(nleaf + 1) * n) // nleaf
    filled = np.diff(bounds) == 1
    leaf = np.full(nleaf, -1, dtype=np.intp)
    leaf[filled] = order[bounds[:-1][filled]]
    lo = np.full((nleaf, 3), np.inf)
    hi = np.full((nleaf, 3), -np.inf)
    lo[filled] = pieces[leaf[filled]].min(axis=1)
    hi[filled] = pieces[leaf[filled]].max(axis=1)
    los, his = [lo], [hi]
    for _ in range(depth):
        lo = np.minimum(lo[0::2], lo[1::2])
        hi = np.maximum(hi[0::2], hi[1::2])
        los.append(lo)
        his.append(hi)
    return los[::-1], his[::-1], leaf


def _bvh_candidates(
    bvh: tuple[list[Array], list[Array], NDArray[np.intp]],
    P: Array,
    pts: NDArray[np.intp],
    ub2: Array,
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """(point, triangle) pairs whose box lies within the squared bound ``ub2[point]``.

    Level-synchronous descent three levels at a time over points ``pts``; ``ub2`` (N,)
    holds a squared distance already reached, so the closest triangle is never pruned.
    """
    los, his, leaf = bvh
    depth = len(los) - 1
    level = min(depth, 3)
    width = 1 << level
    pt = np.repeat(pts, width)
    node = np.tile(np.arange(width), len(pts))
    slack = ub2 * (1.0 + 1e-9) + 1e-300
    while True:
        p = P[pt]
        gap = np.maximum(los[level][node] - p, 0.0) + np.maximum(p - his[level][node], 0.0)
        keep = np.einsum("ij,ij->i", gap, gap) <= slack[pt]
        pt, node = pt[keep], node[keep]
        if level == depth or len(pt) == 0:
            break
        step = min(3, depth - level)
        f = 1 << step
        pt = np.repeat(pt, f)
        node = (node[:, None] * f + np.arange(f)).ravel()
        level += step
    return pt, leaf[node]


@dataclass(frozen=True, eq=False)
class MeshSurface:
    """A triangle mesh surface (object frame, metres), exact closest-point queries.

    mesh: a ``trimesh.Trimesh`` with at least one face; it is copied, so later edits to
    the caller's mesh do not reach the cached search structures.
    source: where the mesh came from (a path), for messages and provenance.

    Normals are the face normals of the closest face as the mesh's winding defines them
    (outward for a consistently wound closed mesh). On an edge or vertex shared by
    several faces one of them is taken, always the same one for the same point.

    Query (exact, the same answer as a brute force over all faces): faces with an edge
    longer than twice that of a uniform tiling of the mesh's area by as many triangles
    are cut, for the index only, into pieces that tile them (slivers from CAD exports
    cost pieces linear in their length); a KD-tree holds the piece centroids. For each
    point the 24 pieces with the nearest centroids give a distance ``d``; a piece that
    could be closer has its centroid within ``d + r_max`` (``r_max``: the largest
    centroid-to-vertex distance of any piece), so when the 24th centroid lies beyond
    that the answer is final; otherwise the 192 nearest are checked the same way, and
    then every piece in that ball.
    """

    mesh: trimesh.Trimesh
    source: str | None = None
    kind: str = field(default="mesh", init=False, repr=False)
    _cache: dict[str, Any] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        import trimesh
        from scipy.spatial import cKDTree

        if not isinstance(self.mesh, trimesh.Trimesh):
            raise ValueError(
                f"MeshSurface.mesh: expected a trimesh.Trimesh, got {type(self.mesh).__name__}"
                + (f" (from {self.source})" if self.source else "")
            )
        mesh = self.mesh.copy()
        where = f" ({self.source})" if self.source else ""
        if len(mesh.faces) == 0:
            raise ValueError(f"MeshSurface: expected a mesh with faces, got 0 faces{where}")
        if not np.isfinite(mesh.vertices).all():
            raise ValueError(f"MeshSurface: mesh vertices hold NaN or inf{where}")
        object.__setattr__(self, "mesh", mesh)

        tri = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
        n_faces = len(tri)
        area = float(np.asarray(mesh.area_faces).sum())
        # Index pieces: long or large faces are cut (for the search only) so that
        # every piece is small; the pieces tile their face exactly, so the closest point
        # over the pieces is the closest point over the faces.
        # Target: no piece edge beyond twice the edge of a uniform tiling by F triangles.
        max_edge = 2.0 * np.sqrt(area / n_faces) if area > 0 else np.inf
        pieces, parent = _split_to_size(tri, max_edge, max_pieces=max(4 * n_faces, 200_000))
        centroids = pieces.mean(axis=1)
        radii = np.linalg.norm(pieces - centroids[:, None, :], axis=2).max(axis=1)
        cache = {
            "K": _planar_constants(pieces),
            "piece_normals": np.asarray(mesh.face_normals, dtype=np.float64)[parent],
            "parent": parent,
            "tree": cKDTree(centroids),
            "r_max": float(radii.max()),
            "k": min(24, len(pieces)),
            "bvh": _build_bvh(pieces),
        }
        # Does the centroid bound usually settle a query on the surface? Not for meshes
        # of long slivers (r_max large against the centroid spacing): those go to the box
        # tree at once, with a bound from the 4 nearest centroids' pieces.
        k = cache["k"]
        if k < len(pieces):
            probe = centroids[:: max(1, len(pieces) // 256)]
            dk, _ = cache["tree"].query(probe, k=k)
            if np.mean(dk.reshape(len(probe), k)[:, -1] >= cache["r_max"]) < 0.5:
                cache["k"] = min(4, len(pieces))
                cache["bvh_only"] = True
        object.__setattr__(self, "_cache", cache)

    @classmethod
    def from_file(cls, path: str | Path) -> MeshSurface:
        """Load an STL, OBJ or PLY file (metres, object frame).

        Raises FileNotFoundError naming the path when it is missing, ValueError when the
        suffix is not one of those or the file holds no triangle mesh.
        """
        import trimesh

        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(errno.ENOENT, "mesh file not found", str(p))
        if p.suffix.lower() not in MESH_SUFFIXES:
            raise ValueError(
                f"mesh file {p}: expected one of {', '.join(MESH_SUFFIXES)}, got {p.suffix!r}"
            )
        try:
            mesh = trimesh.load(p, force="mesh")
        except Exception as exc:  # trimesh raises many kinds on bad files
            raise ValueError(f"mesh file {p}: could not be read as a mesh ({exc})") from exc
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"mesh file {p}: expected a triangle mesh, found no faces")
        return cls(mesh, source=str(p))

    def closest_points(self, ps_object: ArrayLike) -> tuple[Array, Array]:
        """Exact closest points on the mesh (N, 3) [m] and the closest faces' normals (N, 3)."""
        P = _check_points(ps_object)
        c = self._cache
        n = P.shape[0]
        if n == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        tree, r_max, K, k = c["tree"], c["r_max"], c["K"], c["k"]
        # 1. The k pieces with the nearest centroids: exact distances, an upper bound.
        dk, ik = tree.query(P, k=k)
        dk, ik = dk.reshape(n, k), ik.reshape(n, k)
        d2, qxy = _pair_distances(K, P, np.repeat(np.arange(n), k), ik.ravel())
        d2 = d2.reshape(n, k)
        j = np.argmin(d2, axis=1)  # lowest index among equals: deterministic
        rows = np.arange(n)
        win = rows * k + j
        best_q = _pair_points(K, ik.ravel()[win], qxy[win])
        best_d2 = d2[rows, j]
        best_p = ik[rows, j]
        if k == len(c["parent"]):
            return best_q, c["piece_normals"][best_p]
        # 2. Pieces beyond the k-th centroid are at least dk[-1] - r_max away; where that
        # does not rule them out, descend the box tree with the distance reached so far.
        if c.get("bvh_only"):
            unsure = rows
        else:
            unsure = np.flatnonzero(dk[:, -1] < np.sqrt(best_d2) + r_max)
        if len(unsure) == 0:
            return best_q, c["piece_normals"][best_p]
        owner, cand = _bvh_candidates(c["bvh"], P, unsure, best_d2)
        if len(owner) == 0:
            return best_q, c["piece_normals"][best_p]
        dc, qxy_c = _pair_distances(K, P, owner, cand)
        # per point: smallest distance, then smallest piece index
        order = np.lexsort((cand, dc, owner))
        first = order[np.r_[0, np.flatnonzero(np.diff(owner[order])) + 1]]
        pts = owner[first]
        better = dc[first] < best_d2[pts]
        sel, pts = first[better], pts[better]
        best_q[pts] = _pair_points(K, cand[sel], qxy_c[sel])
        best_d2[pts], best_p[pts] = dc[sel], cand[sel]
        return best_q, c["piece_normals"][best_p]

    def to_trimesh(self) -> trimesh.Trimesh:
        """A copy of the mesh."""
        return self.mesh.copy()

    def characteristic_size(self) -> float:
        """The largest side of the axis-aligned bounding box [m]."""
        return float(np.max(self.mesh.extents))


# ----------------------------------------------------------------------------- specs

_PRIMITIVE_KEYS = {
    "cylinder": ("radius", "height"),
    "box": ("extents",),
    "sphere": ("radius",),
}


def surface_from_spec(
    spec: Mapping[str, Any], *, base_dir: str | Path | None = None, where: str = "surface"
) -> Surface:
    """Build a surface from a scene-file table.

    ``{"primitive": "cylinder", "radius": r, "height": h}``, ``{"primitive": "box",
    "extents": [x, y, z]}``, ``{"primitive": "sphere", "radius": r}`` (metres) or
    ``{"mesh": "path/to/file.stl"}`` (relative paths are taken from ``base_dir``).
    ``where`` names the table in messages. Raises SceneError on an unknown or missing
    key or a bad value, FileNotFoundError for a missing mesh file.
    """
    if not isinstance(spec, Mapping):
        raise SceneError(f"{where}: expected a table, got {type(spec).__name__}")
    has_p, has_m = "primitive" in spec, "mesh" in spec
    if has_p == has_m:
        raise SceneError(
            f"{where}: expected exactly one of 'primitive' or 'mesh', got keys {sorted(spec)}"
        )
    if has_m:
        extra = sorted(set(spec) - {"mesh"})
        if extra:
            raise SceneError(f"{where}: unknown key(s) {extra} beside 'mesh'")
        raw = spec["mesh"]
        if not isinstance(raw, str | Path):
            raise SceneError(f"{where}.mesh: expected a file path, got {raw!r}")
        path = Path(raw)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        try:
            return MeshSurface.from_file(path)
        except ValueError as exc:
            raise SceneError(f"{where}.mesh: {exc}") from exc
    kind = spec["primitive"]
    if not isinstance(kind, str) or kind not in _PRIMITIVE_KEYS:
        raise SceneError(
            f"{where}.primitive: expected one of {sorted(_PRIMITIVE_KEYS)}, got {kind!r}"
        )
    keys = _PRIMITIVE_KEYS[kind]
    missing = [k for k in keys if k not in spec]
    if missing:
        raise SceneError(f"{where}: {kind} needs key(s) {missing}, got keys {sorted(spec)}")
    extra = sorted(set(spec) - set(keys) - {"primitive"})
    if extra:
        raise SceneError(f"{where}: unknown key(s) {extra} for a {kind} (expected {list(keys)})")
    try:
        if kind == "cylinder":
            return Cylinder(spec["radius"], spec["height"])
        if kind == "box":
            return Box(spec["extents"])
        return Sphere(spec["radius"])
    except ValueError as exc:
        raise SceneError(f"{where}: {exc}") from exc
