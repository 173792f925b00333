"""The compiled edge fit (workbench.vision._fit_jit, called by aruco._fit_markers) against the
numpy fit it replaced (tests/_ref_fit_edges.py, a copy of it): the same markers fitted or
rejected and the same corners and fields to 1e-9 on rendered frames (Fig. 5 scenes, their
real-camera variants, the marker-set scenes), on OpenCV's tutorial photo (a real phone
camera, JPEG, lens distortion) and on the failure paths, each marker of a batch alone."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import _ref_fit_edges as ref
import numpy as np
import pytest

from workbench.vision import _fit_jit as J
from workbench.vision.aruco import EdgeFitter, Lens, _fit_markers, fit_edges, remap_points

REPO = Path(__file__).resolve().parents[1]


def _same(a, b, tag=""):
    """Two EdgeFit | None alike: both None, or every field within 1e-9 (NaN where NaN)."""
    assert (a is None) == (b is None), (tag, a, b)
    if a is None:
        return
    for f in dataclasses.fields(a):
        va = np.asarray(getattr(a, f.name), dtype=float)
        vb = np.asarray(getattr(b, f.name), dtype=float)
        np.testing.assert_array_equal(np.isnan(va), np.isnan(vb), err_msg=f"{tag} {f.name}")
        ok = ~np.isnan(vb)
        np.testing.assert_allclose(va[ok], vb[ok], rtol=0, atol=1e-9, err_msg=f"{tag} {f.name}")


def _compare(fitters, img, C, tag=""):
    """The compiled fit of the batch, and of each marker alone, against the numpy reference
    of the batch; returns (fitted, rejected) counts."""
    C = np.asarray(C, dtype=float).reshape(-1, 4, 2)
    got = _fit_markers(list(fitters), img, C)
    want = ref.fit_markers_ref(list(fitters), img, C)
    n = [0, 0]
    for k, (a, b) in enumerate(zip(got, want, strict=True)):
        _same(a, b, f"{tag} marker {k} of {len(C)}")
        _same(fitters[k].fit(img, C[k]), b, f"{tag} marker {k} alone")
        n[a is None] += 1
    return n


def _detect(dictionary, img):
    import cv2

    det = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
        cv2.aruco.DetectorParameters(),
    )
    corners, ids, _ = det.detectMarkers(img)
    if ids is None or len(corners) == 0:
        return np.zeros(0, int), np.zeros((0, 4, 2))
    return ids.ravel().astype(int), np.asarray(corners, float).reshape(-1, 4, 2)


@pytest.fixture(scope="module")
def scene_frames():
    """Every 12th frame of a scene (rendered as the pipeline renders it: the real-camera
    scenes through their camera model), its episode; cached per scene."""
    from workbench.render import RenderedFrameSource
    from workbench.scene import load_scene
    from workbench.sim import simulate

    cache = {}

    def get(name):
        if name not in cache:
            ep = simulate(load_scene(REPO / "scenes" / f"{name}.toml"))
            src = RenderedFrameSource(ep)
            frames = [src.render(i).rgb for i in range(0, len(src), 12)]
            src.close()
            cache[name] = (ep, frames)
        return cache[name]

    return get


def _fitters(cam, markers):
    """Each marker's fitter as the single-marker estimator makes it (its bit pattern)."""
    from workbench.vision import ArucoEstimator

    return {m.id: ArucoEstimator(cam, m).fitter for m in markers}


@pytest.mark.render
@pytest.mark.parametrize(
    "name",
    [
        "box_rotate",
        "cylinder_rotate",
        "box_rotate_realcam",
        "cylinder_rotate_realcam",
        "box_markers",
        "cylinder_markers",
    ],
)
def test_compiled_fit_is_the_numpy_fit_on_rendered_scenes(scene_frames, name):
    """Fig. 5 scenes, their real-camera variants (distortion, blur, noise, JPEG) and the
    marker-set scenes: every frame's detected markers in one batch (and each alone), in
    colour and grey, on the detected corners and on corners pushed off by 2 px (some of which
    the fit rejects)."""
    import cv2

    ep, frames = scene_frames(name)
    fitters = _fitters(ep.camera, ep.markers)
    if ep.camera.dist is not None and np.any(np.asarray(ep.camera.dist) != 0):
        assert next(iter(fitters.values())).lens._jit_mode == 1  # distorted in the kernels
    rng = np.random.default_rng(7)
    n = np.zeros(2, int)
    for i, rgb in enumerate(frames):
        ids, C = _detect(ep.markers[0].dictionary, rgb)
        keep = [k for k, j in enumerate(ids) if j in fitters]
        if not keep:
            continue
        F = [fitters[ids[k]] for k in keep]
        C = C[keep]
        for img in (rgb, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)):
            for Ck in (C, C + rng.normal(0.0, 2.0, C.shape)):
                n += _compare(F, img, Ck, f"{name} frame {i}")
    assert n[0] >= 20, n
    if len(ep.markers) > 1:
        assert n[1] >= 1, n  # the pushed corners are sometimes rejected


