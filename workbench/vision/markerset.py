"""One object pose from every visible marker of a marker set (what a lab would build).

The paper puts one ArUco marker on the object; :class:`MarkerSetEstimator` takes the object's
whole set (``Episode.markers``, scene ``[[markers]]``) and per camera frame:

1. detection: one ``cv2.aruco.ArucoDetector.detectMarkers`` per dictionary in the set (ArUco
   and AprilTag families, ``DICT_APRILTAG_*``, alike) through
   :func:`~workbench.vision.aruco.detect_markers`; while the set is tracked, only on a view
   around the projection of every label that faces the camera at the last pose (every marker
   is on the object, so a marker that comes into view shows there), grown by how far the
   labels moved between the two last poses, with the whole image's smallest marker perimeter
   (OpenCV scales that limit with the image it is given) or 1.5 sides of the smallest facing
   marker when that is more, and on the whole image when nothing is found there;
2. per marker, the single marker's own step with its thresholds: the image noise
   (:func:`~workbench.vision.aruco.estimate_noise`, once a frame, on the window the single
   estimator uses around the largest marker in view), its
   :class:`~workbench.vision.aruco.EdgeFitter` (edge-line corners in undistorted pixels) and
   :func:`~workbench.vision.aruco.check_marker` (noise-aware straightness, contrast, border),
   then ``ArucoEstimator._from_corners`` (both IPPE solutions, the reference's choice, the
   reprojection, distance and jump checks), with the set's last pose as that marker's
   reference and jump limit (``ArucoEstimator.set_reference``). A marker rejected for its
   corners (edges, border, reprojection) is left out; one that is only "uncertain" alone, or
   whose own pose jumps (a wrong IPPE branch), still gives its corners to the joint fit;
3. one fit over all corners of all trusted markers: Levenberg-Marquardt on the reprojection
   error of the 4M undistorted corners against the object-frame corners ``T_object_marker @
   corner`` (pinhole ``K``), over the pose and, with ``edge_offset`` (default), one **edge
   offset** ``b`` [m] shared by every marker: each black square's corners move by ``b`` along
   both its axes (the square's side grows by ``2 b``), with a Gaussian prior of
   ``edge_offset_sigma_m`` (0.25 mm). Every black-to-white edge of an image moves the same way
   when the camera's response is not linear (sRGB gamma, saturation) or the print's ink
   spreads: the squares look smaller or larger by a fraction of a pixel while their layout
   stays right. One marker absorbs that in its distance; two coplanar labels seen near
   head-on, whose sizes and separation disagree by it, absorbed it in a tilt about the line
   joining them (0.45 deg on ``box_markers`` for a 0.07 px shrink). The fit runs from the last
   pose and every trusted marker's IPPE solutions; the seed that converges to the smallest
   error wins. Two markers on different faces fix the tilt that one small square seen
   head-on leaves ambiguous: the other IPPE branch then converges to a far worse minimum
   (``ambiguity_ratio``: its RMS over the best's, inf when every seed ends in the same
   minimum), and the estimate is not ``ambiguous``. Coplanar markers close together seen
   head-on can still leave two near-equal minima (ratio below the single marker's
   ``ambiguity_ratio``): then the reference pose picks as for one marker
   (:func:`~workbench.vision.aruco.choose_candidate`), and when it cannot the status is
   ``"ambiguous"`` with both poses in ``Ts_palm_object_candidates`` (as the single marker's);
   The corners the fit takes are each marker's edge-line corners refined on **every**
   black-to-white edge of the marker (``inner_edges``, :func:`inner_edge_corners`): its bit
   edges as well as its border's, one homography and one edge shift fitted to all its edge
   points (126-138 on box_markers' labels), where the edge-line corners rest on the border's
   48. On the renders the corners
   of whole markers come 0.061 -> 0.044 px (RMS) nearer the truth, on MuJoCo's frames (not
   the workbench's renderer) 0.088 -> 0.043 px: the pixel-phase errors of edges at different
   sub-pixel positions partly average out, and coplanar labels seen near head-on, whose tilt
   rests on a few hundredths of a pixel of perspective, gain most;
3b. partly hidden markers (``partial``): a marker its own checks reject for its edges (a
   fingertip over part of its border) still helps when two or more whole markers are fitted:
   :func:`partial_corners` fits its four edge lines robustly (profiles an occluder changes
   left out) with a sigma per corner; from its corners of sigma <= ``partial_max_sigma_px``
   (two or more) :func:`inner_edge_corners` takes every edge the occluder leaves free, in
   rounds that drop the samples it spoils, and gives all four corners (the hidden one from the
   homography); the corners the whole markers' fit predicts within ``partial_gate_px`` join a
   refit from that fit's pose (``markers_partial``), and a marker whose corners end more than
   ``partial_gate_px`` (RMS) off it is left out again;
4. outliers: a marker whose corners stay more than ``outlier_px`` (RMS) off the joint fit is
   dropped and the fit redone (of two markers that disagree, the one nearer the reference pose
   is kept);
5. covariance of the pose from the fit's own final Jacobian (Gauss-Newton): ``s^2 (J^T J)^-1``
   with ``J`` the Jacobian of the 2 x 4M reprojection residuals with respect to a
   perturbation of the pose (and the edge offset, whose prior adds to ``J^T J`` and which is
   then marginalised), given for ``T_palm_object`` (rotation vector in palm axes about the
   object origin [rad], then translation [m]; 6 x 6), and ``s^2`` the residual variance
   ``SSR / (2 * 4M - n_parameters)`` (floored at ``min_sigma_px^2``);
6. "uncertain" (no pose) when three standard deviations of the position (the covariance's
   worst direction; with one marker, the single estimator's distance sigma) exceed the single
   marker's ``max_depth_error_m``; the single marker's jump check (its limits) on the set's
   pose against the set's last pose.

``T_palm_object = T_palm_camera T_camera_object``. With one trusted marker the result is that
marker's own (including its ``ambiguous`` flag). :func:`make_vision_estimators` builds what
the pipeline runs: the set's estimator as ``vision``, and, for a set of two or more, the
paper's single marker (the set's first) with :class:`ArucoEstimator` as ``vision_single``.

OpenCV boards: :func:`board` gives the set as a ``cv2.aruco.Board`` (the object's own marker
corners, any layout, also non-planar) for OpenCV's own tools (``matchImagePoints`` +
``solvePnP``); the tests compare this estimator's pose with it. A ChArUco board needs a planar
chessboard of known squares, which a marker set around a cylinder or a box is not: it fits a
calibration card, not these objects, and is not used here.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..episode import CameraSpec, Episode, EstimateTrack, MarkerSpec, marker_set
from ..errors import VisionError
from ..geometry import check_transform, inv_T
from ..markers import marker_corners_marker
from .aruco import (
    ArucoEstimator,
    EdgeFit,
    VisionEstimate,
    _angle_between,
    _bounds,
    check_marker,
    choose_candidate,
    corner_sigma_px,
    detect_markers,
    estimate_noise,
    fit_edges,
    make_detector,
    remap_points,
    square_homographies,
)

Array = NDArray[np.float64]

__all__ = [
    "MarkerSetEstimate",
    "MarkerSetEstimator",
    "board",
    "make_vision_estimators",
    "set_corners_object",
]


@dataclass(frozen=True)
class MarkerSetEstimate:
    """One frame's marker-set result (the fields of :class:`VisionEstimate` and more).

    ``status`` "ok" (``T_palm_object`` (4, 4) and ``covariance`` (6, 6) given) or "lost"
    (``reason``: not_found, or the reason most of the seen markers were rejected, uncertain or
    jump).
    ``markers_seen`` ids detected; ``markers_used`` ids in the final fit; ``markers_dropped``
    ids dropped as outliers; ``markers_partial`` ids of partly hidden markers whose trusted
    corners joined the fit (not in ``markers_used``); ``per_marker`` every seen marker's own
    estimate.
    ``reprojection_error_px`` RMS over the used corners; ``ambiguity_ratio`` inf with two or
    more markers (no ambiguity), else the single marker's; ``view_angle_deg`` the largest
    viewing angle among the used markers; ``corners_px`` (4, 2) the first used (else seen)
    marker's corners, ``corners_all_px`` (M, 4, 2) every seen marker's.
    """

    t: float
    status: Literal["ok", "lost", "ambiguous"]
    reason: str
    T_palm_object: Array | None = None
    covariance: Array | None = None
    Ts_palm_object_candidates: Array | None = None
    markers_seen: tuple[int, ...] = ()
    markers_used: tuple[int, ...] = ()
    markers_dropped: tuple[int, ...] = ()
    markers_partial: tuple[int, ...] = ()
    per_marker: tuple[VisionEstimate, ...] = ()
    corners_px: Array | None = None
    corners_all_px: Array | None = None
    reprojection_error_px: float = math.nan
    ambiguity_ratio: float = math.nan
    ambiguous: bool = False
    edge_contrast: float = math.nan
    latency_s: float = math.nan
    view_angle_deg: float = math.nan
    extra: dict[str, Any] = field(default_factory=dict)


def set_corners_object(markers: Sequence[MarkerSpec]) -> Array:
    """Every marker's square corners in the object frame (M, 4, 3) [m], ArUco order."""
    out = np.empty((len(markers), 4, 3))
    for k, m in enumerate(markers):
        T = m.T_object_marker
        out[k] = marker_corners_marker(m.size) @ T[:3, :3].T + T[:3, 3]
    return out


