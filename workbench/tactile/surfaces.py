"""Object surfaces and exact closest-point queries (pure: numpy, scipy, trimesh).

The online loop (Fig. 2b, Fig. 4a) gets a finger's object-frame contact by projecting
its palm-frame contact onto the object surface placed at the prior pose: the closest
point on the surface. This module answers that query in the object frame.

- :class:`Cylinder`, :class:`Box`, :class:`Sphere`: closed-form, vectorized over points.
- :class:`MeshSurface`: any triangle mesh, exact, through a KD-tree over face centroids
  with a radius bound that guarantees the true closest face is among the candidates
  (same answer as ``trimesh.proximity.closest_point``, much faster for a few points).

Every query takes ``ps_object`` (N, 3) [m] and returns ``(ps, normals)``: the closest
points on the *boundary* (N, 3) [m] and unit outward normals (N, 3). Points inside the
solid go to the nearest boundary point. Where the normal is not unique (an edge, a
corner, the axis of a cylinder, the centre of a sphere) a deterministic one is chosen,
as each class documents.
"""

from __future__ import annotations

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

    kind: str  # "cylinder" | "box" | "sphere" | "mesh"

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
    dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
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
        P = _check_points(ps_object)
        rho = np.hypot(P[:, 0], P[:, 1])
        on_axis = rho == 0.0
        safe = np.where(on_axis, 1.0, rho)
        ux = np.where(on_axis, 1.0, P[:, 0] / safe)
        uy = np.where(on_axis, 0.0, P[:, 1] / safe)
        q2, n2 = _closest_in_box(
            np.stack([rho, P[:, 2]], axis=1), np.array([self.radius, 0.5 * self.height])
        )
        ps = np.stack([q2[:, 0] * ux, q2[:, 0] * uy, q2[:, 1]], axis=1)
        ns = np.stack([n2[:, 0] * ux, n2[:, 0] * uy, n2[:, 1]], axis=1)
        return ps, ns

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
        r = np.sqrt(np.einsum("ij,ij->i", P, P))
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
def _bisect_to_size(
    tri: Array, max_edge: float, *, max_pieces: int
) -> tuple[Array, NDArray[np.intp]]:
    """Split triangles (F, 3, 3) at the midpoint of their longest edge until no edge is
    longer than ``max_edge`` (or ``max_pieces`` would be exceeded). Returns the pieces
    (P, 3, 3) and each piece's original face index (P,). The pieces tile the faces."""
    parent = np.arange(len(tri))
    while True:
        e = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2)  # edge i: v_i -> v_i+1
        split = e.max(axis=1) > max_edge
        n_split = int(split.sum())
        if n_split == 0 or len(tri) + n_split > max_pieces:
            return tri, parent
        s = tri[split]
        j = e[split].argmax(axis=1)
        order = (j[:, None] + np.arange(3)) % 3
        s = np.take_along_axis(s, order[:, :, None], axis=1)  # longest edge is v0 -> v1
        mid = 0.5 * (s[:, 0] + s[:, 1])
        t1 = np.stack([s[:, 0], mid, s[:, 2]], axis=1)
        t2 = np.stack([mid, s[:, 1], s[:, 2]], axis=1)
        tri = np.concatenate([tri[~split], t1, t2])
        parent = np.concatenate([parent[~split], parent[split], parent[split]])


# Packed per-piece constants (row of 31): origin a (3), in-plane frame e1, e2 and normal
# (9), and for the three edges of the piece in (e1, e2) coordinates: start (6), direction
# (6), outward edge normal (6), 1 / |direction|^2 (3, 0 for a zero-length edge), and a
# 1/0 flag for whether the piece has an interior (zero-area pieces have only edges).
_KA, _KR, _KO, _KD, _KN, _KI, _KF = (
    slice(0, 3),
    slice(3, 12),
    slice(12, 18),
    slice(18, 24),
    slice(24, 30),
    slice(30, 33),
    33,
)