def _photo(shared_dir):
    import cv2

    from workbench.vision import load_camera

    d = shared_dir / "real_photos"
    rgb = cv2.cvtColor(cv2.imread(str(d / "singlemarkersoriginal.jpg")), cv2.COLOR_BGR2RGB)
    cam = load_camera(d / "tutorial_camera_params.yml", image_size=(rgb.shape[1], rgb.shape[0]))
    return rgb, cam


@pytest.mark.parametrize("lens_kind", ["calibrated", "eight coefficients", "no distortion"])
def test_compiled_fit_is_the_numpy_fit_on_the_real_photo(shared_dir, lens_kind):
    """OpenCV's tutorial photo (phone camera, JPEG, six 6x6 markers): the six in one batch and
    each alone, colour and grey, detected and pushed-off corners; with the photo's
    five-coefficient calibration (distorted in the kernels), the same as an eight-coefficient
    rational model (distorted by OpenCV between the kernels) and with no distortion."""
    import cv2

    from workbench.episode import MarkerSpec

    rgb, cam = _photo(shared_dir)
    dist = np.asarray(cam.dist, float).ravel()
    if lens_kind == "eight coefficients":
        dist = np.concatenate([dist, [0.01, -0.02, 0.005]])
    elif lens_kind == "no distortion":
        dist = np.zeros(5)
    cam = dataclasses.replace(cam, dist=dist)
    ids, C = _detect("DICT_6X6_250", rgb)
    assert len(ids) == 6
    ms = [MarkerSpec("DICT_6X6_250", int(i), 0.05, np.eye(4)) for i in ids]
    fitters = _fitters(cam, ms)
    F = [fitters[int(i)] for i in ids]
    want_mode = {"calibrated": 1, "eight coefficients": 2, "no distortion": 0}[lens_kind]
    assert F[0].lens._jit_mode == want_mode
    rng = np.random.default_rng(11)
    n = np.zeros(2, int)
    for img in (rgb, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)):
        n += _compare(F, img, C, lens_kind)
        for _ in range(8):
            n += _compare(F, img, C + rng.normal(0.0, 1.5, C.shape), lens_kind)
    assert n[0] >= 60 and n[1] >= 1, n


def _square_image(side=240, n=6, bg=230, fg=20, size=480):
    """A black square of ``side`` px on light grey, one module (side / n) of the black border
    and a white bit in each inner corner (so the border shift has samples), RGB; its corners
    clockwise from the top left."""
    img = np.full((size, size, 3), bg, np.uint8)
    o = (size - side) // 2
    img[o : o + side, o : o + side] = fg
    mod = side // n
    for r, c in ((1, 1), (1, n - 2), (n - 2, 1), (n - 2, n - 2)):
        img[o + r * mod : o + (r + 1) * mod, o + c * mod : o + (c + 1) * mod] = bg
    corners = np.array([[o, o], [o + side, o], [o + side, o + side], [o, o + side]], float) - 0.5
    return img, corners


def _status(F, img, C):
    """Why each marker fails (the kernels' status codes, see _fit_jit.FAILED; 0: fitted as
    far as the line fit), on an ideal lens."""
    f0 = F[0]
    M = len(F)
    c = np.asarray(C, float).reshape(-1, 2)
    ls, lo = f0._line_s, f0._line_offs
    st = np.empty(M, np.int64)
    geo = np.empty((4 * M, J.geo_columns(len(ls))))
    grid = np.empty(J.grid_shape(4 * M * len(ls) * len(lo)), np.float32)
    J.edge_grid(c, f0.bits, ls, lo, 0, f0.lens._jit_lp, st, geo, grid)
    prof = remap_points(img, grid, 4 * M * len(ls) * len(lo))
    cf = np.empty((M, 4, 2), np.float32)
    J.edge_lines(prof, f0._gray_weights, ls, lo, 20.0, c, st, geo, np.empty((M, J.MK)), cf)
    return st.tolist()


