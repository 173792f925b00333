"""Closest-point queries on object surfaces, against independent references.

References: trimesh's own proximity query on a fine tessellation of each primitive,
a brute force over every face with trimesh's point-triangle routine, exact surface
samples from each primitive's parametrization, and the closest-point characterization
(q - p is along the normal at q).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial import cKDTree

from workbench.errors import SceneError
from workbench.tactile.surfaces import (
    Box,
    Cylinder,
    MeshSurface,
    Sphere,
    Surface,
    surface_from_spec,
)

# Unit-scale shapes for comparisons with trimesh.proximity.closest_point: it breaks ties
# between faces with an absolute tolerance on *squared* distances (tol.merge = 1e-8),
# which at millimetre distances can return a point that is not the closest. At this
# scale that tolerance is harmless.
CYL = Cylinder(0.5, 1.2)
BOX = Box((1.0, 0.6, 0.3))
SPH = Sphere(0.7)


def _cylinder_samples(c: Cylinder, n: int, rng: np.random.Generator) -> tuple:
    """Exact points on the cylinder's side and caps with their outward normals."""
    th = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(-c.height / 2, c.height / 2, n)
    side = np.column_stack([c.radius * np.cos(th), c.radius * np.sin(th), z])
    n_side = np.column_stack([np.cos(th), np.sin(th), np.zeros(n)])
    r = c.radius * np.sqrt(rng.uniform(0, 1, n)) * 0.999
    s = rng.choice([-1.0, 1.0], n)
    cap = np.column_stack([r * np.cos(th), r * np.sin(th), s * c.height / 2])
    n_cap = np.column_stack([np.zeros(n), np.zeros(n), s])
    return np.vstack([side, cap]), np.vstack([n_side, n_cap])


def _box_samples(b: Box, n: int, rng: np.random.Generator) -> tuple:
    h = 0.5 * np.asarray(b.extents)
    axis = rng.integers(0, 3, n)
    s = rng.choice([-1.0, 1.0], n)
    ps = rng.uniform(-1, 1, (n, 3)) * h * 0.999
    rows = np.arange(n)
    ps[rows, axis] = s * h[axis]
    ns = np.zeros((n, 3))
    ns[rows, axis] = s
    return ps, ns


def _sphere_samples(sp: Sphere, n: int, rng: np.random.Generator) -> tuple:
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return sp.radius * u, u


SAMPLERS = [(CYL, _cylinder_samples), (BOX, _box_samples), (SPH, _sphere_samples)]


def _reference_mesh(surface: Surface) -> tuple[trimesh.Trimesh, float]:
    """A fine tessellation and a bound on its distance from the true surface."""
    if isinstance(surface, Cylinder):
        sections = 512
        return (
            trimesh.creation.cylinder(surface.radius, surface.height, sections=sections),
            surface.radius * (1 - np.cos(np.pi / sections)) + 1e-12,
        )
    if isinstance(surface, Box):
        return trimesh.creation.box(extents=surface.extents), 1e-12
    m = trimesh.creation.icosphere(subdivisions=5, radius=surface.radius)
    return m, surface.radius - np.linalg.norm(m.triangles_center, axis=1).min() + 1e-12


def _inside(surface: Surface, ps: np.ndarray) -> np.ndarray:
    if isinstance(surface, Cylinder):
        return (np.hypot(ps[:, 0], ps[:, 1]) < surface.radius) & (
            np.abs(ps[:, 2]) < surface.height / 2
        )
    if isinstance(surface, Box):
        return (np.abs(ps) < 0.5 * np.asarray(surface.extents)).all(axis=1)
    return np.linalg.norm(ps, axis=1) < surface.radius


def _on_surface_residual(surface: Surface, q: np.ndarray) -> np.ndarray:
    """Distance-like residual of points q from the exact boundary (0 on it)."""
    if isinstance(surface, Cylinder):
        dr = np.hypot(q[:, 0], q[:, 1]) - surface.radius
        dz = np.abs(q[:, 2]) - surface.height / 2
        return np.abs(np.maximum(dr, dz))  # boundary of {dr <= 0, dz <= 0}
    if isinstance(surface, Box):
        return np.abs((np.abs(q) - 0.5 * np.asarray(surface.extents)).max(axis=1))
    return np.abs(np.linalg.norm(q, axis=1) - surface.radius)


