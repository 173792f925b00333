"""Speed figures of the tactile core, each beside a baseline measured in the same run.

Every figure is a median over repeated calls on this machine. Baselines: a bare numpy Kabsch
(the textbook five lines, no input checks), the paper's reported 13.2 ms per update (C++, ~80
iterations, their machine), and numpy's batched SVD Kabsch for the vectorized fit.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

Row = dict[str, Any]

PAPER_UPDATE_S = 13.2e-3


def _median_time(f: Callable[[], object], *, repeat: int = 7, number: int = 200) -> float:
    """Median over ``repeat`` runs of the mean time of ``number`` calls [s]."""
    f()
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            f()
        runs.append((time.perf_counter() - t0) / number)
    return float(np.median(runs))


def bare_kabsch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The textbook numpy Kabsch with no input checks (the baseline)."""
    cp = P.mean(axis=0)
    cq = Q.mean(axis=0)
    H = (P - cp).T @ (Q - cq)
    U, _S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, cq - R @ cp


def bare_kabsch_batch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """numpy's batched-SVD Kabsch over (B, N, 3), no checks (the batch baseline)."""
    Pc = P - P.mean(axis=1, keepdims=True)
    Qc = Q - Q.mean(axis=1, keepdims=True)
    H = np.matmul(Pc.transpose(0, 2, 1), Qc)
    U, _S, Vt = np.linalg.svd(H)
    V = Vt.transpose(0, 2, 1)
    Ut = U.transpose(0, 2, 1)
    D = np.ones((len(P), 3))
    D[:, 2] = np.sign(np.linalg.det(np.matmul(V, Ut)))
    return np.matmul(V * D[:, None, :], Ut)


