"""Marker corners from every black-to-white edge, and a fingertip-covered marker's free edges
in the set's joint fit (``workbench.vision.markerset``: ``marker_edge_samples``,
``inner_edge_corners``, ``partial_corners``, ``MarkerSetEstimator(partial=, inner_edges=)``).

Ground truth: the true corners of a marker drawn by OpenCV's ``warpPerspective`` at 4x the
resolution and area-averaged down (``synthetic_view`` of tests/test_vision.py, no workbench
rendering), and the workbench renderer's own poses for the set (marked ``render``).
"""

from __future__ import annotations

import numpy as np
import pytest

from workbench.geometry import make_T, rot_x, rot_y, rot_z, rotation_error_deg
from workbench.markers import aruco_dictionary


def _pattern(dictionary="DICT_4X4_50", marker_id=7):
    dic = aruco_dictionary(dictionary)
    b = int(dic.markerSize)
    return np.asarray(dic.getBitsFromByteList(dic.bytesList[marker_id : marker_id + 1], b))


def _srgb(img):
    """The image as a camera's sRGB output of a linear-light scene (every edge's blur, then
    the gamma: black squares look smaller, as on the renders and real cameras)."""
    lin = img.astype(np.float64) / 255.0
    enc = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    return np.clip(255.0 * enc + 0.5, 0, 255).astype(np.uint8)


def _blurred_view(camera, marker, T, *, sigma=0.6, seed=0, gamma=True):
    import cv2
    from test_vision import synthetic_view

    # grey levels as linear light (dark 20, light 200), blurred by the lens, then encoded
    img = synthetic_view(camera, marker, T, bg=200, ss=4).astype(np.float64)
    img = 20.0 + img * (180.0 / 255.0)
    img = cv2.GaussianBlur(img, (0, 0), sigma)
    img += np.random.default_rng(seed).normal(0.0, 0.8, img.shape)
    img = np.clip(img, 0, 255).astype(np.uint8)
    return _srgb(img) if gamma else img


def test_edge_samples_are_every_black_white_module_edge_of_the_pattern():
    """The samples against a count of colour changes between neighbouring modules of the
    marker (the pattern inside a black border inside a white quiet zone), and every normal
    pointing from a black module to a white one."""
    from workbench.vision.markerset import marker_edge_samples

    for dictionary, mid in (("DICT_4X4_50", 7), ("DICT_5X5_100", 42), ("DICT_APRILTAG_36h11", 3)):
        pat = _pattern(dictionary, mid)
        M, N, n = marker_edge_samples(pat)
        assert n == pat.shape[0] + 2
        grid = np.ones((n + 2, n + 2), dtype=int)  # 1 white (quiet zone), 0 black
        grid[1:-1, 1:-1] = 0
        grid[2:-2, 2:-2] = pat
        changes = int((np.diff(grid, axis=0) != 0).sum() + (np.diff(grid, axis=1) != 0).sum())
        assert len(M) == 3 * changes
        assert np.allclose(np.linalg.norm(N, axis=1), 1.0)

        def colour(p, grid=grid):  # module (x, y) of the square -> the padded grid's cell
            return grid[np.floor(p[:, 1]).astype(int) + 1, np.floor(p[:, 0]).astype(int) + 1]

        assert np.all(colour(M - 0.25 * N) == 0)  # black behind the edge
        assert np.all(colour(M + 0.25 * N) == 1)  # white in front