def board(markers: Sequence[MarkerSpec]) -> Any:
    """The set as a ``cv2.aruco.Board`` (object points in the object frame, float32), for
    markers of one dictionary; raises VisionError for a set that mixes dictionaries."""
    import cv2

    from ..markers import aruco_dictionary

    dicts = {m.dictionary for m in markers}
    if len(dicts) != 1:
        raise VisionError(f"a cv2.aruco.Board holds one dictionary, the set has {sorted(dicts)}")
    pts = [c.astype(np.float32) for c in set_corners_object(markers)]
    ids = np.array([m.id for m in markers], dtype=np.int32)
    return cv2.aruco.Board(pts, aruco_dictionary(next(iter(dicts))), ids)


@dataclass(frozen=True)
class _JointFit:
    """One minimum of the joint fit: the pose, the squared error and RMS [px] of the corners,
    every marker's RMS [px], the edge offset [m], the Jacobian at it (for the covariance) and,
    from :meth:`MarkerSetEstimator._joint` with ``second``, the best other minimum."""

    T_palm_object: Array
    ssr: float
    rms_px: float
    per_marker_rms_px: Array
    edge_offset_m: float
    J: Array
    n_par: int
    w2: float
    alt: _JointFit | None = None


def _box_area(c: Array) -> float:
    """Area [px^2] of the axis-aligned box around corners (4, 2)."""
    lx, ly, hx, hy = _bounds(c)
    return (hx - lx) * (hy - ly)


_NEXT4 = np.array([1, 2, 3, 0])
_PREV4 = np.array([3, 0, 1, 2])
_NEXT24 = np.array([2, 3, 0, 1])


def marker_edge_samples(pattern: NDArray[np.integer]) -> tuple[Array, Array, int]:
    """Every black-to-white edge of a marker, inner bit edges and the border's outer edge, as
    sample points: ``(points (S, 2), normals (S, 2), n)`` in module units of the square
    (0, 0)-(n, n) (y down, ArUco corner order; ``n`` = bits + 2), three points a module of
    edge (at 1/4, 1/2, 3/4), each with its edge's unit normal from black to white.
    ``pattern`` (bits, bits): 1 white, 0 black (``Dictionary.getBitsFromByteList``)."""
    b = int(pattern.shape[0])
    n = b + 2
    black = np.zeros((n + 2, n + 2), dtype=bool)  # the white quiet zone around the square
    black[1:-1, 1:-1] = True
    black[2:-2, 2:-2] = np.asarray(pattern) == 0
    fr = np.array([0.25, 0.5, 0.75])
    pts: list[Array] = []
    nrm: list[Array] = []
    for r in range(1, n + 2):  # horizontal edges: y = r - 1, between padded rows r - 1, r
        for c in range(1, n + 1):
            up, dn = black[r - 1, c], black[r, c]
            if up != dn:
                pts.append(np.column_stack([c - 1 + fr, np.full(3, r - 1.0)]))
                nrm.append(np.tile([0.0, -1.0] if dn else [0.0, 1.0], (3, 1)))
    for c in range(1, n + 2):  # vertical edges: x = c - 1
        for r in range(1, n + 1):
            lf, rt = black[r, c - 1], black[r, c]
            if lf != rt:
                pts.append(np.column_stack([np.full(3, c - 1.0), r - 1 + fr]))
                nrm.append(np.tile([-1.0, 0.0] if rt else [1.0, 0.0], (3, 1)))
    return np.concatenate(pts), np.concatenate(nrm), n


def _homography_apply(H: Array, m: Array) -> Array:
    h = m @ H[:, :2].T + H[:, 2]
    return h[:, :2] / h[:, 2:3]


def inner_edge_corners(
    image: NDArray[np.uint8],
    corners_ideal: Array,
    lens: Any,
    samples: tuple[Array, Array, int],
    *,
    rounds: int = 2,
) -> tuple[Array, float, float, int] | None:
    """A marker's corners refined on all its black-to-white edges (its bit edges as well as
    its border's), as a homography with one edge shift: ``(corners (4, 2) undistorted px,
    delta [px], RMS [px], samples used)``, None with fewer than 16 usable samples.

    From the edge-line corners ``corners_ideal`` (4, 2) the marker-plane homography places
    every edge sample of ``samples`` (:func:`marker_edge_samples`) in the image; a profile
    across the edge (+-0.4 module, 9 points, bilinear) locates the edge at the gradient's
    centroid; profiles whose step is not within 0.5-1.5x the median (an occluder, a
    neighbouring bit) are left out. The homography (8 parameters) and ``delta``, how far every
    edge sits towards its black side (the gamma-and-blur shift every black-to-white edge
    shows, see the module docstring's edge offset), are fitted by Gauss-Newton on the
    edge points' offsets along their normals; samples more than 4 robust sigmas off are
    dropped and the profiles taken again around the new homography (``rounds`` times). The
    corners are the fitted homography's, i.e. the true square's (``delta`` removed). Each
    edge-line corner rests on the 24 border points of its two edges; the homography on
    every edge of the marker (126-138 points on the 4x4 labels of box_markers), whose
    pixel-phase errors (edges at different sub-pixel positions) partly average out. (The
    fit of :func:`inner_edge_corners_many` for one marker.)"""
    return inner_edge_corners_many(image, [corners_ideal], lens, [samples], rounds=rounds)[0]


#: the profile offsets [module] of :func:`inner_edge_corners_many`, their midpoints, and the
#: grey weights of an RGB sample
_IEC_OFFS = np.linspace(-0.4, 0.4, 9)
_IEC_MID = 0.5 * (_IEC_OFFS[1:] + _IEC_OFFS[:-1])
_GRAY = np.array([0.299, 0.587, 0.114])


#: Per set of edge samples (their ids, and the samples kept so the ids stay theirs): the
#: samples concatenated, for :func:`inner_edge_corners_many`.
_LAYOUT_CACHE: dict[tuple[int, ...], tuple[Any, ...]] = {}


def _sample_layout(samples: Sequence[tuple[Array, Array, int]]) -> tuple[Array, ...]:
    """Every marker's edge samples concatenated: points (S, 2), normals (S, 2), each sample's
    marker (S,), each marker's first sample and the end (K + 1,), and every marker's square
    (:func:`_square`, K, 4, 2) in float64 and float32; cached per set."""
    key = tuple(id(sm) for sm in samples)
    got = _LAYOUT_CACHE.get(key)
    if got is None:
        if len(_LAYOUT_CACHE) > 256:
            _LAYOUT_CACHE.clear()
        cnt = np.array([len(sm[0]) for sm in samples])
        sq = np.array([_square(sm[2]) for sm in samples]).reshape(len(samples), 4, 2)
        lay = (
            np.ascontiguousarray(np.concatenate([sm[0] for sm in samples])),
            np.ascontiguousarray(np.concatenate([sm[1] for sm in samples])),
            np.repeat(np.arange(len(samples)), cnt),
            np.concatenate([[0], np.cumsum(cnt)]),
            sq,
            sq.astype(np.float32),
        )
        got = _LAYOUT_CACHE[key] = (list(samples), lay)
    return got[1]