def bench_tactile(*, quick: bool = False) -> list[Row]:
    """Measure the estimators, the tracker and the batched fit; return table rows."""
    import trimesh

    from ..episode import TactileSample
    from ..geometry import make_T, rot_z, transform_points
    from .paper import solve_paper
    from .rigid import solve_rigid, solve_rigid_batch
    from .robust import solve_robust
    from .surfaces import Cylinder, MeshSurface
    from .tracker import Tracker

    rng = np.random.default_rng(0)
    number = 50 if quick else 300
    ang = np.radians([0.0, 100.0, 180.0, 260.0])
    P = np.c_[0.03 * np.cos(ang), 0.03 * np.sin(ang), [0.02, -0.015, 0.03, -0.01]]
    T = make_T(rot_z(0.3), [0.01, 0.0, 0.1])
    Q = transform_points(T, P) + rng.normal(scale=1e-3, size=P.shape)

    rows: list[Row] = []
    t_bare = _median_time(lambda: bare_kabsch(P, Q), number=number)
    for name, f in (
        ("solve_paper (4 contacts, Eq 5-13, <=80 it.)", lambda: solve_paper(P, Q)),
        ("solve_rigid (4 contacts, with input checks)", lambda: solve_rigid(P, Q)),
        ("solve_robust (4 contacts, no outlier)", lambda: solve_robust(P, Q)),
    ):
        t = _median_time(f, number=number)
        rows.append(
            {
                "section": "tactile",
                "name": name,
                "value": t * 1e6,
                "unit": "us",
                "baseline_name": "bare numpy Kabsch",
                "baseline_value": t_bare * 1e6,
                "target": "rigid <= 1.0x baseline" if "rigid" in name else "",
                "note": f"paper reports {PAPER_UPDATE_S * 1e3:.1f} ms/update "
                f"({PAPER_UPDATE_S / t:.0f}x this)",
            }
        )

    steps = 400 if quick else 3000
    Ts = [make_T(rot_z(np.radians(25.0) * k / steps), [0.0, 0.0, 0.1]) for k in range(steps + 1)]
    samples = [
        TactileSample(t=1e-3 * k, fingers=("th", "ff", "mf", "rf"), ps_palm=transform_points(Tk, P))
        for k, Tk in enumerate(Ts)
    ]
    cyl = Cylinder(radius=0.03, height=0.12)
    # Two meshes of ~10k faces: a well-shaped one (a 30 mm capsule of 10k near-equilateral
    # faces, like a scanned or remeshed object) and a hard one: the 3 cm cylinder as a
    # 64-section mesh subdivided to 15 mm edges, 10k sliver faces (9:1) as a CAD export
    # gives, which the exact query must cut into ~90k small pieces to index.
    capsule_tm = trimesh.creation.capsule(height=0.06, radius=0.03, count=[72, 72])
    coarse = trimesh.creation.cylinder(radius=0.03, height=0.12, sections=64)
    v, f = trimesh.remesh.subdivide_to_size(coarse.vertices, coarse.faces, max_edge=0.015)
    sliver_tm = trimesh.Trimesh(v, f)

    def mesh_samples(surface: Any) -> tuple[list[TactileSample], np.ndarray]:
        Pm = surface.closest_points(P * 1.0)[0]
        ss = [
            TactileSample(
                t=1e-3 * k, fingers=("th", "ff", "mf", "rf"), ps_palm=transform_points(Tk, Pm)
            )
            for k, Tk in enumerate(Ts)
        ]
        return ss, Pm

    def tracker_latency(surface: Any, mode: str, ss: list[TactileSample]) -> float:
        tr = Tracker(surface, Ts[0], mode=mode)  # type: ignore[arg-type]
        lat = []
        for s in ss:
            t0 = time.perf_counter()
            tr.update(s)
            lat.append(time.perf_counter() - t0)
        return float(np.median(lat[1:]))

    t_solve = _median_time(lambda: solve_rigid(P, Q), number=number)
    for label, surface, mode, ss, target in (
        ("tracker update, cylinder, anchored", cyl, "anchored", samples, "<= 20 us"),
        ("tracker update, cylinder, reproject", cyl, "reproject", samples, "<= 20 us"),
    ):
        t = tracker_latency(surface, mode, ss)
        rows.append(
            {
                "section": "tactile",
                "name": label,
                "value": t * 1e6,
                "unit": "us",
                "baseline_name": "solve_rigid alone",
                "baseline_value": t_solve * 1e6,
                "target": target,
                "note": "",
            }
        )
    for what, tm in (("well-shaped capsule", capsule_tm), ("sliver cylinder", sliver_tm)):
        msurf = MeshSurface(tm)
        ss, Pm = mesh_samples(msurf)
        t = tracker_latency(msurf, "reproject", ss)
        # trimesh's own exact closest-point query on the same 4 points (rtree candidates)
        q = Pm + 5e-4

        def tm_closest(tm: Any = tm, q: np.ndarray = q) -> object:
            return trimesh.proximity.closest_point(tm, q)

        tm_query = _median_time(tm_closest, repeat=5, number=20)
        rows.append(
            {
                "section": "tactile",
                "name": f"tracker update, {len(tm.faces)}-face mesh ({what}), reproject",
                "value": t * 1e6,
                "unit": "us",
                "baseline_name": "trimesh closest_point, 4 points",
                "baseline_value": tm_query * 1e6,
                "target": "<= 200 us (10k faces)",
                "note": f"{len(msurf._cache['parent'])} index pieces",
            }
        )

    B = 50_000 if quick else 200_000
    Pb = rng.normal(scale=0.03, size=(B, 4, 3))
    from scipy.spatial.transform import Rotation

    Rb = Rotation.random(B, random_state=1).as_matrix()
    Qb = np.einsum("bij,bnj->bni", Rb, Pb) + rng.normal(scale=1e-3, size=(B, 4, 3))
    t_batch = _median_time(lambda: solve_rigid_batch(Pb, Qb), repeat=5, number=1)
    t_svd = _median_time(lambda: bare_kabsch_batch(Pb, Qb), repeat=5, number=1)
    rows.append(
        {
            "section": "tactile",
            "name": f"solve_rigid_batch throughput (B={B}, N=4)",
            "value": B / t_batch / 1e6,
            "unit": "M poses/s",
            "baseline_name": "numpy batched-SVD Kabsch",
            "baseline_value": B / t_svd / 1e6,
            "target": ">= 2 M poses/s",
            "note": "",
        }
    )
    try:
        from .sensing import SphereTip, sense_contact, synthesize_wrench
    except ImportError:  # pragma: no cover - sensing is part of the package
        return rows
    tip = SphereTip(radius=0.01)
    p_c = np.array([0.0, 0.006, 0.008])
    F = -p_c / np.linalg.norm(p_c) * 1.5 + np.array([0.2, 0.0, 0.0])
    Fm, Mm = synthesize_wrench(tip, p_c, F, 0.0)
    t_sense = _median_time(lambda: sense_contact(tip, Fm, Mm), number=number)
    rows.append(
        {
            "section": "tactile",
            "name": "Eq 18 contact sensing, sphere tip",
            "value": 1.0 / t_sense,
            "unit": "Hz",
            "baseline_name": "paper (Liu et al.): > 800 Hz",
            "baseline_value": 800.0,
            "target": "",
            "note": "",
        }
    )
    return rows


def _shared_meshes() -> list[Path]:
    """The scanned YCB meshes in ``shared/meshes/ycb`` beside the checkout (none if absent)."""
    d = Path(__file__).resolve().parents[2] / ".." / "shared" / "meshes" / "ycb"
    return sorted(d.glob("*.stl")) if d.is_dir() else []