@pytest.mark.parametrize("gamma", [True, False])
def test_corners_from_every_edge_beat_the_edge_lines_on_a_blurred_gamma_view(gamma):
    """Views at random poses, blurred and (``gamma``) sRGB-encoded so every black square
    looks smaller: the corners from all the marker's edges (homography + one edge shift) are
    nearer the true corners than the border's edge lines are, and within 0.06 px RMS."""
    from test_vision import _camera, _marker, _true_corners

    from workbench.vision import ArucoEstimator
    from workbench.vision.aruco import detect_markers, make_detector
    from workbench.vision.markerset import inner_edge_corners, marker_edge_samples

    cam, mk = _camera(0.4), _marker(0.024)
    est = ArucoEstimator(cam, mk)
    det = make_detector(mk.dictionary, refine="edges")
    samples = marker_edge_samples(_pattern(mk.dictionary, mk.id))
    rng = np.random.default_rng(5)
    e_line, e_all, deltas = [], [], []
    for k in range(10):
        T = make_T(
            rot_z(np.radians(rng.uniform(-30, 30)))
            @ rot_x(np.radians(rng.uniform(-35, 35)))
            @ rot_y(np.radians(rng.uniform(-20, 20))),
            rng.uniform(-0.03, 0.03, 3),
        )
        img = _blurred_view(cam, mk, T, seed=k, gamma=gamma)
        ids, corners = detect_markers(det, img, None)
        assert mk.id in ids.tolist()
        fit = est.fitter.fit(img, corners[ids.tolist().index(mk.id)])
        assert fit is not None
        got = inner_edge_corners(img, fit.corners_ideal, est.lens, samples)
        assert got is not None
        truth = _true_corners(cam, mk, T)
        e_line.append(np.linalg.norm(fit.corners_ideal - truth, axis=1))
        e_all.append(np.linalg.norm(got[0] - truth, axis=1))
        deltas.append(got[1])
    rms_line = float(np.sqrt(np.mean(np.square(e_line))))
    rms_all = float(np.sqrt(np.mean(np.square(e_all))))
    assert rms_all < 0.06, (rms_all, rms_line)
    assert rms_all < rms_line, (rms_all, rms_line)
    if gamma:  # the encoded blur pulls every edge towards its black side
        assert np.median(deltas) > 0.03, deltas
    else:
        assert abs(float(np.median(deltas))) < 0.03, deltas


def test_corners_of_a_marker_with_a_fingertip_over_a_corner():
    """A grey disc over one corner of the marker (its border there hidden, as a fingertip
    does): the single-marker checks reject it (edges); the robust edge lines, moved out by
    the edge shift a whole marker of the same view measures, give corners away from the disc
    within 0.5 px, and from those every edge the disc leaves free gives all four corners, the
    hidden one included, within 0.12 px of the truth (the edge-line corners: 0.8-1 px off
    at the hidden corner)."""
    import cv2
    from test_vision import _camera, _marker, _true_corners

    from workbench.vision import ArucoEstimator
    from workbench.vision.aruco import check_marker, detect_markers, estimate_noise, make_detector
    from workbench.vision.markerset import (
        inner_edge_corners,
        marker_edge_samples,
        partial_corners,
    )

    cam, mk = _camera(0.4), _marker(0.024)
    est = ArucoEstimator(cam, mk)
    det = make_detector(mk.dictionary, refine="edges")
    samples = marker_edge_samples(_pattern(mk.dictionary, mk.id))
    n_ok = 0
    for k, (ax, ay) in enumerate([(10, 5), (-15, 20), (25, -10), (0, 30)]):
        T = make_T(rot_x(np.radians(ax)) @ rot_z(np.radians(ay)), [0.004 * k, 0.0, 0.003])
        clean = _blurred_view(cam, mk, T, seed=k)
        truth = _true_corners(cam, mk, T)
        ids, corners = detect_markers(det, clean, None)
        whole = est.fitter.fit(clean, corners[ids.tolist().index(mk.id)])
        shift = inner_edge_corners(clean, whole.corners_ideal, est.lens, samples)[1]
        side = float(np.linalg.norm(truth[1] - truth[0]))
        covered = k % 4  # a different corner each time
        centre = truth[covered] + 0.2 * (truth[covered] - truth.mean(axis=0))
        img = clean.copy()
        cv2.circle(
            img,
            (int(round(centre[0] * 16)), int(round(centre[1] * 16))),
            int(round(0.25 * side * 16)),
            (150, 150, 150),
            -1,
            lineType=cv2.LINE_AA,
            shift=4,
        )
        ids, corners = detect_markers(det, img, None)
        if mk.id not in ids.tolist():
            continue  # the detector lost it: nothing to recover from
        c = corners[ids.tolist().index(mk.id)]
        fit = est.fitter.fit(img, c)
        if fit is not None:
            noise = estimate_noise(img, est._roi_box(img.shape, c, 0.25))
            assert check_marker(fit, img.shape, noise_levels=noise)[0] == "edges"
        got = partial_corners(img, c, est.lens, est.fitter.bits, shift_px=shift)
        assert got is not None
        pc, sig = got
        trusted = sig <= 0.1
        assert trusted.sum() >= 2
        assert np.all(np.linalg.norm(pc[trusted] - truth[trusted], axis=1) < 0.5)
        seed = np.where(trusted[:, None], pc, est.lens.undistort(c))
        ref = inner_edge_corners(img, seed, est.lens, samples, rounds=4)
        assert ref is not None
        err = np.linalg.norm(ref[0] - truth, axis=1)
        assert err.max() < 0.12, (k, err)
        n_ok += 1
    assert n_ok >= 3