def inner_edge_corners_many(
    image: NDArray[np.uint8],
    corners_ideal: Sequence[Array],
    lens: Any,
    samples: Sequence[tuple[Array, Array, int]],
    *,
    rounds: int = 2,
) -> list[tuple[Array, float, float, int] | None]:
    """:func:`inner_edge_corners` of several markers of one image at once: ``corners_ideal``
    (K, 4, 2), ``samples`` one per marker; one result per marker, in order. Each marker is
    fitted alone; the work is shared: per round one sample map for every marker's profiles
    (:func:`~workbench.vision._edges_jit.profile_grid`), one ``remap``, and one compiled
    call for the centroids, the usable profiles, every marker's Gauss-Newton steps
    (:func:`~workbench.vision._edges_jit.fit_round`) and the next round's map
    (:func:`~workbench.vision._edges_jit.fit_round_next`). When a live marker's normal
    equations are singular every result is None."""
    from ._edges_jit import fit_round_next, profile_grid, square_corners

    K_ = len(corners_ideal)
    if K_ == 0:
        return []
    if len(samples) != K_:
        raise VisionError(
            f"inner_edge_corners_many: {K_} markers' corners_ideal but {len(samples)} samples"
        )
    M, Nm, seg, starts, sq, sq32 = _sample_layout(samples)
    # OpenCV's homographies (to the bit), over their [2, 2] (1 but for degenerate ones)
    Hs = square_homographies(sq32, np.asarray(corners_ideal, dtype=np.float64), normalize=True)
    S, nO = len(M), len(_IEC_OFFS)
    keep = np.ones(S, dtype=bool)
    alive = np.ones(K_, dtype=bool)
    delta = np.zeros(K_)
    rms = np.full(K_, math.nan)
    used = np.zeros(K_, dtype=np.int64)
    in_kernel = lens.ideal or lens._simple  # the kernel's lens model, or lens.distort's
    distort = in_kernel and not lens.ideal
    # the map padded to whole rows of remap_points' layout (the padding samples pixel 0, 0)
    n_pts = S * nO
    buf = np.zeros((n_pts + (-n_pts % 64), 2), dtype=np.float32 if in_kernel else np.float64)
    grid = buf[:n_pts].reshape(S, nO, 2)
    profile_grid(Hs, seg, M, Nm, _IEC_OFFS, distort, lens._jit_lp, grid)
    rounds = int(rounds)
    for r in range(rounds):
        g32 = buf if in_kernel else lens.distort(grid).astype(np.float32)
        raw = remap_points(image, g32, n_pts).reshape(S, nO, -1)
        # the round's fit and the next round's map (the new homographies'), one call
        got = fit_round_next(
            raw, M, Nm, seg, starts, _IEC_MID, Hs, delta, keep, alive, rms, used,
            _IEC_OFFS, distort, lens._jit_lp, grid, r + 1 < rounds,
        )  # fmt: skip
        if got < 0:
            return [None] * K_
        if got == 0:
            break
    # every marker's square through its homography at once (a homography that is not
    # finite: that marker's result is None)
    cs = np.empty((K_, 4, 2))
    square_corners(sq, Hs, alive, cs)
    ok = alive.tolist()
    d_, r_, u_ = delta.tolist(), rms.tolist(), used.tolist()
    return [(cs[k], d_[k], r_[k], u_[k]) if ok[k] else None for k in range(K_)]


#: the marker square (0, 0)-(n, n) in module units, per module count n
_SQUARES: dict[int, Array] = {}


def _square(n: int) -> Array:
    got = _SQUARES.get(n)
    if got is None:
        got = _SQUARES[n] = np.array([[0.0, 0.0], [n, 0.0], [n, n], [0.0, n]])
    return got


def _median_finite(values: Sequence[float]) -> float:
    """The median of the finite ``values`` as ``np.median`` gives it (the mean of the middle
    two of an even count), 0 when none is finite; without numpy's fixed cost (a few values)."""
    fin = sorted(float(v) for v in values if math.isfinite(v))
    h = len(fin) // 2
    if not fin:
        return 0.0
    return fin[h] if len(fin) % 2 else (fin[h - 1] + fin[h]) / 2


#: the profile offsets [module] of :func:`partial_corners` and their midpoints; its sample
#: positions along an edge, per sample count
_PC_OFFS = np.linspace(-0.6, 0.6, 13)
_PC_MID = 0.5 * (_PC_OFFS[1:] + _PC_OFFS[:-1])
_PC_S: dict[int, Array] = {}


def partial_corners(
    image: NDArray[np.uint8],
    corners_px: Array,
    lens: Any,
    bits: int,
    *,
    shift_px: float = 0.0,
    n_samples: int = 24,
    min_contrast_levels: float = 20.0,
    sigma_floor_px: float = 0.02,
) -> tuple[Array, Array] | None:
    """Edge-line corners of a marker part of whose border is hidden (a fingertip over a
    corner), with a standard deviation per corner: ``(corners (4, 2) undistorted px, sigma
    (4,) [px])``, sigma inf for a corner not found; None when the square is too small or
    shows no marker border.

    The marker's four edges are sampled as :class:`~workbench.vision.aruco.EdgeFitter` does
    (profiles across each edge from the black border into the quiet zone, the edge at the
    gradient's centroid), but at ``n_samples`` points along each edge and robustly: a
    profile whose step (quiet zone minus border) is not within 0.7-1.4x the marker's median
    step (an occluder on it) or whose edge point is more than 3 robust sigmas off its edge's
    line is left out, and the line refitted (at least 6 points an edge). Each corner is where
    its two lines meet, moved out by ``shift_px`` (the border shift the frame's whole markers
    measured, :attr:`~workbench.vision.aruco.EdgeFit.border_shift_px`, so the corners sit
    where those markers' do), and its sigma is the two lines' offset uncertainty at the
    corner (residual RMS, floored at ``sigma_floor_px``, times ``sqrt(1/n + t^2/S_tt)`` for a
    corner ``t`` along the line from its points' centre) over the sine of their angle: a
    corner reached only by extrapolating short lines past a finger gets a large sigma. The
    caller decides which corners to trust (:class:`MarkerSetEstimator` ``partial_*``). The
    lines and corners are one compiled kernel
    (:func:`~workbench.vision._edges_jit.partial_lines`), and so are the sample map's
    points (:func:`~workbench.vision._edges_jit.partial_grid`)."""
    from ._edges_jit import partial_grid, partial_lines

    c = lens.undistort(np.asarray(corners_px, dtype=np.float64))
    s = _PC_S.get(int(n_samples))
    if s is None:
        s = _PC_S[int(n_samples)] = np.linspace(0.08, 0.92, int(n_samples))
    # the map (padded to whole rows of remap_points' layout), with the lens distortion in
    # the kernel for the models it writes, else by lens.distort
    in_kernel = lens.ideal or lens._simple
    n_pts = 4 * len(s) * len(_PC_OFFS)
    if in_kernel:
        g_img = np.zeros((n_pts + (-n_pts % 64), 2), dtype=np.float32)
    else:
        g_img = np.empty((n_pts, 2))
    status, pts, nrm, across, d = partial_grid(
        c, 1.0 / (int(bits) + 2), s, _PC_OFFS, in_kernel and not lens.ideal, lens._jit_lp, g_img
    )
    if status:
        return None
    if not in_kernel:
        g_img = lens.distort(g_img).astype(np.float32)
    raw = remap_points(image, g_img, n_pts).reshape(4 * len(s), len(_PC_OFFS), -1)
    found, out, sigma = partial_lines(
        raw,
        pts,
        nrm,
        across,
        d,
        _PC_MID,
        float(shift_px),
        float(min_contrast_levels),
        float(sigma_floor_px),
    )
    return (out, sigma) if found else None