@pytest.mark.parametrize("surface", [CYL, BOX, SPH], ids=["cylinder", "box", "sphere"])
def test_primitive_distances_agree_with_trimesh_on_fine_mesh(surface):
    rng = np.random.default_rng(1)
    size = surface.characteristic_size()
    ps = rng.uniform(-1.0, 1.0, (400, 3)) * size
    q, n = surface.closest_points(ps)
    mesh, tess = _reference_mesh(surface)
    _, d_ref, _ = trimesh.proximity.closest_point(mesh, ps)
    d = np.linalg.norm(q - ps, axis=1)
    np.testing.assert_allclose(d, d_ref, atol=tess + 1e-9, rtol=0)


@pytest.mark.parametrize(("surface", "sampler"), SAMPLERS, ids=["cylinder", "box", "sphere"])
def test_points_on_surface_map_to_themselves_with_their_normal(surface, sampler):
    ps, ns_true = sampler(surface, 200, np.random.default_rng(2))
    q, n = surface.closest_points(ps)
    np.testing.assert_allclose(q, ps, atol=1e-15)
    np.testing.assert_allclose(n, ns_true, atol=1e-12)


@pytest.mark.parametrize(("surface", "sampler"), SAMPLERS, ids=["cylinder", "box", "sphere"])
def test_no_exact_surface_sample_is_closer(surface, sampler):
    """Optimality against dense exact samples of the true surface (not a tessellation)."""
    rng = np.random.default_rng(3)
    samples, _ = sampler(surface, 20000, rng)
    ps = rng.uniform(-1.0, 1.0, (200, 3)) * surface.characteristic_size()
    q, _ = surface.closest_points(ps)
    d = np.linalg.norm(q - ps, axis=1)
    d_samples, _ = cKDTree(samples).query(ps)
    assert (d <= d_samples + 1e-12).all()
    assert _on_surface_residual(surface, q).max() < 1e-12


def _check_characterization(surface: Surface, ps: np.ndarray) -> None:
    """Closest point q of p on a convex body: p - q = +|p - q| n outside, -|p - q| n inside."""
    q, n = surface.closest_points(ps)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    assert _on_surface_residual(surface, q).max() < 1e-12
    sign = np.where(_inside(surface, ps), -1.0, 1.0)
    d = np.linalg.norm(ps - q, axis=1)
    np.testing.assert_allclose(ps - q, (sign * d)[:, None] * n, atol=1e-12)
    # outward: the support plane at q leaves the origin (inside every body here) behind
    assert (np.einsum("ij,ij->i", n, q) > 0).all()


coords = arrays(
    np.float64,
    (8, 3),
    elements=st.floats(-2.0, 2.0, allow_nan=False, allow_subnormal=False),
)


@settings(max_examples=60, deadline=None)
@given(ps=coords)
def test_hypothesis_cylinder_characterization(ps):
    _check_characterization(CYL, ps)


@settings(max_examples=60, deadline=None)
@given(ps=coords)
def test_hypothesis_box_characterization(ps):
    _check_characterization(BOX, ps)


@settings(max_examples=60, deadline=None)
@given(ps=coords)
def test_hypothesis_sphere_characterization(ps):
    _check_characterization(SPH, ps)


def test_inside_points_go_to_the_nearest_face():
    q, n = CYL.closest_points([[0.45, 0.0, 0.1], [0.0, 0.1, 0.55], [0.0, 0.0, -0.3]])
    np.testing.assert_allclose(q, [[0.5, 0, 0.1], [0, 0.1, 0.6], [0, 0, -0.6]], atol=1e-15)
    np.testing.assert_allclose(n, [[1, 0, 0], [0, 0, 1], [0, 0, -1]], atol=1e-15)
    q, n = BOX.closest_points([[0.1, 0.05, 0.0], [0.45, 0.0, 0.0]])
    np.testing.assert_allclose(q, [[0.1, 0.05, 0.15], [0.5, 0.0, 0.0]])
    np.testing.assert_allclose(n, [[0, 0, 1], [1, 0, 0]])