def _cover_corner(img, corners, k, frac=0.25):
    """Paint a grey disc over corner ``k`` of the marker whose corners are ``corners``."""
    import cv2

    side = float(np.linalg.norm(corners[1] - corners[0]))
    centre = corners[k] + 0.2 * (corners[k] - corners.mean(axis=0))
    out = img.copy()
    cv2.circle(
        out,
        (int(round(centre[0] * 16)), int(round(centre[1] * 16))),
        int(round(frac * side * 16)),
        (170, 140, 120),
        -1,
        lineType=cv2.LINE_AA,
        shift=4,
    )
    return out


@pytest.mark.render
def test_set_uses_a_covered_markers_free_edges_and_stays_near_the_truth():
    """Rendered cube with five markers (the renderer's poses the truth), one seen marker per
    frame covered at a corner: that marker is rejected by its own checks, joins the fit as
    ``markers_partial``, and the set's pose is within 0.5 deg / 3 mm of the truth, no worse
    on average than without it (``partial=False``) by more than 0.05 deg / 0.2 mm."""
    from test_markerset import _box_set, _poses, _render_set

    from workbench.vision.markerset import MarkerSetEstimator

    surf, ms = _box_set(size=0.02)
    poses = _poses(16, 11)
    cam, frames = _render_set(ms, surf, poses, noise_std=0.5)
    e_with, e_without, n_partial = [], [], 0
    d_with, d_without = [], []
    for i, (T, f) in enumerate(zip(poses, frames, strict=True)):
        base = MarkerSetEstimator(cam, ms, prior=T, partial=False).estimate(f.rgb, t=0.0)
        if base.status != "ok" or len(base.markers_used) < 3:
            continue
        # cover the largest seen marker (the one that holds most of the pose) at a corner
        areas = [float(np.ptp(c, axis=0).prod()) for c in np.asarray(base.corners_all_px)]
        j = int(np.argmax(areas))
        img = _cover_corner(f.rgb, np.asarray(base.corners_all_px)[j], i % 4)
        covered_id = base.markers_seen[j]
        a = MarkerSetEstimator(cam, ms, prior=T).estimate(img, t=0.0)
        b = MarkerSetEstimator(cam, ms, prior=T, partial=False).estimate(img, t=0.0)
        assert a.status == "ok" and b.status == "ok"
        if covered_id in b.markers_used:
            continue  # its own checks did not see the disc
        assert covered_id not in a.markers_used
        if covered_id in a.markers_partial:
            n_partial += 1
        e_with.append(rotation_error_deg(a.T_palm_object[:3, :3], T[:3, :3]))
        e_without.append(rotation_error_deg(b.T_palm_object[:3, :3], T[:3, :3]))
        d_with.append(np.linalg.norm(a.T_palm_object[:3, 3] - T[:3, 3]))
        d_without.append(np.linalg.norm(b.T_palm_object[:3, 3] - T[:3, 3]))
    assert max(d_with) < 3e-3, d_with  # (the distance: 0.1 % of 0.35 m)
    assert np.mean(d_with) <= np.mean(d_without) + 2e-4, (d_with, d_without)
    assert n_partial >= 3, n_partial
    assert max(e_with) < 0.5, e_with
    assert np.mean(e_with) <= np.mean(e_without) + 0.05, (e_with, e_without)


@pytest.mark.render
def test_inner_edges_off_gives_the_edge_line_corners_to_the_joint_fit():
    """With ``inner_edges`` and ``partial`` off the set's joint fit takes the edge-line
    corners (the fit as before); with them on the pose stays within 0.5 deg of the truth
    on clean rendered frames and is on average no worse than off by more than 0.02 deg."""
    from test_markerset import _box_set, _poses, _render_set

    from workbench.vision.markerset import MarkerSetEstimator

    surf, ms = _box_set()
    poses = _poses(10, 4)
    cam, frames = _render_set(ms, surf, poses)
    on, off = [], []
    for T, f in zip(poses, frames, strict=True):
        a = MarkerSetEstimator(cam, ms, prior=T).estimate(f.rgb, t=0.0)
        b = MarkerSetEstimator(cam, ms, prior=T, inner_edges=False, partial=False).estimate(
            f.rgb, t=0.0
        )
        assert a.status == "ok" and b.status == "ok"
        on.append(rotation_error_deg(a.T_palm_object[:3, :3], T[:3, :3]))
        off.append(rotation_error_deg(b.T_palm_object[:3, :3], T[:3, :3]))
    assert max(on) < 0.5, on
    assert np.mean(on) <= np.mean(off) + 0.02, (on, off)