def test_failure_paths_reject_that_marker_and_fit_the_others():
    """On a synthetic black square: an edge under 4 px, a module across under 0.5 px (a
    sheared quadrilateral), no contrast (a uniform patch) and corners that wander from the
    fitted ones (one corner pushed out by 0.6 module each way) each give None for that
    marker, like the numpy fit, while the good square in the same batch is fitted as alone;
    also a batch with a fitter that has no bit pattern (no border shift: NaN)."""
    import cv2

    img, good = _square_image()
    K = np.array([[500.0, 0, 240], [0, 500, 240], [0, 0, 1]])
    lens = Lens(K)
    pattern = np.zeros((4, 4), np.uint8)
    pattern[[0, 0, 3, 3], [0, 3, 0, 3]] = 1  # the white inner corners
    f = EdgeFitter(4, lens, pattern=pattern)
    plain = EdgeFitter(4, lens)
    mod = 40.0
    short = np.array([[10, 10], [13, 10], [13, 13], [10, 13]], float)
    sheared = np.array([[20, 420], [80, 420], [140, 422], [80, 422]], float)
    blank = np.array([[10, 10], [100, 10], [100, 100], [10, 100]], float)  # light margin
    wander = good.copy()
    wander[2] += 0.6 * mod  # the lines still cross their profiles; the corner is 24 px off
    cases = {"short": (short, 1), "sheared": (sheared, 2), "blank": (blank, 3)}
    cases["wander"] = (wander, 5)
    for img_k in (img, cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)):
        for label, (bad, code) in cases.items():
            for order in ((good, bad), (bad, good)):
                C = np.stack(order)
                st = _status([f, f], img_k, C)
                k_bad = 0 if order[0] is bad else 1
                assert st[k_bad] == code and st[1 - k_bad] == 0, (label, st)
                got = _fit_markers([f, f], img_k, C)
                want = ref.fit_markers_ref([f, f], img_k, C)
                assert got[k_bad] is None and want[k_bad] is None, label
                _same(got[1 - k_bad], want[1 - k_bad], label)
                _same(got[1 - k_bad], f.fit(img_k, good), label + " alone")
                assert np.isfinite(got[1 - k_bad].border_shift_px)
        # no pattern: no border shift for that marker, the other's measured
        C = np.stack([good, good + 0.3])
        got = fit_edges([plain, f], img_k, C)
        want = ref.fit_markers_ref([plain, f], img_k, C)
        for a, b in zip(got, want, strict=True):
            _same(a, b, "no pattern")
        assert np.isnan(got[0].border_shift_px) and np.isfinite(got[1].border_shift_px)
        assert all(r is None for r in _fit_markers([f], img_k, short[None]))


def test_distortion_kernel_is_lens_distort_to_the_bit():
    """The kernels' five-coefficient distortion is Lens.distort's arithmetic (the samples
    remap takes are rounded to float32: a last-bit difference could move one)."""
    rng = np.random.default_rng(5)
    K = np.array([[600.0, 0, 320], [0, 590, 240], [0, 0, 1]])
    for dist in ([0.0995, -0.206, 0.0075, 0.0034, 0.5], [-0.3, 0.1, -0.001, 0.002], [0.1]):
        lens = Lens(K, np.array(dist))
        assert lens._jit_mode == 1
        p = rng.uniform([-50, -50], [690, 530], size=(2000, 2))
        np.testing.assert_array_equal(J.distort_points(p, lens._jit_lp), lens.distort(p))


def test_numpys_summation_order():
    """The kernels' sum of a contiguous run is numpy's (pairwise) to the bit."""
    rng = np.random.default_rng(2)
    for n in (1, 4, 7, 8, 12, 13, 48, 127, 128):
        a = rng.normal(size=n) * 10.0 ** rng.uniform(-5, 5, size=n)
        assert J._pairwise_sum(a, 0, n) == np.add.reduce(a)
        b = np.concatenate([[1e9], a])
        assert J._pairwise_sum(b, 1, n) == np.add.reduce(a)