def test_deterministic_choices_on_axis_centre_edges():
    # cylinder centre: side (0.5 away) vs caps (0.6): side, radial direction +x
    q, n = CYL.closest_points([[0.0, 0.0, 0.0], [0.0, 0.0, 0.9]])
    np.testing.assert_allclose(q, [[0.5, 0, 0], [0, 0, 0.6]])
    np.testing.assert_allclose(n, [[1, 0, 0], [0, 0, 1]])
    # on the rim: the side wins; outside the rim: normal from q to p
    q, n = CYL.closest_points([[0.5, 0.0, 0.6], [0.6, 0.0, 0.7]])
    np.testing.assert_allclose(q, [[0.5, 0, 0.6], [0.5, 0, 0.6]])
    np.testing.assert_allclose(n, [[1, 0, 0], [np.sqrt(0.5), 0, np.sqrt(0.5)]])
    # box centre: nearest face is z (0.15); a cube centre takes x, the + side
    q, n = Box((1, 1, 1)).closest_points([[0.0, 0.0, 0.0]])
    np.testing.assert_allclose(q, [[0.5, 0, 0]])
    np.testing.assert_allclose(n, [[1, 0, 0]])
    q, n = BOX.closest_points([[0.7, 0.4, 0.25]])  # outside a corner
    np.testing.assert_allclose(q, [[0.5, 0.3, 0.15]])
    np.testing.assert_allclose(n[0], np.array([0.2, 0.1, 0.1]) / np.sqrt(0.06))
    q, n = SPH.closest_points([[0.0, 0.0, 0.0]])
    np.testing.assert_allclose(q, [[0, 0, 0.7]])
    np.testing.assert_allclose(n, [[0, 0, 1]])