class MarkerSetEstimator:
    """Per-frame object pose from every visible marker of a set (see the module docstring).

    ``camera``: intrinsics and ``T_palm_camera``; ``markers``: the set (ids distinct per
    dictionary); ``prior``: a T_palm_object (4, 4) for the first frames (the known initial
    pose). ``outlier_px``: a marker whose corners are off the joint fit by more than this RMS
    [px] is dropped; ``min_sigma_px``: floor of the residual sigma in the covariance [px];
    ``edge_offset``: fit one edge offset shared by the markers (step 3 of the module
    docstring; two or more markers), with a Gaussian prior of ``edge_offset_sigma_m`` [m];
    ``roi``: detect around the set's last pose, in a window ``roi_margin`` label sides and
    8 px wider than the labels facing the camera there, and wider by as far as they moved
    between the two last poses (ahead by the time since the last), where a candidate of less than
    ``roi_min_perimeter_sides`` times the smallest of those markers' sides is not decoded
    (a marker's own bits are candidates too; a marker in view has 2-4 sides of perimeter,
    2 only edge-on). ``partial``: a marker whose edge fit is
    rejected (a fingertip on its border) still gives the joint fit of two or more whole
    markers its corners that :func:`partial_corners` finds with a sigma of at most
    ``partial_max_sigma_px`` and that the whole markers' fit predicts within
    ``partial_gate_px`` (step 3b of the module docstring). ``inner_edges``: the joint fit
    takes every marker's corners refined on all its edges (:func:`inner_edge_corners`), unless
    they move more than ``inner_max_move_px`` from the edge-line corners, in ``inner_rounds``
    rounds (profiles taken again around the refined homography, outliers dropped; one round
    costs about half of two and was as good on the shipped scenes' clean renders, but worse
    through the real-camera model: 0.31 vs 0.27 deg on cylinder_markers). Other keywords
    (thresholds, ``refine``) go to every marker's :class:`ArucoEstimator` and its jump limits
    are the set's too.
    """

    def __init__(
        self,
        camera: CameraSpec,
        markers: Sequence[MarkerSpec],
        *,
        prior: Array | None = None,
        outlier_px: float = 1.5,
        min_sigma_px: float = 0.05,
        edge_offset: bool = True,
        edge_offset_sigma_m: float = 0.25e-3,
        roi: bool = True,
        roi_margin: float = 0.15,
        roi_min_perimeter_sides: float = 1.5,
        partial: bool = True,
        partial_max_sigma_px: float = 0.1,
        partial_gate_px: float = 0.3,
        inner_edges: bool = True,
        inner_max_move_px: float = 0.5,
        inner_rounds: int = 2,
        **marker_options: Any,
    ) -> None:
        import cv2

        ms = marker_set(None, tuple(markers))
        if not ms:
            raise VisionError("a marker set needs at least one marker, got none")
        self.camera = camera
        self.markers = ms
        self._cv2 = cv2
        self.outlier_px = float(outlier_px)
        self.min_sigma_px = float(min_sigma_px)
        self.roi = bool(roi)
        self.roi_margin = float(roi_margin)
        self.roi_min_perimeter_sides = float(roi_min_perimeter_sides)
        self._side_min_px = 0.0  # the smallest facing marker's side in the last window [px]
        self.partial = bool(partial)
        self.partial_max_sigma_px = float(partial_max_sigma_px)
        self.partial_gate_px = float(partial_gate_px)
        self.inner_edges = bool(inner_edges)
        self.inner_max_move_px = float(inner_max_move_px)
        self.inner_rounds = int(inner_rounds)
        opts = {k: v for k, v in marker_options.items() if k not in ("roi", "roi_margin")}
        self._per = [ArucoEstimator(camera, m, prior=prior, roi=False, **opts) for m in ms]
        # one lens (the camera's) for every marker's edge fit: fit_edges batches fitters that
        # share it
        for e in self._per[1:]:
            e.lens = e.fitter.lens = self._per[0].lens
        refine = opts.get("refine", "edges")
        self._detectors: dict[str, Any] = {}
        self._index: dict[str, dict[int, int]] = {}
        for k, m in enumerate(ms):
            if m.dictionary not in self._detectors:
                self._detectors[m.dictionary] = make_detector(m.dictionary, refine=refine)
                self._index[m.dictionary] = {}
            self._index[m.dictionary][int(m.id)] = k
        # the same detectors for windows, whose smallest perimeter is set per window
        self._win: dict[str, tuple[Any, Any, float]] = {}
        for name in self._detectors:
            det = make_detector(name, refine=refine)
            params = det.getDetectorParameters()
            self._win[name] = (det, params, float(params.minMarkerPerimeterRate))
        from ..markers import aruco_dictionary

        self._edge_samples = []  # every marker's black-to-white edges (inner_edge_corners)
        for m in ms:
            dic = aruco_dictionary(m.dictionary)
            bits = int(dic.markerSize)
            pat = dic.getBitsFromByteList(dic.bytesList[int(m.id) : int(m.id) + 1], bits)
            self._edge_samples.append(marker_edge_samples(np.asarray(pat)))
        self._X = set_corners_object(ms)  # (M, 4, 3)
        centres = self._X.mean(axis=1, keepdims=True)
        # each corner's direction of growth in the object frame: the black square grown by an
        # edge offset b moves its corners by b D (D = (+-1, +-1, 0) in marker axes)
        self._D = (self._X - centres) / np.array([0.5 * m.size for m in ms])[:, None, None]
        # the whole labels (quiet zone included) in the object frame, for the detection view
        self._labels = self._X * 1.6 - 0.6 * centres
        self._label_centres = centres[:, 0]
        self._label_radius = np.linalg.norm(self._labels[:, 0] - centres[:, 0], axis=1)
        self._normals = np.array([m.T_object_marker[:3, 2] for m in ms])
        self._T_marker_object = [inv_T(m.T_object_marker) for m in ms]
        self._K = np.ascontiguousarray(camera.K, dtype=np.float64)
        K = self._K
        self._fxy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        self._fours: dict[int, NDArray[np.int64]] = {}  # four corners per marker, per count
        self._T_palm_camera = camera.T_palm_camera
        self._T_camera_palm = inv_T(camera.T_palm_camera)
        self._B_palm_camera = np.kron(np.eye(2), camera.T_palm_camera[:3, :3])
        # the edge offset's prior, as a residual row in pixels: corners of 0.1 px sigma
        self._edge_w = (0.1 / float(edge_offset_sigma_m)) if edge_offset else None
        self._n_ok = 0  # trusted set poses so far, and which one every marker was told
        self._ref_n = [0] * len(ms)
        ref = self._per[0]
        self.max_jump_rad = ref.max_jump_rad
        self.max_jump_m = ref.max_jump_m
        self.max_speed_rad_s = ref.max_speed_rad_s
        self.max_speed_m_s = ref.max_speed_m_s
        self.jump_window_s = ref.jump_window_s
        self._prior = None if prior is None else check_transform(prior, name="prior")
        self._last_T: Array | None = None
        self._last_t = -math.inf
        self._prev_T: Array | None = None  # the trusted pose before the last (window motion)
        self._prev_t = -math.inf
        self._state = "lost"

    @property
    def state(self) -> str:
        """ "ok" after a trusted pose, "lost" before any or after a lost frame."""
        return self._state

    def reset(self, prior: Array | None = None) -> None:
        """Forget the last pose (and set a new prior when given)."""
        self._last_T = None
        self._last_t = -math.inf
        self._prev_T = None
        self._prev_t = -math.inf
        self._state = "lost"
        self._ref_n = [0] * len(self.markers)
        if prior is not None:
            self._prior = check_transform(prior, name="prior")
        for e in self._per:
            e.reset(prior)

    # ------------------------------------------------------------------ detection
    def _view_box(
        self, shape: tuple[int, ...], t: float = math.nan
    ) -> tuple[int, int, int, int] | None:
        """Pixel box around the labels that face the camera at the last pose, grown by
        ``roi_margin`` label sides, 8 px, and how far the labels' extent moved between the two
        last poses, scaled to the time since the last (None: use the whole image)."""
        if self._last_T is None:
            return None
        from ._pnp_jit import view_extent

        # labels turned towards the camera (more than 15 deg from edge-on): the others are
        # not detectable, and their outline would only widen the window
        args = (self._label_centres, self._normals, self._labels, self._label_radius, *self._fxy)
        ok, u_lo, v_lo, u_hi, v_hi, r_max, r_min = view_extent(
            self._T_camera_palm, self._last_T, *args
        )
        if not ok:
            return None
        # margin: roi_margin sides of the largest label in view (its diagonal / sqrt 2)
        side = r_max * self._fxy[0] * 1.4142
        m = self.roi_margin * side + 8.0
        dt = self._last_t - self._prev_t
        if self._prev_T is not None and 0.0 < dt <= self.jump_window_s:
            # the motion since the pose before, ahead by the time since the last pose
            okp, pu_lo, pv_lo, pu_hi, pv_hi, _, _ = view_extent(
                self._T_camera_palm, self._prev_T, *args
            )
            ahead = (t - self._last_t) / dt if math.isfinite(t) else 1.0
            if okp and 0.0 <= ahead <= 10.0:
                moved = max(
                    abs(u_lo - pu_lo), abs(v_lo - pv_lo), abs(u_hi - pu_hi), abs(v_hi - pv_hi)
                )
                m += moved * ahead
        # the smallest facing marker's side (its label's over the quiet zone's 1.6)
        self._side_min_px = r_min * self._fxy[0] * 1.4142 / 1.6
        x0, y0 = max(int(u_lo - m), 0), max(int(v_lo - m), 0)
        x1, y1 = min(int(u_hi + m) + 1, shape[1]), min(int(v_hi + m) + 1, shape[0])
        if x1 - x0 < 16 or y1 - y0 < 16:
            return None
        return x0, y0, x1, y1

    def _detect(
        self, image: NDArray[np.uint8], box: tuple[int, int, int, int] | None
    ) -> tuple[dict[int, Array], set[int]]:
        """Detected corners per set index (full-image px) and the indices seen twice, with
        :func:`~workbench.vision.aruco.detect_markers`. In a window the detector keeps the
        whole image's smallest marker perimeter (OpenCV scales it with the image it is given:
        in a small window every bit of a marker would become a candidate to decode), or
        ``roi_min_perimeter_sides`` of the smallest facing marker's side when that is more."""
        found: dict[int, Array] = {}
        dup: set[int] = set()
        for name, det in self._detectors.items():
            if box is not None:
                det = self._window_detector(name, box, image.shape)
            ids, corners = detect_markers(det, image, box)
            index = self._index[name]
            for i, c in zip(ids.tolist(), corners, strict=True):
                k = index.get(i)
                if k is None:
                    continue
                if k in found:
                    dup.add(k)
                found[k] = c
        for k in dup:
            found.pop(k, None)
        return found, dup

    def _window_detector(
        self, name: str, box: tuple[int, int, int, int], shape: tuple[int, ...]
    ) -> Any:
        det, params, rate = self._win[name]
        x0, y0, x1, y1 = box
        # the whole image's smallest perimeter [px], or a part of the smallest marker's
        p_min = max(
            rate * max(shape[0], shape[1]), self.roi_min_perimeter_sides * self._side_min_px
        )
        r = min(p_min / max(x1 - x0, y1 - y0), 0.9 * params.maxMarkerPerimeterRate)
        r = round(r, 2)  # a new value only when the window's size changes noticeably
        if r != params.minMarkerPerimeterRate:
            params.minMarkerPerimeterRate = r
            det.setDetectorParameters(params)
        return det

    # ------------------------------------------------------------------ per marker
    def _marker_step(
        self,
        image: NDArray[np.uint8],
        k: int,
        c: Array,
        t: float,
        noise: float,
        fit: EdgeFit | None | Literal[False] = False,
    ) -> tuple[VisionEstimate, Array | None]:
        """Marker ``k``'s own step on its detected corners (4, 2): the single-marker
        estimator's (its :class:`~workbench.vision.aruco.EdgeFitter`,
        :func:`~workbench.vision.aruco.check_marker` on this frame's ``noise`` [grey levels],
        then its IPPE candidates, reference choice and checks, ``ArucoEstimator._from_corners``,
        with the set's last pose as its reference and jump limit). Its estimate and its
        undistorted corners, None when they are not to be trusted (edges, border,
        reprojection); a marker "uncertain" alone, or whose own pose jumps from the set's,
        still gives its corners to the joint fit. ``fit``: its edge fit when already made
        (:func:`~workbench.vision.aruco.fit_edges` over the frame's markers), False to make
        it here."""
        t0 = time.perf_counter()
        est = self._per[k]
        if self._last_T is not None and self._ref_n[k] != self._n_ok:
            # its own last pose is not the set's last one (it was not trusted then): the
            # set's last pose is its reference and jump limit
            est._take_reference(self._last_T, self._last_t)
        extra: dict[str, Any] = {}
        sigma = 0.0
        contrast = math.nan
        if est.refine == "edges":
            if fit is False:
                fit = est.fitter.fit(image, c)
            if fit is None:
                return VisionEstimate(t, "lost", "edges", corners_px=c), None
            reason, limit = check_marker(
                fit, image.shape, noise_levels=noise, thresholds=est.thresholds
            )
            c, c_ideal, contrast = fit.corners_px, fit.corners_ideal, fit.contrast
            extra = {
                "edge_residual_px": fit.residual_px,
                "edge_limit_px": limit,
                "noise_levels": noise,
                "edge_width_px": fit.width_px,
                "edge_contrast": contrast,
            }
            if reason != "ok":
                return VisionEstimate(t, "lost", reason, corners_px=c, **extra), None
            sigma = corner_sigma_px(fit)
        else:
            c_ideal = est.lens.undistort(c)
        v = est._from_corners(image, c, c_ideal, t, t0, contrast, sigma, extra)
        if v.status == "ok":
            self._ref_n[k] = self._n_ok + 1  # (the set's next pose, when this one is trusted)
        usable = v.status != "lost" or v.reason in ("uncertain", "jump")
        return v, (c_ideal if usable else None)

    def _marker_seeds(self, k: int, v: VisionEstimate) -> list[Array]:
        """Marker ``k``'s own pose(s) T_palm_object as seeds of the joint fit."""
        if v.T_palm_object is not None:
            return [v.T_palm_object]
        if v.Ts_palm_object_candidates is not None:
            return list(v.Ts_palm_object_candidates)
        if v.T_camera_marker is not None:
            return [self._T_palm_camera @ v.T_camera_marker @ self._T_marker_object[k]]
        return []

    def estimate(self, image: NDArray[np.uint8], t: float = math.nan) -> MarkerSetEstimate:
        """Estimate from one image (RGB (H, W, 3) or gray (H, W) uint8) taken at ``t`` [s]."""
        t0 = time.perf_counter()
        if image.ndim not in (2, 3) or image.dtype != np.uint8:
            raise VisionError(
                f"image must be uint8 (H, W, 3) RGB or (H, W) gray, got {image.dtype} {image.shape}"
            )
        recent = (
            self._last_T is not None and math.isfinite(t) and t - self._last_t <= self.jump_window_s
        )
        box = self._view_box(image.shape, t) if (self.roi and recent) else None
        found, dup = self._detect(image, box)
        if box is not None and not found:
            found, dup = self._detect(image, None)
        ref = self._last_T if self._last_T is not None else self._prior
        R_ref = None if ref is None else ref[:3, :3]
        per: list[tuple[int, VisionEstimate]] = []
        ideal: dict[int, Array] = {}
        seeds_of: dict[int, list[Array]] = {}
        noise = math.nan
        if found and self._per[0].refine == "edges":
            # on the window the single estimator uses, around the largest marker in view
            kb = max(found, key=lambda k: _box_area(found[k]))
            noise = estimate_noise(image, self._per[kb]._roi_box(image.shape, found[kb], 0.25))
        order = sorted(found)
        fits: list[Any] = [False] * len(order)
        if len(order) > 1 and self._per[0].refine == "edges":
            # every marker's edge fit in one go (the same fit, its array work shared)
            fits = fit_edges(
                [self._per[k].fitter for k in order], image, np.array([found[k] for k in order])
            )
        shifts: list[float] = []  # the whole markers' border shifts [px]
        deltas: list[float] = []  # and their edge shifts on all their edges [px]
        partial: list[int] = []  # markers rejected for their edges (part of a border hidden)
        for k, fit_k in zip(order, fits, strict=True):
            v, c_ideal = self._marker_step(image, k, found[k], t, noise, fit_k)
            per.append((k, v))
            if c_ideal is not None:
                seeds_of[k] = self._marker_seeds(k, v)
                if fit_k:
                    shifts.append(fit_k.border_shift_px)
                ideal[k] = c_ideal
            elif v.reason == "edges":
                partial.append(k)
        if len(ideal) > 1 and self.inner_edges and self._per[0].refine == "edges":
            # the joint fit takes the corners refined on every edge of each marker
            ks = sorted(ideal)
            refined = inner_edge_corners_many(
                image,
                [ideal[k] for k in ks],
                self._per[0].lens,
                [self._edge_samples[k] for k in ks],
                rounds=self.inner_rounds,
            )
            for k, ref_c in zip(ks, refined, strict=True):
                if ref_c is not None and (
                    float(np.abs(ref_c[0] - ideal[k]).max()) <= self.inner_max_move_px
                ):
                    ideal[k] = ref_c[0]
                    deltas.append(ref_c[1])
        seen = tuple(int(self.markers[k].id) for k, _ in per)
        corners_all = np.array([v.corners_px for _, v in per]) if per else np.zeros((0, 4, 2))
        common: dict[str, Any] = {
            "markers_seen": seen,
            "per_marker": tuple(v for _, v in per),
            "corners_all_px": corners_all,
            "corners_px": per[0][1].corners_px if per else None,
        }
        vmap = dict(per)
        used = sorted(ideal)
        if not used:
            reasons = [v.reason for _, v in per] + ["duplicate"] * len(dup)
            reason = max(sorted(set(reasons)), key=reasons.count) if reasons else "not_found"
            return self._lost(t, reason, t0, **common)
        dropped: list[int] = []
        fit: _JointFit | None = None
        while len(used) > 1:
            # the best-fitting candidates first: the solve runs from them, the others only
            # when they come close (see _joint)
            seeds = [
                T
                for k in sorted(used, key=lambda k: vmap[k].reprojection_error_px)
                for T in seeds_of[k]
            ]
            if self._last_T is not None:
                seeds.insert(0, self._last_T)
            fit = self._joint(used, seeds, found_c=ideal, second=True)
            r = fit.per_marker_rms_px
            worst = int(np.argmax(r))
            if r[worst] <= self.outlier_px:
                break
            if len(used) == 2 and R_ref is not None:
                # two that disagree: keep the one nearer the reference pose
                d = [
                    min((_angle_between(R_ref, T[:3, :3]) for T in seeds_of[k]), default=math.pi)
                    for k in used
                ]
                worst = int(np.argmax(d))
            dropped.append(used.pop(worst))
        ids_dropped = tuple(int(self.markers[k].id) for k in dropped)
        common["corners_px"] = vmap[used[0]].corners_px
        out_kw: dict[str, Any] = {
            "view_angle_deg": max(vmap[k].view_angle_deg for k in used),
            "edge_contrast": min(
                (vmap[k].edge_contrast for k in used if math.isfinite(vmap[k].edge_contrast)),
                default=math.nan,
            ),
            "markers_dropped": ids_dropped,
        }
        if len(used) == 1:
            # one marker: its own IPPE pose (or its ambiguity, or why it is lost), as the
            # single estimator
            v1 = vmap[used[0]]
            out_kw.update(
                ambiguity_ratio=v1.ambiguity_ratio,
                ambiguous=v1.ambiguous,
                reprojection_error_px=v1.reprojection_error_px,
            )
            if v1.status == "ambiguous":
                return self._ambiguous(t, t0, v1.Ts_palm_object_candidates, used, common, out_kw)
            if v1.status != "ok" or v1.T_palm_object is None:
                return self._lost(t, v1.reason, t0, **common, **out_kw)
            T_po = v1.T_palm_object
            cov = self._covariance(T_po, self._X[used[0]], 4.0 * v1.reprojection_error_px**2)
        else:
            assert fit is not None
            T_po, rms = fit.T_palm_object, fit.rms_px
            # a second local minimum as good as the best (coplanar markers close together,
            # seen head-on): the reference decides as for one marker, else "ambiguous"
            alt = fit.alt
            ratio = math.inf if alt is None else alt.rms_px / max(rms, 1e-9)
            out_kw.update(
                ambiguity_ratio=ratio,
                ambiguous=False,
                reprojection_error_px=rms,
                extra={"edge_offset_m": fit.edge_offset_m},
            )
            chosen = fit
            if alt is not None:
                est = self._per[used[0]]
                j, near_equal, _ = choose_candidate(
                    np.array([T_po[:3, :3], alt.T_palm_object[:3, :3]]),
                    np.array([rms, alt.rms_px]),
                    R_reference=R_ref,
                    ambiguity_ratio=est.ambiguity_ratio,
                    sep_deg=est.ambiguity_sep_deg,
                    margin_deg=est.ambiguity_margin_deg,
                    reference_deg=est.ambiguity_reference_deg,
                )
                out_kw["ambiguous"] = bool(near_equal)
                if j is None:
                    cands = np.array([T_po, alt.T_palm_object])
                    return self._ambiguous(t, t0, cands, used, common, out_kw)
                if j == 1:
                    chosen = alt
                    T_po, out_kw["reprojection_error_px"] = alt.T_palm_object, alt.rms_px
                    out_kw["extra"] = {"edge_offset_m": alt.edge_offset_m}
            if partial and self.partial and self._per[0].refine == "edges":
                aug = self._with_partial(
                    image, chosen, used, ideal, partial, found, deltas or shifts
                )
                if aug is not None:
                    chosen, used_p = aug
                    T_po = chosen.T_palm_object
                    out_kw["reprojection_error_px"] = chosen.rms_px
                    out_kw["extra"] = {
                        "edge_offset_m": chosen.edge_offset_m,
                        # per partly hidden marker (by id), the corners (0-3) it gave
                        "partial_corners": {int(self.markers[k].id): c for k, c in used_p.items()},
                    }
                    out_kw["markers_partial"] = tuple(int(self.markers[k].id) for k in used_p)
            cov = self._cov_of(chosen)
        ids_used = tuple(int(self.markers[k].id) for k in used)
        # too uncertain (a marker too small for its distance, as the single estimator's
        # "uncertain"): 3 sigma of the position along the worst direction over the limit
        max_err = self._per[used[0]].thresholds.max_depth_error_m
        if len(used) == 1:
            sigma_pos = vmap[used[0]].depth_sigma_m
        else:
            from ._pnp_jit import position_variance_max

            # (inf for a covariance that is not finite: a singular fit is too uncertain)
            sigma_pos = math.sqrt(max(position_variance_max(cov), 0.0))
        if 3.0 * sigma_pos > max_err:
            return self._lost(t, "uncertain", t0, **common, **out_kw)
        if self._jumped(T_po, t):
            return self._lost(t, "jump", t0, **common, **out_kw)
        self._prev_T, self._prev_t = self._last_T, self._last_t
        self._last_T = T_po
        self._last_t = t if math.isfinite(t) else self._last_t
        self._state = "ok"
        self._n_ok += 1
        return MarkerSetEstimate(
            t=t,
            status="ok",
            reason="ok",
            T_palm_object=T_po,
            covariance=cov,
            markers_used=ids_used,
            latency_s=time.perf_counter() - t0,
            **common,
            **out_kw,
        )

    def _with_partial(
        self,
        image: NDArray[np.uint8],
        fit: _JointFit,
        used: Sequence[int],
        ideal: dict[int, Array],
        partial: Sequence[int],
        found: dict[int, Array],
        shifts: Sequence[float],
    ) -> tuple[_JointFit, dict[int, tuple[int, ...]]] | None:
        """The joint fit ``fit`` of the whole markers ``used`` redone with the trusted corners
        of the partly hidden markers ``partial`` (:func:`partial_corners`, moved out by the
        whole markers' median border shift): a corner with sigma at most
        ``partial_max_sigma_px`` that ``fit`` predicts within ``partial_gate_px``, two or more
        of a marker. The refit runs from ``fit``'s pose; a partial marker whose corners end
        more than ``partial_gate_px`` (RMS) off it is left out and the fit redone. The new
        fit and, per partial marker used, its corners (indices 0-3); None when no partial
        corner is trusted."""
        from ._edges_jit import partial_gate

        shift = _median_finite(shifts)
        T_co = self._T_camera_palm @ fit.T_palm_object
        R, p = T_co[:3, :3], T_co[:3, 3]
        extra: dict[int, tuple[NDArray[np.intp], Array]] = {}
        for k in partial:
            e = self._per[k]
            got = partial_corners(image, found[k], e.lens, e.fitter.bits, shift_px=shift)
            if got is None:
                continue
            c, sig = got
            trusted = sig <= self.partial_max_sigma_px
            if self.inner_edges and int(trusted.sum()) >= 2:
                # every edge of the marker the finger leaves free, from the trusted corners
                # (the detector's for the others): the hidden corner from the homography
                seed = np.where(trusted[:, None], c, e.lens.undistort(found[k]))
                ref_c = inner_edge_corners(image, seed, e.lens, self._edge_samples[k], rounds=4)
                n_all = len(self._edge_samples[k][0])
                if ref_c is not None and ref_c[3] >= 0.5 * n_all:
                    c, sig = ref_c[0], np.zeros(4)
            # the corners trusted and within the gate of where the fit puts them (none when
            # a corner is behind the camera)
            pc = (self._X[k] + fit.edge_offset_m * self._D[k]) @ R.T + p
            keep = partial_gate(
                pc, *self._fxy, c, sig, float(self.partial_max_sigma_px),
                float(self.partial_gate_px),
            )  # fmt: skip
            if len(keep) >= 2:
                extra[k] = (keep, c[keep])
        while extra:
            idx = list(used)
            Xs = [self._X[k] for k in idx] + [self._X[k][kp] for k, (kp, _) in extra.items()]
            Ds = [self._D[k] for k in idx] + [self._D[k][kp] for k, (kp, _) in extra.items()]
            xs = [ideal[k] for k in idx] + [c for _, c in extra.values()]
            counts = [4] * len(idx) + [len(kp) for kp, _ in extra.values()]
            f = self._solve(
                np.concatenate(Xs),
                np.concatenate(Ds),
                np.concatenate(xs),
                fit.T_palm_object,
                n_markers=len(counts),
                counts=counts,
            )
            if f is None:
                return None
            r = f.per_marker_rms_px[len(idx) :]
            worst = int(np.argmax(r))
            if r[worst] <= self.partial_gate_px and f.per_marker_rms_px.max() <= self.outlier_px:
                return f, {k: tuple(int(i) for i in kp) for k, (kp, _) in extra.items()}
            extra.pop(list(extra)[worst])
        return None

    def _ambiguous(
        self,
        t: float,
        t0: float,
        candidates: Any,
        used: Sequence[int],
        common: dict[str, Any],
        out_kw: dict[str, Any],
    ) -> MarkerSetEstimate:
        self._state = "ambiguous"
        return MarkerSetEstimate(
            t=t,
            status="ambiguous",
            reason="ambiguous",
            markers_used=tuple(int(self.markers[k].id) for k in used),
            Ts_palm_object_candidates=np.asarray(candidates)[:2],
            latency_s=time.perf_counter() - t0,
            **common,
            **out_kw,
        )

    def _lost(self, t: float, reason: str, t0: float, **kw: Any) -> MarkerSetEstimate:
        self._state = "lost"
        return MarkerSetEstimate(
            t=t, status="lost", reason=reason, latency_s=time.perf_counter() - t0, **kw
        )

    def _jumped(self, T_po: Array, t: float) -> bool:
        """The single marker's jump check (``ArucoEstimator._jumped``, with its limits) on the
        set's pose against the set's last one."""
        return ArucoEstimator._jumped(self, T_po, t)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ joint fit
    def _joint(
        self,
        used: Sequence[int],
        seeds: Sequence[Array],
        *,
        found_c: dict[int, Array],
        second: bool = False,
    ) -> _JointFit:
        """The joint fit over the corners of markers ``used`` from the seeds T_palm_object
        (:meth:`_solve` from each): the best minimum, and with ``second`` also the best other
        local minimum (more than 1 deg away) in ``alt``, or None.

        The solve runs from the first seed, then only from seeds more than 1 deg from every
        seed already run whose raw squared error is within ``25x`` that of the best minimum so
        far (plus 4 px^2 a corner): a seed that far off (e.g. a marker's wrong IPPE branch,
        which the other markers contradict) cannot end in a minimum that rivals the best one,
        and skipping it saves the solve (the cost that matters at 30 fps)."""
        from ._pnp_jit import joint_fit

        idx = list(used)
        X = self._X[idx].reshape(-1, 3)
        D = self._D[idx].reshape(-1, 3)
        x = np.concatenate([found_c[k] for k in idx]).reshape(-1, 2)
        close = math.radians(1.0)
        n_par, w2, counts = self._fit_setup(len(idx), None)
        S = np.array(seeds, dtype=np.float64).reshape(-1, 4, 4)
        n, Ts, ssr, pm, bs, Js = joint_fit(
            self._T_camera_palm,
            self._T_palm_camera,
            S,
            X,
            D,
            x,
            counts,
            n_par,
            w2,
            *self._fxy,
            close,
        )
        if n == 0:
            raise VisionError(
                f"the joint fit of markers {idx} found no pose in front of the camera"
            )
        e2 = ssr[:n].tolist()
        order = sorted(range(n), key=e2.__getitem__)  # (stable: the first of equal errors)
        i0 = order[0]

        def fit_of(i: int, alt: _JointFit | None = None) -> _JointFit:
            e = float(e2[i])
            return _JointFit(
                Ts[i], e, math.sqrt(e / len(X)), pm[i], float(bs[i]), Js[i], n_par, w2, alt
            )

        alt = None
        if second:
            for i in order[1:]:
                if _angle_between(Ts[i, :3, :3], Ts[i0, :3, :3]) > close:
                    alt = fit_of(i)
                    break
        return fit_of(i0, alt)

    def _fit_setup(
        self, n_markers: int, counts: Sequence[int] | None
    ) -> tuple[int, float, NDArray[np.int64]]:
        """The joint fit's parameter count (7 with the edge offset: two or more markers and
        ``edge_offset``), the offset prior's weight squared and the corners per marker."""
        n_par = 7 if (self._edge_w is not None and n_markers > 1) else 6
        w2 = 0.0 if (n_par == 6 or self._edge_w is None) else self._edge_w**2
        if counts is None:
            c = self._fours.get(n_markers)
            if c is None:
                c = self._fours[n_markers] = np.full(n_markers, 4, dtype=np.int64)
        else:
            c = np.asarray(counts, dtype=np.int64)
        return n_par, w2, c

    def _residuals(
        self, R: Array, t: Array, b: float, X: Array, D: Array, x: Array, n_par: int
    ) -> tuple[Array, Array] | None:
        """Reprojection residuals (2N,) [px] of object corners ``X`` (N, 3) moved ``b`` [m]
        along ``D`` (N, 3) at ``T_camera_object`` = (R, t), and their Jacobian (2N, n_par)
        with respect to (rotation vector in camera axes about the object origin [rad],
        translation [m], and with ``n_par`` 7 the edge offset ``b``); None when a corner is
        behind the camera. Pinhole ``K`` on undistorted corners (the compiled
        :func:`~workbench.vision._pnp_jit.residuals` that :meth:`_solve` runs)."""
        from . import _pnp_jit

        ok, r, J = _pnp_jit.residuals(
            np.ascontiguousarray(R, dtype=np.float64),
            np.ascontiguousarray(t, dtype=np.float64),
            float(b),
            np.ascontiguousarray(X, dtype=np.float64),
            np.ascontiguousarray(D, dtype=np.float64),
            np.ascontiguousarray(x, dtype=np.float64),
            int(n_par),
            *self._fxy,
        )
        return (r, J) if ok else None

    def _solve(
        self,
        X: Array,
        D: Array,
        x: Array,
        T0: Array,
        *,
        n_markers: int,
        counts: Sequence[int] | None = None,
    ) -> _JointFit | None:
        """Levenberg-Marquardt on the reprojection error of the corners from ``T0``
        (T_palm_object), with the edge offset ``b`` (one for every marker, Gaussian prior of
        ``edge_offset_sigma_m``) when two or more markers are fitted and ``edge_offset`` is
        on; the covariance from the final Jacobian (:meth:`_cov_of`). ``counts``: corners per
        marker, in order, when not four each (a partly hidden marker's trusted corners).

        Damping from 1e-6, x0.1 on an accepted step (floor 1e-9), x10 on a rejected one (stop
        above 1e4); at most 20 steps; converged when a step would move the pose by less than
        1e-7 [rad, m] (damping below 1e-3), or after an accepted step of less than 1e-6 or
        one that lowered the cost by at most 1e-10 of it. One compiled call
        (:func:`~workbench.vision._pnp_jit.lm_solve`): the numpy loop's cost was its calls."""
        from . import _pnp_jit

        n_par, w2, c = self._fit_setup(n_markers, counts)
        ok, T, ssr, pm, b, J = _pnp_jit.lm_solve(
            self._T_camera_palm, self._T_palm_camera, T0, X, D, x, c, n_par, w2, *self._fxy
        )
        if not ok:
            return None
        return _JointFit(
            T_palm_object=T,
            ssr=ssr,
            rms_px=math.sqrt(ssr / len(X)),
            per_marker_rms_px=pm,
            edge_offset_m=b,
            J=J,
            n_par=n_par,
            w2=w2,
        )

    def _cov_of(self, f: _JointFit) -> Array:
        """``s^2 (J^T J)^-1`` (6, 6) of a fit (the pose's block; with the edge offset as a 7th
        parameter its prior enters ``J^T J`` and it is marginalised), ``s^2`` the residual
        variance ``SSR / (2N - n_par)`` floored at ``min_sigma_px^2``; given in palm axes
        (rotation about the object origin, translation). All inf when ``J^T J`` is
        singular."""
        from . import _pnp_jit

        return _pnp_jit.covariance(
            f.J, f.n_par, f.w2, f.ssr, self.min_sigma_px**2, self._B_palm_camera
        )

    def _covariance(self, T_po: Array, X: Array, ssr: float) -> Array:
        """``s^2 (J^T J)^-1`` (6, 6) at ``T_po`` for object points ``X`` (N, 3) (no edge
        offset: one marker)."""
        from . import _pnp_jit

        T_co = self._T_camera_palm @ T_po
        out = self._residuals(T_co[:3, :3], T_co[:3, 3], 0.0, X, X, np.zeros((len(X), 2)), 6)
        if out is None:
            return np.full((6, 6), np.inf)
        return _pnp_jit.covariance(out[1], 6, 0.0, ssr, self.min_sigma_px**2, self._B_palm_camera)