def bench_estimators(*, quick: bool = False) -> list[Row]:
    """Update latency of every registered estimator (4 contacts) beside ``rigid`` in the same
    run: on a cylinder (closed-form closest points) and on a 16k-face scanned mesh (skipped,
    with a row saying so, when ``shared/meshes/ycb`` is absent); the particle filter's particle
    count in its note. Samples: an object turning 25 deg about its axis under four fingers."""
    from ..episode import TactileSample
    from ..geometry import make_T, rot_z, transform_points
    from .registry import estimator_names, make_estimator
    from .surfaces import Cylinder, MeshSurface

    steps = 150 if quick else 600
    ang = np.radians([0.0, 100.0, 180.0, 260.0])
    P = np.c_[0.03 * np.cos(ang), 0.03 * np.sin(ang), [0.02, -0.015, 0.03, -0.01]]
    Ts = [make_T(rot_z(np.radians(25.0) * k / steps), [0.0, 0.0, 0.1]) for k in range(steps + 1)]
    rng = np.random.default_rng(0)

    def samples(Pm: np.ndarray, surface: Any) -> list[TactileSample]:
        # every contact with its measured normal and a 3 N force (what the physics scenes and
        # the foreign sessions carry), so the default rigid fit runs its normals path
        No = surface.closest_points(Pm)[1]
        out = []
        for k, Tk in enumerate(Ts):
            n_palm = No @ Tk[:3, :3].T
            out.append(
                TactileSample(
                    t=1e-2 * k,
                    fingers=("th", "ff", "mf", "rf"),
                    ps_palm=transform_points(Tk, Pm) + rng.normal(scale=2e-4, size=Pm.shape),
                    normals_palm=n_palm,
                    forces_palm=-3.0 * n_palm,
                )
            )
        return out

    def latency(
        name: str, surface: Any, ss: list[TactileSample], **options: Any
    ) -> tuple[float, dict]:
        est = make_estimator(name, surface, Ts[0], **options)
        lat = []
        extras: dict = {}
        for s in ss:
            t0 = time.perf_counter()
            u = est.update(s)
            lat.append(time.perf_counter() - t0)
            extras = dict(u.extras)
        return float(np.median(lat[1:])), extras

    targets = {
        "slip": "<= 100 us (4 contacts, primitive)",
        "rigid": "<= 100 us (4 contacts, primitive)",
    }
    rows: list[Row] = []
    cyl = Cylinder(radius=0.03, height=0.12)
    ss = samples(P, cyl)
    cases: list[tuple[str, Any, list[TactileSample], dict[str, str]]] = [
        ("cylinder", cyl, ss, targets)
    ]
    meshes = _shared_meshes()
    if meshes:
        ms = MeshSurface.from_file(meshes[0])
        Pm = ms.closest_points(P)[0]
        cases.append(
            (
                f"{meshes[0].stem} scan, {len(ms.to_trimesh().faces)} faces",
                ms,
                samples(Pm, ms),
                {"slip": "<= 500 us (16k-face scan)", "rigid": "<= 500 us (16k-face scan)"},
            )
        )
    else:
        rows.append(
            {
                "section": "estimators",
                "name": "estimators on a scanned mesh",
                "value": None,
                "unit": "us",
                "baseline_name": "",
                "baseline_value": None,
                "target": "",
                "note": "skipped: no shared/meshes/ycb/*.stl beside the checkout",
            }
        )
    for what, surface, ss_, tg in cases:
        # the baseline: the plain point fit (rigid with its normals off), interleaved with the
        # default rigid (adaptive normals) so both see the same machine load
        plain, dflt = [], []
        for _ in range(3):
            plain.append(latency("rigid", surface, ss_, normal_sigma_p=0.0)[0])
            dflt.append(latency("rigid", surface, ss_)[0])
        base, t_rigid = float(np.median(plain)), float(np.median(dflt))
        rows.append(
            {
                "section": "estimators",
                "name": f"rigid, normals off (normal_sigma_p = 0), {what}, 4 contacts",
                "value": base * 1e6,
                "unit": "us",
                "baseline_name": "",
                "baseline_value": None,
                "target": "",
                "note": "the plain point fit",
            }
        )
        for name in estimator_names():
            t, extras = (t_rigid, {}) if name == "rigid" else latency(name, surface, ss_)
            note = f"{t / base:.1f}x plain rigid"
            if "particles" in extras:
                note += f"; {int(extras['particles'])} particles"
            rows.append(
                {
                    "section": "estimators",
                    "name": f"{name} update, {what}, 4 contacts",
                    "value": t * 1e6,
                    "unit": "us",
                    "baseline_name": "plain rigid (same run)",
                    "baseline_value": base * 1e6,
                    "target": tg.get(name, ""),
                    "note": note,
                }
            )
    return rows