def test_empty_and_bad_query_input():
    q, n = CYL.closest_points(np.zeros((0, 3)))
    assert q.shape == (0, 3) and n.shape == (0, 3)
    with pytest.raises(ValueError, match=r"\(N, 3\).*\(3,\)"):
        SPH.closest_points([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="rows \\[1\\]"):
        BOX.closest_points([[0, 0, 0], [np.nan, 0, 0]])


@pytest.mark.parametrize(
    "make",
    [
        lambda: Cylinder(-1.0, 1.0),
        lambda: Cylinder(1.0, 0.0),
        lambda: Cylinder(float("nan"), 1.0),
        lambda: Sphere(float("inf")),
        lambda: Sphere("big"),
        lambda: Box((1.0, 2.0)),
        lambda: Box((1.0, -2.0, 1.0)),
    ],
)
def test_bad_sizes_raise_value_error(make):
    with pytest.raises(ValueError, match="expected"):
        make()


def test_values_protocol_sizes_and_meshes():
    for s in (CYL, BOX, SPH):
        assert isinstance(s, Surface)
    assert (CYL.kind, BOX.kind, SPH.kind) == ("cylinder", "box", "sphere")
    assert CYL.characteristic_size() == 1.0
    assert BOX.characteristic_size() == 1.0
    assert SPH.characteristic_size() == 1.4
    assert Box([1, 0.6, 0.3]) == BOX  # frozen values compare by value
    np.testing.assert_allclose(CYL.to_trimesh().volume, np.pi * 0.25 * 1.2, rtol=2e-3)
    np.testing.assert_allclose(BOX.to_trimesh().volume, 0.18, rtol=1e-12)
    np.testing.assert_allclose(SPH.to_trimesh().volume, 4 / 3 * np.pi * 0.7**3, rtol=1e-2)
    for s in (CYL, BOX, SPH):
        assert s.to_trimesh().is_watertight


# ------------------------------------------------------------------------------ meshes


def _brute_force(mesh: trimesh.Trimesh, ps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest point over every face with trimesh's point-triangle routine."""
    F = len(mesh.faces)
    best_q = np.empty_like(ps)
    best_d = np.empty(len(ps))
    for i, p in enumerate(ps):
        qs = trimesh.triangles.closest_point(mesh.triangles, np.tile(p, (F, 1)))
        d = np.linalg.norm(qs - p, axis=1)
        j = int(np.argmin(d))
        best_q[i], best_d[i] = qs[j], d[j]
    return best_q, best_d


MESHES = {
    "torus_10k": lambda: trimesh.creation.torus(0.03, 0.01, major_sections=100, minor_sections=50),
    "icosphere_20k": lambda: trimesh.creation.icosphere(subdivisions=5, radius=0.03),
    # long, thin side faces: the case a centroid index handles worst
    "cylinder_thin_faces": lambda: trimesh.creation.cylinder(0.03, 0.1, sections=256),
    # 10k slivers 0.08 mm wide: too many to cut, answered by the box tree alone
    "cylinder_10k_slivers": lambda: trimesh.creation.cylinder(0.03, 0.12, sections=2500),
    "box_12": lambda: trimesh.creation.box((0.1, 0.05, 0.02)),
}


@pytest.mark.parametrize("name", sorted(MESHES))
def test_mesh_closest_points_are_exact_against_brute_force(name):
    mesh = MESHES[name]()
    surface = MeshSurface(mesh)
    rng = np.random.default_rng(4)
    far = rng.normal(scale=0.04, size=(40, 3))
    near = mesh.sample(40, seed=5) + rng.normal(scale=0.001, size=(40, 3))
    on = mesh.sample(20, seed=6)
    ps = np.vstack([far, near, on])
    q, n = surface.closest_points(ps)
    q_ref, d_ref = _brute_force(mesh, ps)
    np.testing.assert_allclose(np.linalg.norm(q - ps, axis=1), d_ref, atol=1e-14, rtol=0)
    np.testing.assert_allclose(q, q_ref, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    if name == "cylinder_10k_slivers":  # the box-tree-only path is the one exercised
        assert surface._cache.get("bvh_only")


def test_mesh_agrees_with_trimesh_proximity_at_unit_scale():
    mesh = trimesh.creation.torus(1.0, 0.35, major_sections=100, minor_sections=50)
    assert len(mesh.faces) == 10000
    surface = MeshSurface(mesh)
    ps = np.random.default_rng(7).uniform(-1.5, 1.5, (300, 3))
    q, n = surface.closest_points(ps)
    q_ref, d_ref, f_ref = trimesh.proximity.closest_point(mesh, ps)
    np.testing.assert_allclose(np.linalg.norm(q - ps, axis=1), d_ref, atol=1e-12, rtol=0)
    np.testing.assert_allclose(q, q_ref, atol=1e-9)


def test_mesh_normals_are_outward_face_normals():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.03)
    surface = MeshSurface(mesh)
    ps = np.random.default_rng(8).normal(scale=0.03, size=(200, 3))
    q, n = surface.closest_points(ps)
    assert (np.einsum("ij,ij->i", n, q) > 0).all()
    # the normal is the face normal of a face that holds q
    F = len(mesh.faces)
    for qi, ni in zip(q, n, strict=True):
        on_face = trimesh.triangles.closest_point(mesh.triangles, np.tile(qi, (F, 1)))
        holders = np.flatnonzero(np.linalg.norm(on_face - qi, axis=1) < 1e-12)
        assert np.isclose(mesh.face_normals[holders] @ ni, 1.0, atol=1e-12).any()


def test_mesh_with_degenerate_faces_is_still_exact():
    mesh = trimesh.creation.box((0.1, 0.05, 0.02))
    v = np.vstack([mesh.vertices, [[0.2, 0.0, 0.0]]])
    f = np.vstack([mesh.faces, [[0, 0, 1], [0, 1, 1], [8, 8, 8]]])  # segment, point faces
    bad = trimesh.Trimesh(v, f, process=False)
    surface = MeshSurface(bad)
    ps = np.random.default_rng(9).normal(scale=0.1, size=(60, 3))
    q, _ = surface.closest_points(ps)
    _, d_ref = _brute_force(bad, ps)
    np.testing.assert_allclose(np.linalg.norm(q - ps, axis=1), d_ref, atol=1e-14, rtol=0)


def test_mesh_is_copied_and_validated():
    mesh = trimesh.creation.box((1.0, 1.0, 1.0))
    surface = MeshSurface(mesh, source="box.stl")
    mesh.vertices *= 2.0  # the caller's edit must not reach the cached index
    q, _ = surface.closest_points([[2.0, 0.0, 0.0]])
    np.testing.assert_allclose(q, [[0.5, 0.0, 0.0]], atol=1e-15)
    assert surface.kind == "mesh" and surface.characteristic_size() == 1.0
    assert surface.to_trimesh() is not surface.mesh
    with pytest.raises(ValueError, match="expected a trimesh.Trimesh"):
        MeshSurface("box.stl")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="0 faces"):
        MeshSurface(trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int)))


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_mesh_from_file_round_trip(tmp_path, suffix):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.02)
    path = tmp_path / f"ball{suffix}"
    mesh.export(path)
    surface = MeshSurface.from_file(path)
    assert surface.source == str(path)
    ps = np.random.default_rng(10).normal(scale=0.03, size=(30, 3))
    q, _ = surface.closest_points(ps)
    _, d_ref = _brute_force(mesh, ps)
    np.testing.assert_allclose(np.linalg.norm(q - ps, axis=1), d_ref, atol=1e-7)