# --------------------------------------------------------------------------- pipeline


def make_vision_estimators(
    episode: Episode, *, options: dict[str, Any] | None = None
) -> tuple[Any, Any]:
    """What the pipeline runs on ``episode``'s frames: (``vision``, ``vision_single`` or None).

    One marker: the single-marker :class:`ArucoEstimator` as ``vision`` (the paper's), no
    ``vision_single``. A set of two or more: :class:`MarkerSetEstimator` as ``vision`` and the
    paper's single marker (the set's first) with :class:`ArucoEstimator` as ``vision_single``,
    so both run on the same frames. ``options`` go to both (thresholds, ``refine``, ``roi``).
    """
    if episode.camera is None or not episode.markers:
        raise VisionError(f"episode {episode.name!r} has no camera or no marker for vision")
    opts = dict(options or {})
    prior = episode.T_palm_object_initial
    set_only = {
        "inner_edges",
        "inner_max_move_px",
        "inner_rounds",
        "outlier_px",
        "min_sigma_px",
        "edge_offset",
        "edge_offset_sigma_m",
        "partial",
        "partial_max_sigma_px",
        "partial_gate_px",
    }
    single_opts = {k: v for k, v in opts.items() if k not in set_only}
    if len(episode.markers) == 1:
        return ArucoEstimator(episode.camera, episode.markers[0], prior=prior, **single_opts), None
    return (
        MarkerSetEstimator(episode.camera, episode.markers, prior=prior, **opts),
        ArucoEstimator(episode.camera, episode.markers[0], prior=prior, **single_opts),
    )