def _planar_constants(tri: Array) -> Array:
    """Per-triangle constants for :func:`_pair_distances` (see the packing above)."""
    a = tri[:, 0]
    ab, ac = tri[:, 1] - a, tri[:, 2] - a
    cr = np.cross(ab, ac)
    twice_area = np.linalg.norm(cr, axis=1)
    lab = np.linalg.norm(ab, axis=1)
    lac = np.linalg.norm(ac, axis=1)
    scale = np.maximum(np.maximum(lab, lac), np.linalg.norm(ac - ab, axis=1))
    flat = twice_area <= 1e-14 * np.maximum(scale, 1e-300) ** 2
    # e1 along ab (or the longest edge / any direction for degenerate pieces)
    longest = np.where((lab >= lac)[:, None], ab, ac)
    e1 = np.where((lab > 0)[:, None] & ~flat[:, None], ab, longest)
    l1 = np.linalg.norm(e1, axis=1)
    e1 = np.where((l1 > 0)[:, None], e1 / np.where(l1 > 0, l1, 1.0)[:, None], [1.0, 0.0, 0.0])
    nrm = cr / np.where(flat, 1.0, twice_area)[:, None]
    if flat.any():  # any unit vector normal to e1
        e = e1[flat]
        helper = np.where((np.abs(e[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        h = np.cross(e, helper)
        nrm[flat] = h / np.linalg.norm(h, axis=1, keepdims=True)
    e2 = np.cross(nrm, e1)
    R = np.stack([e1, e2, nrm], axis=1)  # rows: e1, e2, n
    v = np.einsum("fij,fkj->fki", R[:, :2], tri - a[:, None, :])  # (F, 3, 2) 2D vertices
    starts = v
    dirs = np.roll(v, -1, axis=1) - v  # edge i: v_i -> v_{i+1}
    outward = np.stack([dirs[..., 1], -dirs[..., 0]], axis=-1)  # CCW polygon: (dy, -dx)
    len2 = np.einsum("fij,fij->fi", dirs, dirs)
    inv_len2 = np.where(len2 > 0, 1.0 / np.where(len2 > 0, len2, 1.0), 0.0)
    F = len(tri)
    return np.ascontiguousarray(
        np.column_stack(
            [
                a,
                R.reshape(F, 9),
                starts.reshape(F, 6),
                dirs.reshape(F, 6),
                outward.reshape(F, 6),
                inv_len2,
                (~flat).astype(np.float64),
            ]
        )
    )


def _pair_distances(K: Array, P: Array, pi: NDArray[np.intp], fi: NDArray[np.intp]) -> tuple:
    """Exact squared distances (M,) from points P[pi] to pieces fi, and the closest
    points' in-plane coordinates (M, 2). Height above the piece's plane plus the 2D
    distance to the triangle (0 inside, else the nearest of its three edge segments)."""
    G = K[fi]
    m = len(fi)
    R = G[:, _KR].reshape(m, 3, 3)
    local = np.einsum("mij,mj->mi", R, P[pi] - G[:, _KA])  # (x, y, h)
    xy = local[:, :2]
    X = xy[:, None, :] - G[:, _KO].reshape(m, 3, 2)
    D = G[:, _KD].reshape(m, 3, 2)
    t = np.einsum("mej,mej->me", X, D) * G[:, _KI]
    np.clip(t, 0.0, 1.0, out=t)
    Y = X - t[..., None] * D
    e2 = np.einsum("mej,mej->me", Y, Y)
    je = np.argmin(e2, axis=1)
    rows = np.arange(m)
    inside = (np.einsum("mej,mej->me", X, G[:, _KN].reshape(m, 3, 2)) <= 0.0).all(axis=1)
    inside &= G[:, _KF] > 0.0
    d2 = local[:, 2] ** 2 + np.where(inside, 0.0, e2[rows, je])
    qxy = np.where(inside[:, None], xy, (xy - Y[rows, je]))
    return d2, qxy


def _pair_points(K: Array, fi: NDArray[np.intp], qxy: Array) -> Array:
    """Object-frame points (M, 3) from in-plane coordinates (M, 2) on pieces fi."""
    G = K[fi]
    R = G[:, _KR].reshape(len(fi), 3, 3)
    return G[:, _KA] + np.einsum("mi,mij->mj", qxy, R[:, :2])


@dataclass(frozen=True, eq=False)
class MeshSurface:
    """A triangle mesh surface (object frame, metres), exact closest-point queries.

    mesh: a ``trimesh.Trimesh`` with at least one face; it is copied, so later edits to
    the caller's mesh do not reach the cached search structures.
    source: where the mesh came from (a path), for messages and provenance.

    Normals are the face normals of the closest face as the mesh's winding defines them
    (outward for a consistently wound closed mesh). On an edge or vertex shared by
    several faces the face with the lowest index wins.

    Query (exact, same answer as a brute force over all faces): faces with an edge longer
    than about twice the mean edge are bisected, for the index only, into pieces that
    tile them; a KD-tree holds the piece centroids. For each point the ``k`` pieces with
    the nearest centroids give a distance ``d``; a piece that could be closer has its
    centroid within ``d + r_max`` (``r_max``: the largest centroid-to-vertex distance of
    any piece), so when the k-th centroid lies beyond that the answer is final, otherwise
    every piece in that ball is checked.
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
        # Index pieces: long or large faces are bisected (for the search only) so that
        # every piece is small; the pieces tile their face exactly, so the closest point
        # over the pieces is the closest point over the faces.
        max_edge = 2.0 * np.sqrt(area / n_faces) if area > 0 else np.inf
        pieces, parent = _bisect_to_size(tri, max_edge, max_pieces=max(4 * n_faces, 200_000))
        centroids = pieces.mean(axis=1)
        radii = np.linalg.norm(pieces - centroids[:, None, :], axis=2).max(axis=1)
        cache = {
            "K": _planar_constants(pieces),
            "piece_normals": np.asarray(mesh.face_normals, dtype=np.float64)[parent],
            "parent": parent,
            "tree": cKDTree(centroids),
            "r_max": float(radii.max()),
            "k": int(min(24, len(pieces))),
        }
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
            raise FileNotFoundError(f"mesh file not found: {p}")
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
        tree, r_max, k = c["tree"], c["r_max"], c["k"]
        n_pieces = len(c["parent"])
        dk, ik = tree.query(P, k=k)
        dk, ik = dk.reshape(n, k), ik.reshape(n, k)
        K = c["K"]
        d2, qxy = _pair_distances(K, P, np.repeat(np.arange(n), k), ik.ravel())
        d2 = d2.reshape(n, k)
        j = np.argmin(d2, axis=1)  # lowest index among equals: deterministic
        rows = np.arange(n)
        win = rows * k + j
        best_q = _pair_points(K, ik.ravel()[win], qxy[win])
        best_d2 = d2[rows, j]
        best_p = ik[rows, j]
        if k < n_pieces:
            # Pieces beyond the k nearest centroids are at least dk[-1] - r_max away;
            # where that does not rule them out, check every piece whose centroid lies
            # within best + r_max (the ball that must hold any closer piece).
            bound = np.sqrt(best_d2) + r_max
            unsure = np.flatnonzero(dk[:, -1] < bound)
            if len(unsure):
                lists = tree.query_ball_point(P[unsure], bound[unsure])
                counts = np.fromiter((len(x) for x in lists), dtype=np.intp, count=len(lists))
                cand = np.fromiter(
                    (i for x in lists for i in x), dtype=np.intp, count=int(counts.sum())
                )
                owner = np.repeat(unsure, counts)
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
    if kind not in _PRIMITIVE_KEYS:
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