def test_mesh_from_file_errors(tmp_path):
    missing = tmp_path / "nope.stl"
    with pytest.raises(FileNotFoundError, match="nope.stl"):
        MeshSurface.from_file(missing)
    junk = tmp_path / "junk.stl"
    junk.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="junk.stl"):
        MeshSurface.from_file(junk)
    other = tmp_path / "cloud.xyz"
    other.write_text("0 0 0\n")
    with pytest.raises(ValueError, match=r"\.stl, \.obj, \.ply"):
        MeshSurface.from_file(other)


# ------------------------------------------------------------------------------- specs


def test_surface_from_spec_primitives_and_mesh(tmp_path):
    assert surface_from_spec({"primitive": "cylinder", "radius": 0.5, "height": 1.2}) == CYL
    assert surface_from_spec({"primitive": "box", "extents": [1.0, 0.6, 0.3]}) == BOX
    assert surface_from_spec({"primitive": "sphere", "radius": 0.7}) == SPH
    trimesh.creation.box((1.0, 1.0, 1.0)).export(tmp_path / "cube.stl")
    s = surface_from_spec({"mesh": "cube.stl"}, base_dir=tmp_path)
    assert isinstance(s, MeshSurface) and s.characteristic_size() == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("spec", "pattern"),
    [
        ({"primitive": "cone", "radius": 1.0}, "cone"),
        ({"primitive": "cylinder", "radius": 1.0}, r"needs key\(s\) \['height'\]"),
        ({"primitive": "sphere", "radius": 1.0, "colour": "red"}, "colour"),
        ({"primitive": "sphere", "radius": -1.0}, "positive"),
        ({"primitive": "box", "extents": [1, 2]}, "3 side lengths"),
        ({"radius": 1.0}, "exactly one of"),
        ({"primitive": "sphere", "mesh": "a.stl"}, "exactly one of"),
        ({"mesh": 3}, "file path"),
        ("cylinder", "expected a table"),
    ],
)
def test_surface_from_spec_errors(spec, pattern):
    with pytest.raises(SceneError, match=pattern) as info:
        surface_from_spec(spec, where="scene.toml [object]")
    assert "scene.toml [object]" in str(info.value)


def test_surface_from_spec_missing_mesh_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="gone.stl"):
        surface_from_spec({"mesh": "gone.stl"}, base_dir=tmp_path)


def test_small_n_paths_match_the_vectorized_ones():
    """The Python-float path for a few points gives the numpy path's answer, ties included."""
    import numpy as np

    from workbench.tactile.surfaces import SMALL_N, Box, Cylinder

    rng = np.random.default_rng(3)
    cyl = Cylinder(radius=0.03, height=0.1)
    box = Box(extents=(0.04, 0.06, 0.08))
    special = np.array(
        [
            [0, 0, 0],
            [0, 0, 0.05],
            [0.03, 0, 0.05],
            [0.03, 0, 0],
            [0, 0, -0.2],
            [0.02, 0.02, 0.0],
            [0.02, 0.03, 0.04],
            [0.0, 0.0, 0.01],
            [0.01, 0.01, 0.01],
            [-0.02, -0.03, -0.04],
        ],
        dtype=float,
    )
    clouds = [special[:SMALL_N], special[SMALL_N:]] + [
        rng.normal(scale=s, size=(int(rng.integers(1, SMALL_N + 1)), 3))
        for s in (0.005, 0.02, 0.1)
        for _ in range(50)
    ]
    for surf in (cyl, box):
        for P in clouds:
            small = surf.closest_points(P)
            # more than SMALL_N points take the numpy path; compare row by row
            big = surf.closest_points(np.vstack([P] * (SMALL_N // len(P) + 1)))
            np.testing.assert_allclose(small[0], big[0][: len(P)], atol=1e-15)
            np.testing.assert_allclose(small[1], big[1][: len(P)], atol=1e-15)