class VisionRecorder:
    """Collects one vision estimator's results per camera frame into an EstimateTrack
    (the pipeline's ``vision_single`` source, and the set's extra columns of ``vision``)."""

    def __init__(self, source: str, n_frames: int) -> None:
        F = n_frames
        self.source = source
        self.T = np.full((F, 4, 4), np.nan)
        self.status = ["lost"] * F
        self.reason = [""] * F
        self.reproj = np.full(F, np.nan)
        self.ratio = np.full(F, np.nan)
        self.lat = np.full(F, np.nan)
        self.corners = np.full((F, 4, 2), np.nan)
        self.n_used = np.zeros(F)
        self.n_seen = np.zeros(F)
        self.cov = np.full((F, 6, 6), np.nan)

    def add(self, idx: int, v: Any) -> None:
        self.status[idx] = v.status
        self.reason[idx] = v.reason
        self.reproj[idx] = v.reprojection_error_px
        self.ratio[idx] = v.ambiguity_ratio
        self.lat[idx] = v.latency_s
        if v.corners_px is not None:
            self.corners[idx] = v.corners_px
        if v.status == "ok" and v.T_palm_object is not None:
            self.T[idx] = v.T_palm_object
        used = getattr(v, "markers_used", None)
        if used is not None:
            self.n_used[idx] = len(used)
            self.n_seen[idx] = len(v.markers_seen)
            if v.covariance is not None:
                self.cov[idx] = v.covariance
        else:
            self.n_used[idx] = self.n_seen[idx] = float(v.status == "ok")

    def missing(self, idx: int) -> None:
        self.reason[idx] = "missing"

    def set_extra(self) -> dict[str, Array]:
        """The marker set's columns for the ``vision`` track's ``extra``."""
        return {"markers_used": self.n_used, "markers_seen": self.n_seen, "covariance": self.cov}

    def track(self, t: Array) -> EstimateTrack:
        return EstimateTrack(
            source=self.source,
            t=np.asarray(t, dtype=float),
            Ts_palm_object=self.T,
            status=tuple(self.status),
            latency_s=self.lat,
            extra={
                "reprojection_error_px": self.reproj,
                "ambiguity_ratio": self.ratio,
                "corners_px": self.corners,
                "reason": np.array(self.reason, dtype=object),
            },
        )