@pytest.mark.render
@pytest.mark.parametrize("lens_kind", ["ideal", "five", "eight"])
def test_compiled_all_edges_fit_is_the_numpy_fit(lens_kind):
    """The compiled all-edges fit (``inner_edge_corners_many``, ``inner_edge_corners``) gives
    the numpy fit's corners, edge shift, RMS and sample count (tests/_ref_edges.py, the code
    before the kernels) within 1e-9 px, on rendered marker-set frames through an ideal lens,
    a 5-coefficient lens (the kernel's own distortion) and an 8-coefficient one
    (``Lens.distort``), on RGB and grey images, for 2 and 4 rounds; and the corners are
    nearer the renderer's true corners than the edge-line corners on average."""
    import dataclasses

    import cv2
    from _ref_edges import inner_edge_corners_many as ref_many
    from _ref_edges import partial_corners as ref_partial
    from test_markerset import _box_set, _poses, _render_set

    from workbench.geometry import inv_T
    from workbench.render.realcam import RealCameraModel
    from workbench.vision.aruco import detect_markers, make_detector
    from workbench.vision.markerset import (
        MarkerSetEstimator,
        inner_edge_corners,
        inner_edge_corners_many,
        partial_corners,
        set_corners_object,
    )

    surf, ms = _box_set()
    poses = _poses(6, 8)
    cam, frames = _render_set(ms, surf, poses)
    imgs = [f.rgb for f in frames]
    if lens_kind != "ideal":
        dist = [0.08, -0.2, 0.003, -0.002, 0.3] + (
            [0.01, -0.02, 0.05] if lens_kind == "eight" else []
        )
        cam = dataclasses.replace(cam, dist=np.array(dist))
        model = RealCameraModel()  # distortion only: render ideal, then remap
        imgs = [model.apply(im, cam, rng=np.random.default_rng(k)) for k, im in enumerate(imgs)]
    est = MarkerSetEstimator(cam, ms)
    lens = est._per[0].lens
    assert lens._simple == (lens_kind != "eight")
    det = make_detector(ms[0].dictionary, refine="edges")
    X = set_corners_object(ms)
    e_line, e_all, n = [], [], 0
    for T, img in zip(poses, imgs, strict=True):
        ids, corners = detect_markers(det, img, None)
        ks, cs = [], []
        for i, c in zip(ids.tolist(), corners, strict=True):
            k = [m.id for m in ms].index(i)
            fit = est._per[k].fitter.fit(img, c)
            if fit is not None:
                ks.append(k)
                cs.append(fit.corners_ideal)
        sm = [est._edge_samples[k] for k in ks]
        for im in (img, cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)):
            for rounds in (2, 4):
                many = inner_edge_corners_many(im, cs, lens, sm, rounds=rounds)
                ref = ref_many(im, cs, lens, sm, rounds=rounds)
                for m, r in zip(many, ref, strict=True):
                    assert (m is None) == (r is None)
                    if m is None:
                        continue
                    np.testing.assert_allclose(m[0], r[0], atol=1e-9)
                    assert abs(m[1] - r[1]) < 1e-9 and abs(m[2] - r[2]) < 1e-9
                    assert m[3] == r[3]
        n_partial = 0
        for j, (i, c) in enumerate(zip(ids.tolist(), corners, strict=True)):
            if i not in [m.id for m in ms]:
                continue
            for im in (img, _cover_corner(img, c, j % 4)):
                got = partial_corners(im, c, lens, est._per[0].fitter.bits, shift_px=0.3)
                want = ref_partial(im, c, lens, est._per[0].fitter.bits, shift_px=0.3)
                assert (got is None) == (want is None)
                if got is None:
                    continue
                np.testing.assert_allclose(got[0], want[0], atol=1e-9)  # nan where not found
                np.testing.assert_allclose(got[1], want[1], rtol=1e-9, atol=1e-12)  # and inf
                n_partial += int(np.isfinite(got[1]).sum())
        assert n_partial >= 8
        T_co = inv_T(cam.T_palm_camera) @ T
        for k, c, m in zip(ks, cs, inner_edge_corners_many(img, cs, lens, sm), strict=True):
            one = inner_edge_corners(img, c, lens, est._edge_samples[k])
            assert (one is None) == (m is None)
            if one is None:
                continue
            np.testing.assert_allclose(m[0], one[0], atol=1e-9)  # each marker fitted alone
            pc = X[k] @ T_co[:3, :3].T + T_co[:3, 3]
            ideal = pc[:, :2] / pc[:, 2:3] * np.diag(cam.K)[:2] + cam.K[:2, 2]
            e_line.append(np.linalg.norm(c - ideal, axis=1).mean())
            e_all.append(np.linalg.norm(m[0] - ideal, axis=1).mean())
            n += 1
    assert n >= 10
    assert np.mean(e_all) < np.mean(e_line), (np.mean(e_all), np.mean(e_line))