# --------------------------------------------------------------------------- comparison

#: The Fig. 5 comparison's rows on a marker-set scene, in order.
COMPARED = ("vision_single", "vision", "tactile_rigid", "tactile_paper", "fused")


def comparison(result: Any, *, occluded_below: float = 0.99) -> dict[str, Any]:
    """Side by side on one run: the paper's single marker, the set, touch and fused.

    Per source, at the camera frames (each source taken at its latest sample, the geodesic
    rotation error against ground truth [deg] and the translation error [mm]):

    - ``fraction_lost``: frames without a trusted pose;
    - ``error_while_seen_deg``: mean / max over the frames with a pose; ``translation_*_mm``;
    - ``error_overall_deg``: mean / max over every frame, holding the last pose while lost
      (the initial pose before the first): what a user of that source alone would see;
    - ``error_on_frames_both_visions_see_deg``: over the frames where both ``vision`` and
      ``vision_single`` have a pose (the same moments for every source).

    With per-marker visibility (a rendered episode: ``frames.visible_fractions`` (F, M)):
    ``all_hidden_frames`` the frames where no marker shows whole (every visible fraction below
    ``occluded_below``), and for the set ``lost_frames`` and ``lost_while_some_marker_whole``
    (frames lost although a marker was fully in view).
    """
    from ..geometry import rotation_error_deg
    from ..pipeline import _at_times, _gt_at

    ep = result.episode
    ft = result.occlusion_t
    out: dict[str, Any] = {"sources": {}}
    if ft is None or len(ft) == 0 or ep.gt_t is None:
        return out
    gt = _gt_at(ep, ft)
    assert gt is not None
    both = np.ones(len(ft), dtype=bool)  # frames where both vision sources have a pose
    for name in ("vision", "vision_single"):
        tr = result.tracks.get(name)
        if tr is not None:
            both &= _at_times(tr, ft)[1]
    for name in COMPARED:
        tr = result.tracks.get(name)
        if tr is None:
            continue
        T, ok = _at_times(tr, ft)
        ok = ok & np.all(np.isfinite(T[:, :3, 3]), axis=1)
        held = T.copy()
        last = ep.T_palm_object_initial
        for i in range(len(ft)):
            if ok[i]:
                last = T[i]
            else:
                held[i] = last
        e_seen = np.asarray(rotation_error_deg(T[ok, :3, :3], gt[ok, :3, :3]), dtype=float)
        e_all = np.asarray(rotation_error_deg(held[:, :3, :3], gt[:, :3, :3]), dtype=float)
        tr_seen = 1000 * np.linalg.norm(T[ok, :3, 3] - gt[ok, :3, 3], axis=1)
        out["sources"][name] = {
            "frames": len(ft),
            "fraction_lost": float(1.0 - ok.mean()),
            "error_while_seen_deg": {
                "mean": float(e_seen.mean()) if ok.any() else None,
                "max": float(e_seen.max()) if ok.any() else None,
            },
            "translation_while_seen_mm": {
                "mean": float(tr_seen.mean()) if ok.any() else None,
                "max": float(tr_seen.max()) if ok.any() else None,
            },
            "error_overall_deg": {"mean": float(e_all.mean()), "max": float(e_all.max())},
        }
        common = both & ok
        if common.any():
            e_c = np.asarray(rotation_error_deg(T[common, :3, :3], gt[common, :3, :3]), dtype=float)
            out["sources"][name]["error_on_frames_both_visions_see_deg"] = {
                "frames": int(common.sum()),
                "mean": float(e_c.mean()),
                "max": float(e_c.max()),
            }
    vf = getattr(ep.frames, "visible_fractions", None)
    if vf is not None and np.asarray(vf).ndim == 2 and np.isfinite(vf).all():
        vf = np.asarray(vf, dtype=float)
        some_whole = (vf >= occluded_below).any(axis=1)
        out["markers"] = len(ep.markers)
        out["all_hidden_frames"] = np.flatnonzero(~some_whole).tolist()
        vt = result.tracks.get("vision")
        if vt is not None:
            lost = ~vt.ok
            out["lost_frames"] = np.flatnonzero(lost).tolist()
            out["lost_while_some_marker_whole"] = np.flatnonzero(lost & some_whole).tolist()
            out["markers_whole_per_frame_min"] = int((vf >= occluded_below).sum(axis=1).min())
    return out


def comparison_table(comp: dict[str, Any]) -> str:
    """The comparison as a Markdown table (rows in :data:`COMPARED` order)."""
    rows = [
        "| source | fraction lost | error while seen, mean / max [deg] | "
        "error overall (last pose held), mean / max [deg] | "
        "error on the frames both visions see, mean / max [deg] |",
        "|---|---|---|---|---|",
    ]
    for name, m in comp.get("sources", {}).items():
        s = m["error_while_seen_deg"]
        o = m["error_overall_deg"]
        seen = "-" if s["mean"] is None else f"{s['mean']:.2f} / {s['max']:.2f}"
        c = m.get("error_on_frames_both_visions_see_deg")
        both = "-" if c is None else f"{c['mean']:.2f} / {c['max']:.2f} ({c['frames']} frames)"
        rows.append(
            f"| {name} | {100 * m['fraction_lost']:.1f} % | {seen} | "
            f"{o['mean']:.2f} / {o['max']:.2f} | {both} |"
        )
    return "\n".join(rows)