def _quads(rng, n):
    """Marker quads (4, 2) [px] in ArUco order (clockwise, y down): squares of 6-200 px
    under random projective distortion, anywhere in a 640 x 480 image."""
    out = []
    for _ in range(n):
        side = rng.uniform(6.0, 200.0)
        sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]) * side
        q = sq + rng.normal(0.0, 0.08 * side, (4, 2)) + rng.uniform([0, 0], [640, 480])
        out.append(q)
    return out


@pytest.mark.parametrize("lens_kind", ["ideal", "five", "eight"])
def test_partial_corners_sample_map_kernel_is_the_numpy_map(lens_kind):
    """``partial_grid`` (the kernel of ``partial_corners``' edge geometry and sample map)
    gives the numpy steps it replaced (tests/_ref_edges.py) to 1e-12 (the map within a
    float32 rounding), through an ideal lens, a 5-coefficient one (distorted in the kernel)
    and an 8-coefficient one (``Lens.distort`` after it); and gives up (status 1, 2) on the
    quads the numpy code returned None for: a side under 4 px, a module across an edge
    under 0.5 px."""
    from _ref_edges import partial_grid as ref_grid

    from workbench.vision._edges_jit import partial_grid
    from workbench.vision.aruco import Lens
    from workbench.vision.markerset import _PC_OFFS

    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    dist = {
        "ideal": None,
        "five": [0.08, -0.2, 0.003, -0.002, 0.3],
        "eight": [0.08, -0.2, 0.003, -0.002, 0.3, 0.01, -0.02, 0.05],
    }[lens_kind]
    lens = Lens(K, dist)
    in_kernel = lens.ideal or lens._simple
    rng = np.random.default_rng(3)
    small = np.array([[0.0, 0.0], [3.5, 0.0], [3.5, 3.5], [0.0, 3.5]]) + 100.0
    thin = np.array([[0.0, 0.0], [40.0, 0.0], [44.0, 2.5], [4.0, 2.5]]) + 200.0
    n_ok = 0
    for c in [*_quads(rng, 200), small, thin]:
        for bits, ns in ((4, 24), (6, 24), (4, 9)):
            s = np.linspace(0.08, 0.92, ns)
            n_pts = 4 * ns * len(_PC_OFFS)
            buf = np.zeros((n_pts, 2), dtype=np.float32 if in_kernel else np.float64)
            st, pts, nrm, across, d = partial_grid(
                c, 1.0 / (bits + 2), s, _PC_OFFS, in_kernel and not lens.ideal, lens._jit_lp, buf
            )
            want = ref_grid(c, bits, ns, lens)
            assert (st == 0) == (want is not None), (c, bits)
            if want is None:
                continue
            for got, ref in zip((pts, nrm, across, d), want[:4], strict=True):
                np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
            g = buf if in_kernel else lens.distort(buf)
            np.testing.assert_allclose(
                g, want[4].astype(g.dtype), rtol=1e-6 if in_kernel else 0, atol=1e-9
            )
            n_ok += 1
    assert n_ok >= 500
    # partial_corners gives None on those two as the numpy code did
    from _ref_edges import partial_corners as ref_partial

    from workbench.vision.markerset import partial_corners

    img = np.full((480, 640, 3), 128, dtype=np.uint8)
    for c in (small, thin):
        assert partial_corners(img, c, lens, 4) is None
        assert ref_partial(img, c, lens, 4) is None


def test_partial_gate_kernel_is_the_numpy_gate():
    """``partial_gate`` (which partly hidden corners the joint fit takes) gives the numpy
    gate's indices (tests/_ref_edges.py) on random corners, with corners not found (nan,
    sigma inf), untrusted sigmas, and corners behind the camera (none taken)."""
    from _ref_edges import partial_gate as ref_gate

    from workbench.vision._edges_jit import partial_gate

    K = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(5)
    n_taken = n_none = 0
    for _ in range(3000):
        pc = np.column_stack([rng.normal(0, 0.05, (4, 2)), rng.uniform(0.1, 0.6, 4)])
        if rng.random() < 0.1:
            pc[rng.integers(4), 2] = rng.choice([-0.1, 0.0, 1e-6, 2e-6])
        uv = pc[:, :2] / np.abs(pc[:, 2:3]).clip(1e-6) * (K[0, 0], K[1, 1]) + K[:2, 2]
        c = uv + rng.normal(0, 1.0, (4, 2))
        sig = rng.uniform(0.0, 0.3, 4)
        lost = rng.random(4) < 0.15
        c[lost], sig[lost] = np.nan, np.inf
        got = partial_gate(pc, K[0, 0], K[1, 1], K[0, 2], K[1, 2], c, sig, 0.15, 1.5)
        want = ref_gate(pc, K, c, sig, 0.15, 1.5)
        if want is None:
            assert len(got) == 0
            n_none += 1
        else:
            np.testing.assert_array_equal(got, want)
            n_taken += len(want)
    assert n_none > 100 and n_taken > 1000


def test_upper_median_and_median_of_finite_values_are_numpys():
    """The all-edges fit's median (``_edges_jit._upper_median``, by selection) is the element
    at sorted index n // 2 (``np.partition``'s), ties and nan included; and the shift median
    of ``_with_partial`` (``markerset._median_finite``) is ``np.median`` of the finite
    values (0 with none)."""
    from workbench.vision._edges_jit import _upper_median
    from workbench.vision.markerset import _median_finite

    rng = np.random.default_rng(8)
    for _ in range(3000):
        n = int(rng.integers(1, 300))
        a = rng.normal(0.0, 1.0, n)
        if rng.random() < 0.5:
            a = np.round(a * 3.0)  # many ties
        if rng.random() < 0.1:
            a[rng.integers(n)] = np.nan
        want = np.partition(a, n // 2)[n // 2]
        got = _upper_median(a)
        assert got == want or (np.isnan(got) and np.isnan(want)), (a, got, want)
        v = rng.normal(0.0, 0.3, int(rng.integers(0, 7)))
        v[rng.random(len(v)) < 0.2] = rng.choice([np.nan, np.inf, -np.inf])
        fin = v[np.isfinite(v)]
        assert _median_finite(list(v)) == (float(np.median(fin)) if len(fin) else 0.0)


def test_batched_square_corners_are_the_per_marker_homography():
    """The all-edges fit's corners of every marker at once (the compiled
    ``_edges_jit.square_corners``) are each marker's square through its homography
    (``_homography_apply``, the products the fit gave marker by marker) within 1e-12 px, for
    squares of 5-9 modules; a homography that is not finite marks only its own marker dead."""
    from workbench.vision._edges_jit import square_corners
    from workbench.vision.markerset import _homography_apply, _square

    rng = np.random.default_rng(11)
    n_dead = 0
    for _ in range(500):
        K = int(rng.integers(1, 6))
        Hs = rng.normal(size=(K, 3, 3)) * [[30, 30, 300], [30, 30, 300], [1e-3, 1e-3, 1]]
        Hs[:, 2, 2] = 1.0
        bad = rng.random(K) < 0.1
        Hs[bad, rng.integers(0, 3), rng.integers(0, 3)] = rng.choice([np.nan, np.inf])
        ns = rng.integers(5, 10, K)
        alive = np.ones(K, dtype=bool)
        got = np.empty((K, 4, 2))
        with np.errstate(all="ignore"):
            square_corners(np.array([_square(int(n)) for n in ns]), Hs, alive, got)
        np.testing.assert_array_equal(alive, ~bad)
        n_dead += int(bad.sum())
        for k in np.flatnonzero(~bad):
            want = _homography_apply(Hs[k], _square(int(ns[k])))
            np.testing.assert_allclose(got[k], want, rtol=0, atol=1e-12)
    assert n_dead > 20
