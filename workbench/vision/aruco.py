"""ArUco marker pose: the vision baseline the paper compares touch with (Garrido-Jurado 2014).

:class:`ArucoEstimator` turns one camera image into ``T_palm_object``, "lost" or "ambiguous":

1. detection (:func:`detect_markers`): ``cv2.aruco.ArucoDetector`` once on the image; only
   the scene's marker id counts (dictionary, id and size come from the
   :class:`workbench.episode.MarkerSpec`, never from a constant);
2. corners (:class:`EdgeFitter`, ``refine="edges"``, default): a straight line is fitted to each
   of the black square's four edges, through sub-pixel edge points (the gradient centroid of 12
   intensity profiles across the edge, bilinear samples over +-0.6 module), and neighbouring
   lines are intersected (the array work compiled with numba: :mod:`workbench.vision._fit_jit`,
   loaded on the first fit, not on import). All of it happens in **undistorted** pixel coordinates
   (:class:`Lens`): the profiles are laid out along the straight edges of the ideal pinhole
   image and mapped through the camera's distortion (``dist``) to sample the real image, so a
   lens that bends the edges (phone and webcam lenses) does not bend the fit. OpenCV's
   ``CORNER_REFINE_SUBPIX`` assumes a right-angled corner and is off by 0.5-1.5 px on a marker
   seen obliquely; the line fit is within ~0.1 px. Then the black border's width is measured
   where the bit inside it is white (its inner edge located the same way, on profiles laid
   by the fitted corners' homography): blur followed by a non-linear response (white clipped
   by the exposure, gamma, sharpening) moves every black-white edge into the black by the
   same amount, which makes the border thinner by twice that while the module pitch stays;
   the edges are moved back out by it (``EdgeFit.border_shift_px``). ``"subpix"`` and
   ``"none"`` select OpenCV's;
3. trust (:func:`check_marker`): a marker partly under a finger can still be "found" with a
   corner pulled onto the finger's outline. Such a detection is rejected ("lost") when an edge
   is not straight, or the border profile across an edge lacks the marker's own black-to-white
   step (below ``min_edge_contrast`` of what an affine model of the light over the marker,
   fitted robustly to all 48 profiles, predicts there: shading, vignetting and exposure vary
   smoothly, a finger does not), or when the four edges' border shifts disagree by more than
   ``max_border_spread_px`` (plus noise and blur terms): an edge that is a finger's outline
   lying over the border is straight and steps from dark to light, but its border is thinner
   than the others'. The straightness limit
   scales with the image: the image noise ``sigma`` [grey levels] is measured on the marker's
   window (Immerkaer 1996) and the edge width ``w`` [px] (blur) on the profiles, and the
   allowed RMS residual is ``hypot(max_edge_residual_px, edge_noise_k * 0.33 * m * sigma / C)
   + edge_blur_k * max(0, w - 0.5) * w / m`` with ``m`` the module across the edge [px] and ``C``
   the median edge contrast (0.33 m sigma / C is the RMS line residual of the gradient-centroid
   edge points measured on anti-aliased synthetic views with Gaussian noise of 0-10 grey levels
   at 4-7 px modules; the blur term allows for neighbouring bits bleeding into a blurred
   profile). A corner near the image border, or a reprojection error above
   ``max_reprojection_rel`` of the side (clamped to [``min_reprojection_px``,
   ``max_reprojection_px``], and never below 3 corner standard deviations) also reject, and so
   does a marker too small for its distance ("uncertain"): three standard deviations of the
   distance the side length gives (``Z sigma_c / s``, with the corner's ``sigma_c`` at least
   ``corner_sigma_floor_px`` + 0.1 x the edge width beyond 0.5 px) above ``max_depth_error_m``
   (10 mm, the false-acceptance tolerance of the vision sweep);
4. pose (:func:`ippe_candidates`, :func:`choose_candidate`):
   ``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` on the undistorted corners gives both
   solutions of the planar pose problem with their reprojection errors ``e1 <= e2``. They are
   *near-equally good* when ``e2 < ambiguity_ratio * max(e1, sigma_c)``, with ``sigma_c`` the
   corners' standard deviation (the line fit's, at least ``ambiguity_sigma_floor_px`` + 0.1 x
   the edge width beyond 0.5 px: a ratio of two errors far below the corner noise decides
   nothing). Then two solutions less than ``ambiguity_sep_deg`` apart are no flip (the one
   nearer the motion predicts is taken); otherwise a reference is weighed against the
   corners: the log odds of the two solutions are the errors' ``2 (e2^2 - e1^2) / sigma_c^2``
   plus the reference's ``(d2^2 - d1^2) / (2 sigma_ref^2)`` (``sigma_ref`` is
   ``reference_sigma_deg`` grown by the extrapolation), and one is taken when they exceed
   ``ambiguity_min_log_odds`` (and it is within ``ambiguity_reference_deg`` of the
   reference). The reference is the orientation predicted at
   constant angular velocity from the last two *decided* poses (decided by their errors or by
   a reference, never a pick between close solutions: a chain of such picks can lock onto the
   mirrored branch where the object turns through head-on), while the last is at most
   ``reference_window_s`` old; before any, the ``prior`` (e.g. the episode's known initial
   pose, the paper's A5); once the decided poses are older, the prior and the last decided
   pose decide only when each of them decides and they agree (by the margin rule: nearer by
   more than ``ambiguity_margin_deg`` and a quarter of the separation). Else two solutions
   less than ``ambiguity_midpoint_deg`` apart (seen almost head-on) give the pose halfway
   between them, within half their separation of either (never a reference); farther apart
   the status is ``"ambiguous"``: no pose, both candidates in
   ``VisionEstimate.Ts_palm_object_candidates`` (fusion takes the one consistent with touch);
   and whichever solution was picked (``flip_check``), when the last decided pose, allowing for
   the time since and the rate the decided poses show, is nearer the other solution by more
   than the margin rule's margin, neither is taken (midpoint or ``"ambiguous"``, reason
   ``"flip"``; :meth:`ArucoEstimator._flip_conflict`): the corners' errors are weighed with a
   noise floor that clipped white exceeds several times, so they do not overrule the motion;
5. ``T_palm_object = T_palm_camera T_camera_marker inv(T_object_marker)``; a pose that jumps
   from the last trusted one by more than ``max_jump_deg`` / ``max_jump_m`` plus
   ``max_speed_deg_s`` / ``max_speed_m_s`` times the elapsed time (while the last trusted pose
   is at most ``jump_window_s`` old) is rejected ("jump").

The per-marker steps are functions (:func:`detect_markers`, :class:`EdgeFitter`,
:func:`check_marker`, :func:`ippe_candidates`, :func:`choose_candidate`) so that multi-marker
estimators call them for each marker. While the marker is tracked (``roi``, default), detection
runs on a view of the image around the last corners (one marker side of margin), and on the
whole image only when the marker is not there: ``workbench.vision.bench`` times the whole
estimate against the bare ``detectMarkers`` on the same frames.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..episode import CameraSpec, MarkerSpec
from ..errors import VisionError
from ..geometry import check_transform, inv_T
from ..markers import aruco_dictionary, marker_corners_marker

Array = NDArray[np.float64]

__all__ = [
    "ArucoEstimator",
    "EdgeFit",
    "EdgeFitter",
    "Lens",
    "TrustThresholds",
    "VisionEstimate",
    "bare_opencv_pose",
    "check_marker",
    "choose_candidate",
    "detect_markers",
    "estimate_noise",
    "fit_edges",
    "ippe_candidates",
    "make_detector",
]

Reason = Literal[
    "ok",
    "not_found",
    "reprojection",
    "edges",
    "border",
    "uncertain",
    "jump",
    "duplicate",
    "ambiguous",
    "flip",
]


@dataclass(frozen=True)
class VisionEstimate:
    """One frame's vision result.

    ``status`` "ok" (``T_palm_object`` (4, 4) given), "lost" (``T_palm_object`` None; ``reason``
    says why: not_found, reprojection, edges, border, uncertain, jump, duplicate) or
    "ambiguous" (the two
    IPPE solutions are near-equally good and no reference decided, reason "ambiguous", or the
    corners picked one and the last decided pose sides with the other, reason "flip": no pose,
    both in ``Ts_palm_object_candidates`` (2, 4, 4), lowest reprojection error first).
    ``corners_px`` (4, 2) the detected corners (image pixels) when the marker was found (also
    when rejected); ``T_camera_marker`` (4, 4) the chosen PnP solution when there was one;
    ``reprojection_error_px`` RMS [px] of the chosen (or best) solution; ``ambiguity_ratio``
    e2/e1 of the two IPPE solutions (inf when only one); ``ambiguous`` whether the errors were
    near-equal (then a reference decided, or the status is "ambiguous"); ``edge_contrast`` the
    worst edge profile's contrast over the median; ``edge_residual_px`` the worst edge's RMS
    line residual [px] and ``edge_limit_px`` its allowed value on this image; ``noise_levels``
    the measured image noise [grey levels]; ``edge_width_px`` the measured edge width (blur)
    [px]; ``depth_sigma_m`` the predicted standard deviation of the marker's distance [m];
    ``latency_s`` [s]; ``view_angle_deg`` the angle between the marker's normal and the
    line of sight to it [deg] (0: seen head-on, where the tilt is least determined).
    """

    t: float
    status: Literal["ok", "lost", "ambiguous"]
    reason: str
    T_palm_object: Array | None = None
    T_camera_marker: Array | None = None
    corners_px: Array | None = None
    reprojection_error_px: float = math.nan
    ambiguity_ratio: float = math.nan
    ambiguous: bool = False
    edge_contrast: float = math.nan
    latency_s: float = math.nan
    view_angle_deg: float = math.nan
    edge_residual_px: float = math.nan
    edge_limit_px: float = math.nan
    noise_levels: float = math.nan
    edge_width_px: float = math.nan
    depth_sigma_m: float = math.nan
    Ts_palm_object_candidates: Array | None = None


def make_detector(dictionary: str, *, refine: bool | str = True) -> Any:
    """A ``cv2.aruco.ArucoDetector`` for ``dictionary``.

    ``refine``: True or ``"subpix"``: OpenCV's sub-pixel corner refinement; False, ``"none"``
    or ``"edges"`` (the estimator's own line fit comes after): none.
    """
    import cv2

    params = cv2.aruco.DetectorParameters()
    if refine is True or refine == "subpix":
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    elif refine not in (False, "none", "edges"):
        raise ValueError(f"refine must be 'edges', 'subpix' or 'none', got {refine!r}")
    return cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)


def _median(a: Array) -> float:
    """The median of a small 1-D array (np.median's checks cost more than the sort)."""
    v = np.sort(a)
    k = len(v)
    return float(0.5 * (v[(k - 1) // 2] + v[k // 2]))


def _bounds(c: Array) -> tuple[float, float, float, float]:
    """(x min, y min, x max, y max) of corners (4, 2): in floats (numpy's reductions cost more
    than the four comparisons)."""
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = c.tolist()
    return min(x0, x1, x2, x3), min(y0, y1, y2, y3), max(x0, x1, x2, x3), max(y0, y1, y2, y3)


_KERNELS: dict[str, Any] = {}


def _kernel(module: str, name: str) -> Any:
    """The compiled kernel ``name`` of ``workbench.vision.<module>``, imported on its first
    use (numba loads then, not when this module is imported) and kept: an import statement
    per call costs about a microsecond, and these are called many times a frame."""
    f = _KERNELS.get(name)
    if f is None:
        import importlib

        f = _KERNELS[name] = getattr(importlib.import_module(f"{__package__}.{module}"), name)
    return f


def _angle_between(Ra: Array, Rb: Array) -> float:
    """Geodesic angle [rad] between two rotation matrices (3, 3) (or the rotation blocks of
    two (4, 4)): ``acos((trace(Ra^T Rb) - 1) / 2)``, the trace being the sum of the
    elementwise products, clamped to [-1, 1] (pi for a nan). The compiled
    :func:`~workbench.vision._pnp_jit.angle_between` (imported on the first call): a frame
    takes a dozen of these, and numpy's ``vdot`` of two (3, 3) slices costs 4x its sum."""
    return float(_kernel("_pnp_jit", "angle_between")(Ra, Rb))


# --------------------------------------------------------------------------- lens


class Lens:
    """Pinhole ``K`` (3, 3) with OpenCV distortion ``dist`` (4, 5, 8, 12 or 14 coefficients).

    :meth:`undistort` maps image pixels to ideal (undistorted) pixels of the same ``K``;
    :meth:`distort` maps ideal pixels to image pixels. Both are the identity for ``dist`` all
    zero (no work done).
    """

    def __init__(self, K: Array, dist: Array | None = None) -> None:
        import cv2

        self.K = np.ascontiguousarray(K, dtype=np.float64)
        d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
        self.dist = d
        self.ideal = not bool(np.any(d != 0.0))
        self._fx, self._fy = float(self.K[0, 0]), float(self.K[1, 1])
        self._cx, self._cy = float(self.K[0, 2]), float(self.K[1, 2])
        self._skew = float(self.K[0, 1])
        k = np.zeros(5)
        k[: min(5, len(d))] = d[:5]
        self._simple = len(d) <= 5 and self._skew == 0.0
        self._k = k
        self._cv2 = cv2
        # how the edge fit's kernels (workbench.vision._fit_jit) distort: 0 not at all, 1 the
        # five-coefficient model of distort() with these parameters, 2 by calling distort()
        self._jit_mode = 0 if self.ideal else 1 if self._simple else 2
        self._jit_lp = np.array([self._fx, self._fy, self._cx, self._cy, *k.tolist()])

    def undistort(self, px: Array) -> Array:
        """Ideal pixels (N, 2) of image pixels ``px`` (N, 2)."""
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        if self.ideal:
            return p.copy()
        cv2 = self._cv2
        out = cv2.undistortPoints(
            p.reshape(-1, 1, 2),
            self.K,
            self.dist,
            R=None,
            P=self.K,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-6),
        )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def distort(self, px: Array) -> Array:
        """Image pixels of ideal pixels ``px`` (..., 2) (same shape)."""
        p = np.asarray(px, dtype=np.float64)
        if self.ideal:
            return p
        shape = p.shape
        p = p.reshape(-1, 2)
        if not self._simple:
            x = (p[:, 0] - self._cx) / self._fx
            y = (p[:, 1] - self._cy) / self._fy
            pts = np.column_stack([x, y, np.ones_like(x)])
            out, _ = self._cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
            return np.asarray(out, dtype=np.float64).reshape(shape)
        k1, k2, p1, p2, k3 = self._k
        x = (p[:, 0] - self._cx) / self._fx
        y = (p[:, 1] - self._cy) / self._fy
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        out = np.empty_like(p)
        out[:, 0] = xd * self._fx + self._cx
        out[:, 1] = yd * self._fy + self._cy
        return out.reshape(shape)


def remap_points(
    image: NDArray[np.uint8], grid: NDArray[np.float32], n: int | None = None
) -> NDArray[np.uint8]:
    """``cv2.remap`` (bilinear) of the image at the sample points ``grid`` (..., 2) float32
    [image px]: (N, C) uint8 with ``N`` the points (C = 1 for a grey image), the same values
    as remapping ``grid`` itself. The points are laid out as rows of 64: OpenCV's remap
    costs per destination row, and a map of many short rows (profiles of 9-13 samples)
    costs 1.7-2.6x one of long rows. ``n``: only the first ``n`` points are wanted (a grid
    already padded to a multiple of 64 points is then not copied)."""
    import cv2

    flat = grid.reshape(-1, 2)
    n = len(flat) if n is None else int(n)
    pad = -len(flat) % 64
    if pad:
        flat = np.concatenate([flat, np.zeros((pad, 2), dtype=np.float32)])
    out = cv2.remap(image, flat.reshape(-1, 64, 2), None, cv2.INTER_LINEAR)
    return out.reshape(len(flat), -1)[:n]


def square_homographies(
    square: NDArray[np.float32],
    corners: Array,
    want: NDArray[np.bool_] | None = None,
    *,
    normalize: bool = False,
) -> Array:
    """``cv2.getPerspectiveTransform(square, corners[k])`` for every marker ``k`` (or those
    ``want``): (K, 3, 3), each OpenCV's to the bit (the compiled
    :func:`~workbench.vision._jit.perspective_many`; OpenCV itself for the degenerate ones it
    solves another way). ``square`` (4, 2) or (K, 4, 2) float32; ``corners`` (K, 4, 2)
    float64 (rounded to float32, as OpenCV is given them) or float32. Rows not wanted are
    not written. ``normalize``: each over its ``[2, 2]`` (already 1 but for OpenCV's
    degenerate answers)."""
    sq = square if square.ndim == 3 else square[None]
    K = len(corners)
    out = np.empty((K, 3, 3))
    ok = np.ones(K, dtype=np.bool_) if want is None else want.copy()
    if not _kernel("_jit", "perspective_many")(sq, corners, out, ok):
        import cv2

        for k in np.flatnonzero(~ok if want is None else want & ~ok).tolist():
            H = cv2.getPerspectiveTransform(
                sq[k if len(sq) > 1 else 0], np.asarray(corners[k], dtype=np.float32)
            )
            if normalize:
                with np.errstate(all="ignore"):
                    H = H / H[2, 2]
            out[k] = H
    return out


# --------------------------------------------------------------------------- detection


def detect_markers(
    detector: Any, image: NDArray[np.uint8], box: tuple[int, int, int, int] | None = None
) -> tuple[NDArray[np.int64], Array]:
    """All markers ``detector.detectMarkers`` finds: ids (N,) and corners (N, 4, 2) in
    full-image pixels (ArUco order). ``box`` (x0, y0, x1, y1): detect in that window only.

    OpenCV 5 may give ids that are not None while corners is empty: that is no marker.
    A colour image is made grey here as the detector would make it (``COLOR_BGR2GRAY``,
    the same pixels): the detector given a window of a colour image copies and converts
    it, which costs about 10 % more than converting it here.
    """
    import cv2

    if box is None:
        view, dx, dy = image, 0, 0
    else:
        x0, y0, x1, y1 = box
        view, dx, dy = image[y0:y1, x0:x1], x0, y0
    if view.ndim == 3 and view.shape[2] == 3:
        view = cv2.cvtColor(view, cv2.COLOR_BGR2GRAY)
    corners, ids, _ = detector.detectMarkers(view)
    if ids is None or len(corners) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 2))
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    if dx or dy:
        c += (dx, dy)
    return np.asarray(ids, dtype=np.int64).ravel()[: len(c)], c


#: The difference of two Laplacians of :func:`estimate_noise` (Immerkaer 1996).
_IMMERKAER = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]], dtype=np.float32)


def estimate_noise(image: NDArray[np.uint8], box: tuple[int, int, int, int]) -> float:
    """Standard deviation [grey levels] of the image noise in ``box`` (x0, y0, x1, y1).

    Immerkaer (1996), "Fast noise variance estimation": the mean absolute response to the
    difference of two Laplacians (which cancels locally linear intensity), times
    ``sqrt(pi / 2) / 6``. Edges add a little, so this errs on the noisy side.
    """
    import cv2

    x0, y0, x1, y1 = box
    patch: Any = image[y0:y1, x0:x1]
    if patch.ndim == 3:
        patch = cv2.cvtColor(np.ascontiguousarray(patch), cv2.COLOR_RGB2GRAY)
    h, w = patch.shape[:2]
    if h < 3 or w < 3:
        return 0.0
    # integer grey levels: the response is an exact integer (|r| <= 16 x 255), its sum too
    resp = cv2.filter2D(patch, cv2.CV_16S, _IMMERKAER)[1:-1, 1:-1]
    mean = np.float32(cv2.norm(resp, cv2.NORM_L1)) / ((h - 2) * (w - 2))  # float32 mean
    return float(mean * (math.sqrt(math.pi / 2.0) / 6.0))


# --------------------------------------------------------------------------- edge fit


@dataclass(frozen=True)
class EdgeFit:
    """The edge-line fit of one marker.

    ``corners_px`` (4, 2) image pixels; ``corners_ideal`` (4, 2) the same in undistorted pixels
    (what PnP takes with ``dist`` zero); ``residual_px`` the worst edge's RMS distance of its
    edge points from the fitted line [px]; ``mean_residual_px`` the mean over the four edges;
    ``contrast`` the worst profile's step (quiet zone minus border) over the smooth light model
    fitted to all profiles; ``contrast_levels`` the median
    contrast [grey levels]; ``module_px`` the smallest module across an edge [px];
    ``width_px`` the median edge width (gradient spread, blur) [px]; ``border_shift_px`` how far
    the black border's edges moved into the black [px] (measured from the border's width where
    the bit inside it is white, see :meth:`EdgeFitter.fit`; the corners are already corrected by
    it; NaN when not measured) and ``border_spread_px`` the largest difference of that shift
    between two edges [px] (an edge that is not the marker's: a finger's outline).
    """

    corners_px: Array
    corners_ideal: Array
    residual_px: float
    mean_residual_px: float
    contrast: float
    contrast_levels: float
    module_px: float
    width_px: float
    border_shift_px: float = math.nan
    border_spread_px: float = math.nan


class EdgeFitter:
    """Edge-line corners of an ArUco marker with ``bits`` bits a side (see the module docstring),
    in the undistorted coordinates of ``lens``. ``min_contrast_levels``: a median edge contrast
    below this [grey levels] is no marker border."""

    def __init__(
        self,
        bits: int,
        lens: Lens,
        *,
        min_contrast_levels: float = 20.0,
        pattern: NDArray[np.integer] | None = None,
    ) -> None:
        import cv2

        self._cv2 = cv2
        self.bits = int(bits)
        self.lens = lens
        self.min_contrast_levels = float(min_contrast_levels)
        self._line_s = np.linspace(0.15, 0.85, 12)
        self._line_offs = np.linspace(-0.6, 0.6, 13)
        self._line_offs_inner = np.linspace(-0.45, 0.45, 10)
        self._gray_weights = np.array([0.299, 0.587, 0.114])
        self._inner: list[tuple[Array, Array]] | None = None
        self._inner_hom: Array | None = None
        self._layout1: tuple[Any, ...] | None = None
        n = self.bits + 2
        self._inner_square = np.array([[0, 0], [n, 0], [n, n], [0, n]], dtype=np.float32)
        if pattern is not None:
            self._inner = self._inner_samples(np.asarray(pattern))
            pts = [p for p, _ in self._inner if len(p)]
            self._inner_counts = [len(p) for p, _ in self._inner]
            if len(pts) >= 2:
                P = np.concatenate(pts)
                self._inner_shape = P.shape[:2]
                self._inner_hom = np.column_stack([P.reshape(-1, 2), np.ones(P.size // 2)])
                self._layout1 = _make_layout([self])

    def _inner_samples(self, pattern: NDArray[np.integer]) -> list[tuple[Array, Array]]:
        """Per edge, the marker-plane points (module units, square (0, 0)-(n, n), y down) of
        the profiles across the *inner* edge of the black border, where the bit inside is
        white and the profile is at least 0.2 module from the bit's neighbours along the edge:
        ``(points (k, P, 2), offsets (P,))`` laid from the border (black) into the bit."""
        b = self.bits
        n = b + 2
        if pattern.shape != (b, b):
            raise VisionError(f"marker pattern must be {b}x{b} bits, got {pattern.shape}")
        starts = np.array([[0.0, 0.0], [n, 0.0], [n, n], [0.0, n]])
        along = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
        inward = np.array([[0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, 0.0]])
        s = np.linspace(0.05, 0.95, 19)
        out = []
        for k in range(4):
            p = starts[k] + (s * n)[:, None] * along[k]
            u = s * n
            frac = u - np.floor(u)
            cell = p + 1.5 * inward[k]
            col = np.floor(cell[:, 0]).astype(int) - 1
            row = np.floor(cell[:, 1]).astype(int) - 1
            ok = (frac >= 0.2) & (frac <= 0.8) & (col >= 0) & (col < b) & (row >= 0) & (row < b)
            ok[ok] &= pattern[row[ok], col[ok]] > 0
            v = 1.0 + self._line_offs_inner
            pts = p[ok][:, None, :] + v[None, :, None] * inward[k]
            out.append((pts, v))
        return out

    def fit(self, image: NDArray[np.uint8], corners_px: Array) -> EdgeFit | None:
        """Fit the four edges around detected corners (4, 2) [image px]; None when an edge
        shows no dark-to-light transition or the fit wanders from the detected square.
        (:func:`fit_edges` of this one marker: one implementation for one and many.)"""
        c = np.asarray(corners_px, dtype=np.float64).reshape(1, 4, 2)
        return _fit_markers([self], image, c)[0]


def fit_edges(
    fitters: Sequence[EdgeFitter], image: NDArray[np.uint8], corners_px: Array
) -> list[EdgeFit | None]:
    """:meth:`EdgeFitter.fit` of several markers in one image at once: ``fitters[k]`` on the
    detected corners ``corners_px[k]`` (M, 4, 2). Each step (two ``remap`` calls, the compiled
    kernels between them, see :func:`_fit_markers`) runs once over all the markers: a fit's
    cost is mostly per call, not per marker. Fitters must share the bit count, lens and
    contrast limit (one dictionary, one camera); otherwise each ``fit`` runs alone."""
    M = len(fitters)
    cs = np.asarray(corners_px, dtype=np.float64).reshape(M, 4, 2)
    if M == 0:
        return []
    f0 = fitters[0]
    if any(
        f.bits != f0.bits
        or f.min_contrast_levels != f0.min_contrast_levels
        or not (
            f.lens is f0.lens
            or (np.array_equal(f.lens.K, f0.lens.K) and np.array_equal(f.lens.dist, f0.lens.dist))
        )
        for f in fitters[1:]
    ):
        return [f.fit(image, c) for f, c in zip(fitters, cs, strict=True)]
    return _fit_markers(list(fitters), image, cs)


def _fit_markers(F: list[EdgeFitter], image: NDArray[np.uint8], cs: Array) -> list[EdgeFit | None]:
    """The edge fit (see :meth:`EdgeFitter.fit` and the module docstring) of markers whose
    fitters ``F`` share bits, lens and contrast limit, on detected corners ``cs`` (M, 4, 2)
    [image px], all 4 M edges at once. ``lens.undistort`` of the corners, then compiled
    kernels (numba, :mod:`workbench.vision._fit_jit`, imported here: importing this module
    does not load numba) around the two ``cv2.remap`` calls: the sample grid (distorted and
    rounded for ``remap``); grey levels, contrast and light model, gradient centroids, line
    fits and corners; then the border shifts and the lines moved by them
    (:func:`_border_shifts`). The numpy version of these steps cost its per-call overhead
    dozens of times (tests/_ref_fit_edges.py keeps it, to test that this fit is the same).
    A marker that fails a step (an edge too short, too little contrast, lines that do not
    cross, corners that wandered) gives None; each marker's fit is its own."""
    from . import _fit_jit as J

    f0 = F[0]
    lens = f0.lens
    M = len(F)
    E = 4 * M
    mode, lp = lens._jit_mode, lens._jit_lp
    ls, lo = f0._line_s, f0._line_offs
    c = lens.undistort(cs.reshape(E, 2))
    st = np.empty(M, dtype=np.int64)
    geo = np.empty((E, J.geo_columns(len(ls))))
    grid = np.empty(J.grid_shape(E * len(ls) * len(lo)), np.float64 if mode == 2 else np.float32)
    if not J.edge_grid(c, f0.bits, ls, lo, mode, lp, st, geo, grid):
        return [None] * M
    if mode == 2:
        grid = lens.distort(grid).astype(np.float32)
    prof = remap_points(image, grid, E * len(ls) * len(lo))
    mk = np.empty((M, J.MK))
    cf = np.empty((M, 4, 2), dtype=np.float32)
    if not J.edge_lines(prof, f0._gray_weights, ls, lo, f0.min_contrast_levels, c, st, geo, mk, cf):
        return [None] * M
    corners = np.empty((M, 4, 2))
    img_px = np.empty((M, 4, 2))
    _border_shifts(F, image, cf, st, geo, mk, corners, img_px)
    if mode == 2:
        img_px = lens.distort(corners)
    rows, st_l = mk.tolist(), st.tolist()
    return [
        None
        if st_l[j]
        else EdgeFit(
            corners_px=img_px[j],
            corners_ideal=corners[j],
            residual_px=r[J.K_RMAX],
            mean_residual_px=r[J.K_RMEAN],
            contrast=r[J.K_RATIO],
            contrast_levels=r[J.K_MED],
            module_px=r[J.K_ACR],
            width_px=r[J.K_WIDTH],
            border_shift_px=r[J.K_SHIFT],
            border_spread_px=r[J.K_SPREAD],
        )
        for j, r in enumerate(rows)
    ]


#: Per set of fitters (their ids, and the fitters kept so the ids stay theirs): their inner
#: border samples concatenated, for :func:`_border_shifts`.
_INNER_CACHE: dict[tuple[int, ...], tuple[Any, ...]] = {}


def _make_layout(fitters: Sequence[EdgeFitter]) -> tuple[Any, ...]:
    """The fitters' inner border samples concatenated (of those that have them):
    homogeneous marker-plane points (N, 3), each point's marker (by position in
    ``fitters``) (N,), the points per profile, each edge's range of profiles (4 M, 2) (empty
    for a fitter without samples), and which fitters have samples (a list)."""
    has = [f._inner is not None and f._inner_hom is not None for f in fitters]
    npf = len(fitters[0]._line_offs_inner)
    homs = [f._inner_hom for f, h in zip(fitters, has, strict=True) if h]
    hom = np.concatenate(homs) if homs else np.zeros((0, 3))  # type: ignore[arg-type]
    rows = [np.full(f._inner_shape[0], k) for k, f in enumerate(fitters) if has[k]]
    point_marker = np.repeat(np.concatenate(rows), npf) if rows else np.zeros(0)
    bounds = np.zeros((4 * len(fitters), 2), dtype=np.int64)
    start = 0
    for k, f in enumerate(fitters):
        if has[k]:
            for e, cnt in enumerate(f._inner_counts):
                bounds[4 * k + e] = (start, start + cnt)
                start += cnt
    return np.ascontiguousarray(hom), point_marker.astype(np.int64), npf, bounds, has


def _inner_layout(fitters: Sequence[EdgeFitter]) -> tuple[Any, ...]:
    """:func:`_make_layout`, cached per set of fitters (their ids and which have samples; the
    fitters are kept with it so the ids stay theirs)."""
    key = tuple(id(f) if f._inner is not None else -id(f) for f in fitters)
    got = _INNER_CACHE.get(key)
    if got is None:
        if len(_INNER_CACHE) > 256:
            _INNER_CACHE.clear()
        got = _INNER_CACHE[key] = (list(fitters), _make_layout(fitters))
    return got[1]


#: No inner border samples (one marker without a bit pattern).
_NO_PROF = np.zeros((0, 1), dtype=np.uint8)
_NO_SPAN = np.zeros(0)
_NO_BOUNDS = np.zeros((4, 2), dtype=np.int64)


def _border_shifts(
    fitters: Sequence[EdgeFitter],
    image: NDArray[np.uint8],
    cf: NDArray[np.float32],
    st: NDArray[np.int64],
    geo: Array,
    mk: Array,
    corners: Array,
    img_px: Array,
) -> None:
    """How far each marker's edge lines sit inside its true edges [px], from the black
    border's width, and the corners of the lines moved out by it. The border's inner edge
    (towards a white bit) is found like the outer one and compared with where the fitted
    corners' homography puts it (one module in). Blur whose response is not linear (white
    saturated by the exposure, a gamma) moves every black-white edge into the black by the
    same ``delta``: the outer edges inward, the inner edges outward, so the border looks
    ``2 delta`` thinner while the module pitch stays right. Per marker (fitters sharing the
    bit count and lens; those whose status ``st`` (M,) is 0, fitted corners ``cf`` (M, 4, 2)
    float32 [ideal px]): the median over its edges of each edge's median ``delta`` and their
    max - min [px] (into ``mk``, see :mod:`workbench.vision._fit_jit`); NaN without two edges
    that have two samples (a marker with no white bit along two edges). Then every line moved
    out by its marker's delta and intersected again: ``corners`` (M, 4, 2) [ideal px] and
    ``img_px`` (image px; left to the caller for a lens :meth:`Lens.distort` does with
    OpenCV). One ``remap`` for all, between two compiled kernels
    (:func:`workbench.vision._fit_jit.inner_grid` and ``border_fit``)."""
    from . import _fit_jit as J

    M = len(fitters)
    f0 = fitters[0]
    lens = f0.lens
    mode, lp = lens._jit_mode, lens._jit_lp
    if M == 1:  # (a fitter's samples can be taken away: _inner set to None)
        layout = f0._layout1 if f0._inner is not None else None
    else:
        layout = _inner_layout(fitters)
    use = np.zeros(M, dtype=np.bool_)
    prof, span, bounds, bad = _NO_PROF, _NO_SPAN, _NO_BOUNDS, use  # no samples: M is 1
    if layout is not None:
        hom, point_marker, npf, bounds, has = layout
        st_l = st.tolist()
        idx = [k for k in range(M) if has[k] and not st_l[k]]
        if idx:
            use[idx] = True
            # OpenCV's own homographies (a solve of our own differs by 1e-8 px, which can move
            # a bilinear sample across remap's 1/32 px grid), each applied to its marker's points
            H = square_homographies(f0._inner_square, cf, use)
            R = len(hom) // npf
            grid = np.empty(J.grid_shape(len(hom)), np.float64 if mode == 2 else np.float32)
            span = np.empty(R)
            bad = np.empty(M, dtype=np.bool_)
            J.inner_grid(hom, point_marker, npf, use, H, mode, lp, grid, span, bad)
            if mode == 2:
                grid = lens.distort(grid).astype(np.float32)
            prof = remap_points(image, grid, len(hom))
    J.border_fit(
        prof,
        f0._gray_weights,
        span,
        bounds,
        use,
        bad,
        f0._line_offs_inner,
        f0.bits + 2,
        mode,
        lp,
        st,
        geo,
        mk,
        corners,
        img_px,
    )


# --------------------------------------------------------------------------- trust checks


@dataclass(frozen=True)
class TrustThresholds:
    """Limits of :func:`check_marker` (see the module docstring). Units px, grey levels.

    Chosen from the false-rejection / false-acceptance rates that ``workbench sweep
    scenes/vision_sweep.toml`` measures over every degradation of the real-camera model.
    """

    max_edge_residual_px: float = 0.25
    edge_noise_k: float = 3.0
    edge_blur_k: float = 0.5
    min_edge_contrast: float = 0.5
    max_reprojection_px: float = 1.0
    max_reprojection_rel: float = 0.015
    min_reprojection_px: float = 0.3
    border_px: float = 2.0
    max_depth_error_m: float = 0.01
    corner_sigma_floor_px: float = 0.06
    max_border_spread_px: float = 0.4
    border_blur_k: float = 0.25

    def edge_limit_px(self, fit: EdgeFit, noise_levels: float) -> float:
        """The allowed worst-edge RMS residual [px] for this fit on an image with this noise."""
        m = max(fit.module_px, 1e-6)
        sigma_loc = 0.33 * m * max(noise_levels, 0.0) / max(fit.contrast_levels, 1e-6)
        blur = self.edge_blur_k * max(0.0, fit.width_px - 0.5) * fit.width_px / m
        return math.hypot(self.max_edge_residual_px, self.edge_noise_k * sigma_loc) + blur

    def border_spread_limit_px(self, fit: EdgeFit, noise_levels: float) -> float:
        """The allowed difference [px] between two edges' border shifts
        (:attr:`EdgeFit.border_spread_px`) for this fit on an image with this noise: the
        floor, the edge points' localisation noise, and more for blurred edges."""
        m = max(fit.module_px, 1e-6)
        sigma_loc = 0.33 * m * max(noise_levels, 0.0) / max(fit.contrast_levels, 1e-6)
        blur = self.border_blur_k * max(0.0, fit.width_px - 0.5)
        return math.hypot(self.max_border_spread_px, self.edge_noise_k * sigma_loc) + blur

    def reprojection_limit_px(self, side_px: float, corner_sigma_px: float) -> float:
        """The allowed RMS reprojection error [px] of a marker ``side_px`` a side whose corners
        have standard deviation ``corner_sigma_px``."""
        lim = min(
            self.max_reprojection_px,
            max(self.min_reprojection_px, self.max_reprojection_rel * side_px),
        )
        return max(lim, 3.0 * corner_sigma_px)


def corner_sigma_px(fit: EdgeFit) -> float:
    """Standard deviation [px] of an edge-line corner: two lines through 12 points each, every
    point off by the mean edge residual (line offset sigma r / sqrt(12), two lines)."""
    return fit.mean_residual_px * math.sqrt(2.0 / 12.0)


def depth_sigma_m(distance_m: float, side_px: float, corner_sigma: float) -> float:
    """Standard deviation [m] of a square marker's distance from its image side: ``Z = f L / s``
    so ``sigma_Z = Z sigma_s / s``, with the mean side's ``sigma_s`` about one corner's
    standard deviation ``corner_sigma`` [px]."""
    return distance_m * corner_sigma / max(side_px, 1e-9)


def check_marker(
    fit: EdgeFit,
    image_shape: tuple[int, ...],
    *,
    noise_levels: float,
    thresholds: TrustThresholds | None = None,
) -> tuple[str, float]:
    """Trust checks of one marker's edge fit: ``(reason, edge_limit_px)``, reason "ok",
    "edges" (an edge not straight within the image's noise and blur, or a border profile
    without the marker's black-to-white step) or "border" (a corner at the image border)."""
    th = thresholds or TrustThresholds()
    limit = th.edge_limit_px(fit, noise_levels)
    if fit.residual_px > limit or not fit.contrast >= th.min_edge_contrast:
        return "edges", limit
    if fit.border_spread_px > th.border_spread_limit_px(fit, noise_levels):
        return "edges", limit
    H, W = image_shape[:2]
    b = th.border_px
    lx, ly, hx, hy = _bounds(fit.corners_px)
    if lx < b or ly < b or hx > W - 1 - b or hy > H - 1 - b:
        return "border", limit
    return "ok", limit


# --------------------------------------------------------------------------- pose


_F64 = np.dtype(np.float64)


def ippe_candidates(
    obj_points: Array, corners_ideal: Array, K: Array, dist: Array | None = None
) -> tuple[Array, Array]:
    """Both IPPE solutions for a square marker: ``Ts_camera_marker`` (n, 4, 4) and their RMS
    reprojection errors (n,) [px], lowest error first (n is 1 or 2; 0 when PnP fails).

    ``obj_points`` (4, 3) the marker corners in the marker frame
    (:func:`workbench.markers.marker_corners_marker`); ``corners_ideal`` (4, 2) their pixels,
    undistorted unless ``dist`` is given.

    Without ``dist`` (what the estimators pass), for the square's four corners (float64) and
    a pinhole ``K`` without skew, the compiled :func:`workbench.vision._ippe_jit.ippe_square`
    computes them: OpenCV's ``SOLVEPNP_IPPE_SQUARE`` step by step (the same poses and errors
    to the last bits, and none where OpenCV finds none) without the OpenCV calls' fixed cost;
    otherwise ``cv2.solvePnPGeneric`` and ``cv2.Rodrigues``.
    """
    if (
        dist is None
        and type(obj_points) is np.ndarray
        and obj_points.dtype is _F64
        and type(K) is np.ndarray
        and K.dtype is _F64
    ):
        c64 = np.ascontiguousarray(corners_ideal, dtype=np.float64)
        if c64.shape == (4, 2) and obj_points.shape == (4, 3) and K.shape == (3, 3):
            m, Ts_j, e_j = _kernel("_ippe_jit", "ippe_square")(
                np.ascontiguousarray(obj_points), c64, np.ascontiguousarray(K)
            )
            if m == 2:
                return Ts_j, e_j
            if m == 0:
                return np.zeros((0, 4, 4)), np.zeros(0)
            # m < 0: K has skew (or no last row 0 0 1): OpenCV's own path below
    import cv2

    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        obj_points,
        np.ascontiguousarray(corners_ideal, dtype=np.float64),
        K,
        dist,
        flags=cv2.SOLVEPNP_IPPE_SQUARE,
    )
    if n < 1:
        return np.zeros((0, 4, 4)), np.zeros(0)
    e = np.asarray(errs, dtype=float).reshape(-1)[:n]
    if n > 2:
        order = np.argsort(e, kind="stable").tolist()
    elif n == 2:  # IPPE's two: the same order, without argsort's cost
        e0, e1 = e.tolist()
        order = [1, 0] if e1 < e0 else [0, 1]
    else:
        order = [0]
    Ts = np.zeros((n, 4, 4))
    rodrigues = cv2.Rodrigues
    for j, k in enumerate(order):
        Ts[j, :3, :3] = rodrigues(rvecs[k])[0]
        Ts[j, :3, 3:] = tvecs[k]
        Ts[j, 3, 3] = 1.0
    if n > 2:
        return Ts, e[order]
    return Ts, (e[::-1].copy() if order == [1, 0] else e.copy())


def choose_candidate(
    Rs_camera_marker: Array,
    errors_px: Array,
    *,
    R_reference: Array | None,
    corner_sigma_px: float = 0.0,
    ambiguity_ratio: float = 3.0,
    sep_deg: float = 6.0,
    margin_deg: float = 2.0,
    reference_deg: float = 45.0,
    R_recent: Array | None = None,
    reference_sigma_deg: float | None = None,
    min_log_odds: float = 2.0,
) -> tuple[int | None, bool, float]:
    """Which IPPE solution to take: ``(index or None when ambiguous, near_equal, ratio)``.

    ``Rs_camera_marker`` (n, 3, 3) lowest error first, ``errors_px`` (n,); ``R_reference`` the
    marker orientation in the camera frame a reference pose predicts (None: none). The errors
    are near-equal when ``e2 < ambiguity_ratio * max(e1, corner_sigma_px)``; then two solutions
    less than ``sep_deg`` apart are no flip (the one nearer ``R_recent``, e.g. the last pose
    given, else the reference, is taken; the best without either);
    otherwise the reference decides when one solution is within ``reference_deg`` of it and
    nearer by more than ``margin_deg`` and a quarter of the two's separation; else None
    (ambiguous).

    With ``reference_sigma_deg`` (the reference's own standard deviation [deg], e.g. grown
    by extrapolation) the reference and the errors are weighed together instead: the log
    odds of solution 0 over 1 are ``2 (e2^2 - e1^2) / sigma_c^2`` (four corners, Gaussian
    corner noise ``corner_sigma_px``) plus ``(d1^2 - d0^2) / (2 sigma_ref^2)`` (``d`` the
    angles to the reference); a solution is taken when its log odds exceed
    ``min_log_odds`` (and it is within ``reference_deg`` of the reference), else None. A
    stale or noisy reference then cannot overrule corners that prefer the other solution.
    """
    n = len(errors_px)
    if n < 2:
        return 0, False, math.inf
    e1, e2 = float(errors_px[0]), float(errors_px[1])
    ratio = e2 / max(e1, 1e-9)
    if e2 >= ambiguity_ratio * max(e1, corner_sigma_px, 1e-9):
        return 0, False, ratio
    d = None
    if R_reference is not None:
        d = [_angle_between(R_reference, Rs_camera_marker[k]) for k in range(2)]
    sep = math.degrees(_angle_between(Rs_camera_marker[0], Rs_camera_marker[1]))
    if sep < sep_deg:
        R_close = R_recent if R_recent is not None else R_reference
        if R_close is None:
            return 0, True, ratio
        dc = [_angle_between(R_close, Rs_camera_marker[k]) for k in range(2)]
        return (0 if dc[0] <= dc[1] else 1), True, ratio
    if d is not None and reference_sigma_deg is not None:
        sc = max(corner_sigma_px, 1e-9)
        sr = math.radians(max(reference_sigma_deg, 1e-6))
        lo = 2.0 * (e2 * e2 - e1 * e1) / (sc * sc) + (d[1] ** 2 - d[0] ** 2) / (2.0 * sr * sr)
        k = 0 if lo >= 0.0 else 1
        if abs(lo) > min_log_odds and math.degrees(d[k]) <= reference_deg:
            return k, True, ratio
        return None, True, ratio
    if d is not None:
        k = 0 if d[0] <= d[1] else 1
        near, far = math.degrees(d[k]), math.degrees(d[1 - k])
        if near <= reference_deg and far - near > max(margin_deg, 0.25 * sep):
            return k, True, ratio
    return None, True, ratio


def _midpoint_T(Ta: Array, Tb: Array) -> Array:
    """The pose halfway between ``Ta`` and ``Tb`` (4, 4): rotation halfway along the geodesic,
    mean translation."""
    import cv2

    Ra = Ta[:3, :3]
    rv = cv2.Rodrigues(np.ascontiguousarray(Ra.T @ Tb[:3, :3]))[0]
    T = np.eye(4)
    T[:3, :3] = Ra @ cv2.Rodrigues(0.5 * rv)[0]
    T[:3, 3] = 0.5 * (Ta[:3, 3] + Tb[:3, 3])
    return T


def bare_opencv_pose(
    detector: Any, image: NDArray[np.uint8], marker: MarkerSpec, camera: CameraSpec
) -> tuple[Array | None, Array | None]:
    """The bare OpenCV baseline: ``detectMarkers`` with ``detector`` (as given, e.g. default
    parameters) and ``cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)`` with the camera's distortion:
    ``(corners (4, 2), T_camera_marker (4, 4))``, Nones when the marker is not found (or found
    more than once)."""
    import cv2

    ids, corners = detect_markers(detector, image)
    where = np.flatnonzero(ids == marker.id)
    if len(where) != 1:
        return None, None
    c = corners[int(where[0])]
    ok, rvec, tvec = cv2.solvePnP(
        marker_corners_marker(marker.size), c, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if not ok:
        return c, None
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.asarray(tvec).ravel()
    return c, T


# --------------------------------------------------------------------------- estimator


class ArucoEstimator:
    """Per-frame ArUco pose of the object, with ambiguity handling and trust checks.

    ``camera``: intrinsics, distortion and ``T_palm_camera`` (OpenCV axes); ``marker``:
    dictionary, id, size [m] and ``T_object_marker``. ``prior``: a T_palm_object (4, 4) that
    decides between near-equally good solutions before any pose was trusted (e.g. the known
    initial pose). Thresholds are described in the module docstring (and
    :class:`TrustThresholds`); units px, deg, m, s.
    """

    def __init__(
        self,
        camera: CameraSpec,
        marker: MarkerSpec,
        *,
        prior: Array | None = None,
        refine: Literal["edges", "subpix", "none"] = "edges",
        max_edge_residual_px: float = 0.25,
        edge_noise_k: float = 3.0,
        edge_blur_k: float = 0.5,
        max_reprojection_px: float = 1.0,
        max_reprojection_rel: float = 0.015,
        min_reprojection_px: float = 0.3,
        ambiguity_ratio: float = 3.0,
        ambiguity_sep_deg: float = 6.0,
        ambiguity_margin_deg: float = 2.0,
        ambiguity_reference_deg: float = 45.0,
        ambiguity_sigma_floor_px: float = 0.03,
        min_edge_contrast: float = 0.5,
        min_contrast_levels: float = 20.0,
        border_px: float = 2.0,
        max_depth_error_m: float = 0.01,
        corner_sigma_floor_px: float = 0.06,
        max_border_spread_px: float = 0.4,
        border_blur_k: float = 0.25,
        max_jump_deg: float = 8.0,
        max_jump_m: float = 0.02,
        max_speed_deg_s: float = 180.0,
        max_speed_m_s: float = 0.5,
        jump_window_s: float = 0.5,
        reference_window_s: float = 1.0,
        reference_sigma_deg: float = 3.0,
        ambiguity_min_log_odds: float = 2.0,
        ambiguity_midpoint_deg: float = 12.0,
        roi: bool = True,
        roi_margin: float = 1.0,
        flip_check: bool = True,
    ) -> None:
        import cv2

        if not isinstance(marker, MarkerSpec):
            raise VisionError(f"marker must be a MarkerSpec, got {type(marker).__name__}")
        self.camera = camera
        self.marker = marker
        self.refine = refine
        self.detector = make_detector(marker.dictionary, refine=refine)
        self._bits = int(aruco_dictionary(marker.dictionary).markerSize)
        self._obj = marker_corners_marker(marker.size)
        self._K = np.ascontiguousarray(camera.K, dtype=np.float64)
        self._dist = np.ascontiguousarray(camera.dist, dtype=np.float64)
        self.lens = Lens(self._K, self._dist)
        dic = aruco_dictionary(marker.dictionary)
        pattern = dic.getBitsFromByteList(dic.bytesList[marker.id : marker.id + 1], self._bits)
        self.fitter = EdgeFitter(
            self._bits, self.lens, min_contrast_levels=min_contrast_levels, pattern=pattern
        )
        self.thresholds = TrustThresholds(
            max_edge_residual_px=float(max_edge_residual_px),
            edge_noise_k=float(edge_noise_k),
            edge_blur_k=float(edge_blur_k),
            min_edge_contrast=float(min_edge_contrast),
            max_reprojection_px=float(max_reprojection_px),
            max_reprojection_rel=float(max_reprojection_rel),
            min_reprojection_px=float(min_reprojection_px),
            border_px=float(border_px),
            max_depth_error_m=float(max_depth_error_m),
            corner_sigma_floor_px=float(corner_sigma_floor_px),
            max_border_spread_px=float(max_border_spread_px),
            border_blur_k=float(border_blur_k),
        )
        self._T_palm_camera = camera.T_palm_camera
        self._T_marker_object = inv_T(marker.T_object_marker)
        self._R_camera_palm = camera.T_palm_camera[:3, :3].T.copy()
        self._R_object_marker = marker.T_object_marker[:3, :3].copy()
        self.ambiguity_ratio = float(ambiguity_ratio)
        self.ambiguity_sep_deg = float(ambiguity_sep_deg)
        self.ambiguity_margin_deg = float(ambiguity_margin_deg)
        self.ambiguity_reference_deg = float(ambiguity_reference_deg)
        self.ambiguity_sigma_floor_px = float(ambiguity_sigma_floor_px)
        self.min_edge_contrast = float(min_edge_contrast)
        self.min_contrast_levels = float(min_contrast_levels)
        self.max_jump_rad = math.radians(max_jump_deg)
        self.max_jump_m = float(max_jump_m)
        self.max_speed_rad_s = math.radians(max_speed_deg_s)
        self.max_speed_m_s = float(max_speed_m_s)
        self.jump_window_s = float(jump_window_s)
        self._prior = None if prior is None else check_transform(prior, name="prior")
        self._last_T: Array | None = None
        self._last_t = -math.inf
        # the last two poses given, and the last two that may decide an ambiguity: (t, T)
        self._hist: list[tuple[float, Array]] = []
        self._ref_hist: list[tuple[float, Array]] = []
        self.reference_window_s = float(reference_window_s)
        self.reference_sigma_deg = float(reference_sigma_deg)
        self.ambiguity_min_log_odds = float(ambiguity_min_log_odds)
        self.ambiguity_midpoint_deg = float(ambiguity_midpoint_deg)
        self._last_corners: Array | None = None
        self._state = "lost"
        self._cv2 = cv2
        self.roi = bool(roi)
        self.roi_margin = float(roi_margin)
        self.flip_check = bool(flip_check)
        # Border samples for refine != "edges", in marker-plane module units (square from
        # (0, 0) to (n, n), y down as in the image, ArUco corner order): 7 per edge, inside
        # (first half) then outside, and one pair on each corner's diagonal.
        n = self._bits + 2
        self._square = np.array([[0, 0], [n, 0], [n, n], [0, n]], dtype=np.float32)
        f = np.linspace(0.1, 0.9, 7) * n
        z, o = np.zeros_like(f), np.full_like(f, float(n))
        edges = [  # (points on the edge, outward direction)
            (np.stack([f, z], 1), (0.0, -1.0)),
            (np.stack([o, f], 1), (1.0, 0.0)),
            (np.stack([f[::-1], o], 1), (0.0, 1.0)),
            (np.stack([z, f[::-1]], 1), (-1.0, 0.0)),
        ]
        corner_pts = self._square.astype(float)
        diag = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * 0.5
        inside = np.concatenate([pts - 0.5 * np.array(d) for pts, d in edges] + [corner_pts - diag])
        outside = np.concatenate(
            [pts + 0.5 * np.array(d) for pts, d in edges] + [corner_pts + diag]
        )
        both = np.concatenate([inside, outside])
        self._edge_samples = np.column_stack([both, np.ones(len(both))])
        self._gray_weights = np.array([0.299, 0.587, 0.114])

    @property
    def max_edge_residual_px(self) -> float:
        return self.thresholds.max_edge_residual_px

    @property
    def state(self) -> str:
        """ "ok" after a trusted pose, "lost" before any or after a rejected/missing frame,
        "ambiguous" after an ambiguous one."""
        return self._state

    def reset(self, prior: Array | None = None) -> None:
        """Forget the last trusted pose (and set a new prior when given)."""
        self._last_T = None
        self._last_corners = None
        self._last_t = -math.inf
        self._hist = []
        self._ref_hist = []
        self._state = "lost"
        if prior is not None:
            self._prior = check_transform(prior, name="prior")

    def set_reference(self, T_palm_object: Array, t: float) -> None:
        """Take ``T_palm_object`` (e.g. fusion's choice between ambiguous candidates) as the
        last trusted pose at ``t`` [s], for later ambiguity decisions and jump checks."""
        self._take_reference(check_transform(T_palm_object, name="T_palm_object"), t)

    def _take_reference(self, T_palm_object: Array, t: float) -> None:
        """:meth:`set_reference` of a pose already known to be a rigid (4, 4) float transform
        (e.g. the marker set's own last pose): no check."""
        self._last_T = T_palm_object
        if math.isfinite(t):
            self._last_t = t
        self._hist = [*self._hist[-1:], (t, self._last_T)]
        self._ref_hist = [*self._ref_hist[-1:], (t, self._last_T)]

    # ------------------------------------------------------------------ main entry
    def estimate(self, image: NDArray[np.uint8], t: float = math.nan) -> VisionEstimate:
        """Estimate from one image (RGB (H, W, 3) or grayscale (H, W) uint8) taken at ``t`` [s].

        The image goes to the detector as it is (OpenCV converts a colour image to gray once,
        inside), no copy is made. While the marker is tracked (``roi``), detection runs on a
        view of the image around the last corners, and on the whole image only when it is not
        found there.
        """
        t0 = time.perf_counter()
        if image.ndim not in (2, 3) or image.dtype != np.uint8:
            raise VisionError(
                f"image must be uint8 (H, W, 3) RGB or (H, W) gray, got {image.dtype} {image.shape}"
            )
        found = None
        if self.roi and self._last_corners is not None:
            found = self._detect(image, self._roi_box(image.shape, self._last_corners, 1.0))
        if found is None:
            found = self._detect(image, None)
        self._last_corners = None
        if isinstance(found, str):
            return self._lost(t, found, t0)
        c = found
        contrast = math.nan
        extra: dict[str, Any] = {}
        corner_sigma = 0.0
        if self.refine != "edges":
            c_ideal = self.lens.undistort(c)
        else:  # the fit undistorts the corners itself
            fit = self.fitter.fit(image, c)
            if fit is None:
                return self._lost(t, "edges", t0, corners_px=c)
            noise = estimate_noise(image, self._roi_box(image.shape, fit.corners_px, 0.25))
            reason, limit = check_marker(
                fit, image.shape, noise_levels=noise, thresholds=self.thresholds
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
                return self._lost(t, reason, t0, corners_px=c, **extra)
            corner_sigma = corner_sigma_px(fit)
        return self._from_corners(image, c, c_ideal, t, t0, contrast, corner_sigma, extra)

    def _roi_box(
        self, shape: tuple[int, ...], c: Array, margin: float
    ) -> tuple[int, int, int, int]:
        """Pixel box (x0, y0, x1, y1) around corners ``c``, grown by ``margin`` x
        ``roi_margin`` sides (+ 8 px)."""
        lx, ly, hx, hy = _bounds(c)
        m = margin * self.roi_margin * max(hx - lx, hy - ly) + 8.0
        x0 = max(int(lx - m), 0)
        y0 = max(int(ly - m), 0)
        x1 = min(int(hx + m) + 1, shape[1])
        y1 = min(int(hy + m) + 1, shape[0])
        return x0, y0, x1, y1

    def _detect(self, image: NDArray[np.uint8], box: tuple[int, int, int, int] | None) -> Any:
        """The marker's corners (4, 2) in full-image pixels, None when ``box`` was given and it
        is not in it, or the reason it is lost ("not_found", "duplicate")."""
        ids, corners = detect_markers(self.detector, image, box)
        mid = self.marker.id
        where = [k for k, i in enumerate(ids.tolist()) if i == mid]
        if len(where) > 1:
            return "duplicate"
        if not where:
            return None if box is not None else "not_found"
        return corners[where[0]]

    def _lost(self, t: float, reason: str, t0: float, **kw: Any) -> VisionEstimate:
        self._state = "lost"
        return VisionEstimate(
            t=t, status="lost", reason=reason, latency_s=time.perf_counter() - t0, **kw
        )

    def _predict(self, hist: list[tuple[float, Array]], t: float, window: float) -> Array | None:
        """The marker orientation (camera frame) at ``t`` predicted from the last one or two
        poses ``hist`` [(t, T_palm_object)] at constant angular velocity (the last pose alone
        when there is one or their times are unknown); None when the last is older than
        ``window`` [s]."""
        if not hist:
            return None
        t1, T1 = hist[-1]
        finite = math.isfinite(t) and math.isfinite(t1)
        if finite and t - t1 > window:
            return None
        R = T1[:3, :3]
        if len(hist) > 1 and finite:
            t0, T0 = hist[-2]
            if math.isfinite(t0) and 0.0 < t1 - t0 <= window:
                rodrigues = self._cv2.Rodrigues
                rv = rodrigues(np.ascontiguousarray(T0[:3, :3].T @ R))[0]
                R = R @ rodrigues(rv * ((t - t1) / (t1 - t0)))[0]
        return self._R_camera_palm @ R @ self._R_object_marker

    def _reference_sigma_deg(self, t: float) -> float | None:
        """The standard deviation [deg] of :meth:`_reference_R` from decided poses (None for
        the prior, which decides by the margin rule): each decided pose is off by
        ``reference_sigma_deg`` (a single marker's orientation, measured on the vision sweep),
        and extrapolating at the angular velocity of two poses ``t1 - t0`` apart over
        ``t - t1`` multiplies their difference's error by ``(t - t1) / (t1 - t0)``."""
        if not self._ref_hist:
            return None
        s0 = self.reference_sigma_deg
        t1 = self._ref_hist[-1][0]
        gap = 0.0
        if len(self._ref_hist) > 1 and math.isfinite(t) and math.isfinite(t1):
            t0 = self._ref_hist[-2][0]
            if math.isfinite(t0) and 0.0 < t1 - t0 <= self.reference_window_s:
                gap = max(t - t1, 0.0) / (t1 - t0)
        return s0 * math.sqrt(1.0 + 2.0 * gap * gap)

    def _recent_R(self, t: float) -> Array | None:
        """The orientation the decided poses predict (:meth:`_reference_R`, without the
        prior), else the last pose given (any) while at most ``jump_window_s`` old."""
        if self._ref_hist:
            R = self._predict(self._ref_hist, t, self.reference_window_s)
            if R is not None:
                return R
        return self._predict(self._hist[-1:], t, self.jump_window_s)

    def _reference_R(self, t: float) -> Array | None:
        """The orientation the last poses that were decided (by their reprojection errors or
        by a reference; not one of two close near-equal solutions taken as they came) predict,
        while at most ``reference_window_s`` old; before any, the prior. (None when the last
        decided pose is older: then the prior and that old pose decide only together.)"""
        if self._ref_hist:
            return self._predict(self._ref_hist, t, self.reference_window_s)
        if self._prior is None:
            return None
        return self._R_camera_palm @ self._prior[:3, :3] @ self._R_object_marker

    def _from_corners(
        self,
        image: NDArray[np.uint8],
        c: Array,
        c_ideal: Array,
        t: float,
        t0: float,
        contrast: float,
        corner_sigma: float,
        extra: dict[str, Any],
    ) -> VisionEstimate:
        H, W = image.shape[:2]
        b = self.thresholds.border_px
        lx, ly, hx, hy = _bounds(c)
        if lx < b or ly < b or hx > W - 1 - b or hy > H - 1 - b:
            return self._lost(t, "border", t0, corners_px=c, **extra)
        Ts, errs = ippe_candidates(self._obj, c_ideal, self._K, None)
        if len(errs) < 1:
            return self._lost(t, "reprojection", t0, corners_px=c, **extra)
        # the corners' standard deviation: the line fit's, but never below what sub-pixel
        # corners achieve on real images (the floor, more with blurred edges)
        th = self.thresholds
        w = float(extra.get("edge_width_px", math.nan))
        sigma_c = th.corner_sigma_floor_px + (0.1 * max(0.0, w - 0.5) if math.isfinite(w) else 0.0)
        sigma_c = max(sigma_c, corner_sigma)
        blur = 0.1 * max(0.0, w - 0.5) if math.isfinite(w) else 0.0
        sigma_amb = max(corner_sigma, self.ambiguity_sigma_floor_px + blur)
        opts: dict[str, Any] = {
            "corner_sigma_px": sigma_amb,
            "ambiguity_ratio": self.ambiguity_ratio,
            "sep_deg": self.ambiguity_sep_deg,
            "margin_deg": self.ambiguity_margin_deg,
            "reference_deg": self.ambiguity_reference_deg,
        }
        el = errs.tolist()
        R_ref = None
        decisive = True
        k: int | None
        if len(el) < 2:
            k, near_equal, ratio = 0, False, math.inf  # (choose_candidate's, without its call)
        elif el[1] >= self.ambiguity_ratio * max(el[0], sigma_amb, 1e-9):
            k, near_equal, ratio = 0, False, el[1] / max(el[0], 1e-9)  # (the same)
        else:
            # the references cost a little: only when the errors do not decide
            decisive = el[1] >= self.ambiguity_ratio * max(el[0], sigma_amb)
            R_ref = None if decisive else self._reference_R(t)
            if decisive:
                R_rec = None
            elif self._ref_hist and R_ref is not None:
                R_rec = R_ref  # (_recent_R's first choice is _reference_R's prediction)
            else:
                R_rec = self._recent_R(t)
            k, near_equal, ratio = choose_candidate(
                Ts[:, :3, :3],
                errs,
                R_reference=R_ref,
                R_recent=R_rec,
                reference_sigma_deg=None if decisive else self._reference_sigma_deg(t),
                min_log_odds=self.ambiguity_min_log_odds,
                **opts,
            )
        if k is None and R_ref is None and not decisive:
            # no recent decided pose: the priors left (the known initial pose, the last
            # decided pose however old) decide only when each decides and all agree
            priors = (
                [self._R_camera_palm @ self._prior[:3, :3] @ self._R_object_marker]
                if (self._prior is not None)
                else []
            )
            if self._ref_hist:
                T_old = self._ref_hist[-1][1]
                priors.append(self._R_camera_palm @ T_old[:3, :3] @ self._R_object_marker)
            picks = {
                choose_candidate(Ts[:, :3, :3], errs, R_reference=R, **opts)[0] for R in priors
            }
            if len(picks) == 1 and None not in picks:
                k = picks.pop()
        flip = False
        if self.flip_check and k is not None and k < 2 and len(errs) > 1 and self._ref_hist:
            flip = self._flip_conflict(Ts[k], Ts[1 - k], t)
            if flip:
                k = None
        midpoint = False
        if k is None and len(errs) > 1:
            sep = math.degrees(_angle_between(Ts[0], Ts[1]))
            if sep < self.ambiguity_midpoint_deg:
                # two near-equal solutions a small flip apart (seen almost head-on): the pose
                # halfway between them is within sep / 2 of both, whichever is the true one
                midpoint = True
                Ts = np.concatenate([Ts[:2], _midpoint_T(Ts[0], Ts[1])[None]])
                errs = np.concatenate([errs[:2], [max(float(errs[0]), float(errs[1]))]])
                k = 2
        T_cm = Ts[0 if k is None else k]
        rms = float(errs[0 if k is None else k])
        tv = T_cm[:3, 3]
        dist = math.sqrt(float(tv @ tv))
        cos_view = abs(float(T_cm[:3, 2] @ tv)) / dist if dist > 0.0 else 1.0
        common: dict[str, Any] = {
            "corners_px": c,
            "T_camera_marker": T_cm,
            "reprojection_error_px": rms,
            "ambiguity_ratio": ratio,
            "ambiguous": bool(near_equal),
            "view_angle_deg": math.degrees(math.acos(min(1.0, cos_view))),
            **extra,
        }
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = c_ideal.tolist()
        sides = 0.0
        for ax, ay, bx, by in (
            (x3, y3, x0, y0),
            (x0, y0, x1, y1),
            (x1, y1, x2, y2),
            (x2, y2, x3, y3),
        ):
            dx, dy = bx - ax, by - ay
            sides += math.sqrt(dx * dx + dy * dy)
        side = 0.25 * sides
        if rms > self.thresholds.reprojection_limit_px(side, corner_sigma):
            return self._lost(t, "reprojection", t0, **common)
        sigma_z = depth_sigma_m(dist, side, sigma_c)
        common["depth_sigma_m"] = sigma_z
        if 3.0 * sigma_z > th.max_depth_error_m:
            return self._lost(t, "uncertain", t0, **common)
        if self.refine != "edges":
            contrast = self._edge_contrast(image, c_ideal)
            common["edge_contrast"] = contrast
            if not contrast >= self.min_edge_contrast:
                return self._lost(t, "edges", t0, **common)
        common["edge_contrast"] = contrast
        if k is None:
            cands = np.array([self._T_palm_camera @ T @ self._T_marker_object for T in Ts[:2]])
            self._state = "ambiguous"
            self._last_corners = c
            common["T_camera_marker"] = None
            return VisionEstimate(
                t=t,
                status="ambiguous",
                reason="flip" if flip else "ambiguous",
                Ts_palm_object_candidates=cands,
                latency_s=time.perf_counter() - t0,
                **common,
            )
        T_po = self._T_palm_camera @ T_cm @ self._T_marker_object
        if self._jumped(T_po, t):
            return self._lost(t, "jump", t0, **common)
        self._last_T = T_po
        self._last_t = t if math.isfinite(t) else self._last_t
        provisional = midpoint or (
            near_equal and math.degrees(_angle_between(Ts[0], Ts[1])) < self.ambiguity_sep_deg
        )
        self._hist = [*self._hist[-1:], (t, T_po)]
        if not provisional:
            self._ref_hist = [*self._ref_hist[-1:], (t, T_po)]
        self._last_corners = c
        self._state = "ok"
        return VisionEstimate(
            t=t,
            status="ok",
            reason="ok",
            T_palm_object=T_po,
            latency_s=time.perf_counter() - t0,
            **common,
        )

    # ------------------------------------------------------------------ checks
    def _flip_conflict(self, T_chosen: Array, T_other: Array, t: float) -> bool:
        """Whether the last decided pose contradicts the IPPE solution chosen (``T_chosen``) and
        agrees with the other (``T_other``), given the time elapsed and the angular rate the
        decided poses show: with ``d`` the two solutions' angles to the last decided pose,
        ``dt`` the time since it (at most ``reference_window_s``) and ``w`` the rate between the
        last two decided poses (``max_speed_deg_s`` when there is only one), the other is within the
        jump limit (``max_jump_deg + max_speed_deg_s dt``) and nearer by more than
        ``ambiguity_margin_deg`` or a quarter of the two's separation, plus ``w dt`` (how far the
        object may have turned since), the separation at least ``ambiguity_sep_deg`` (a flip,
        not noise). Then the corners and the motion disagree and neither is taken. The corners'
        errors are not trusted to overrule the motion because their noise is not known well
        enough: clipped white, e.g., makes it several times the floor they are weighed with."""
        t1, T1 = self._ref_hist[-1]
        dt = t - t1 if (math.isfinite(t) and math.isfinite(t1)) else 0.0
        if dt > self.reference_window_s:
            return False
        dt = max(dt, 0.0)
        R0, R1 = T_chosen, T_other  # (the angles take the rotation blocks)
        sep = _angle_between(R0, R1)
        if math.degrees(sep) < self.ambiguity_sep_deg:
            return False
        R_ref = self._R_camera_palm @ T1[:3, :3] @ self._R_object_marker
        d1 = _angle_between(R_ref, R1)
        if not d1 <= self.max_jump_rad + self.max_speed_rad_s * dt:
            return False  # the other beyond the jump limit (the rate and d0 not needed)
        w = self.max_speed_rad_s
        if len(self._ref_hist) > 1:
            t0, T0 = self._ref_hist[-2]
            if math.isfinite(t0) and math.isfinite(t1) and 0.0 < t1 - t0 <= self.reference_window_s:
                w = _angle_between(T0, T1) / (t1 - t0)
        d0 = _angle_between(R_ref, R0)
        margin = max(math.radians(self.ambiguity_margin_deg), 0.25 * sep) + w * dt
        return bool(d0 - d1 > margin)

    def _jumped(self, T_po: Array, t: float) -> bool:
        if self._last_T is None or not (math.isfinite(t) and math.isfinite(self._last_t)):
            return False
        dt = t - self._last_t
        if dt > self.jump_window_s:
            return False
        dt = max(dt, 0.0)
        ang = _angle_between(self._last_T, T_po)
        if ang > self.max_jump_rad + self.max_speed_rad_s * dt:
            return True
        dv = T_po[:3, 3] - self._last_T[:3, 3]
        dist = math.sqrt(float(dv @ dv))
        return bool(dist > self.max_jump_m + self.max_speed_m_s * dt)

    def _edge_contrast(self, image: NDArray[np.uint8], c_ideal: Array) -> float:
        """Worst edge-sample contrast (white outside minus black inside) over the median one.

        The samples are placed in the marker's own plane, half a module inside and outside each
        edge at 7 points along it and on each corner's diagonal, mapped to ideal pixels by the
        homography of the (undistorted) corners and through the lens to the image, so they stay
        in the black border and the quiet zone under any perspective. A corner pulled onto a
        finger bends that homography and puts the samples near it on the finger. Returns 0 when
        the median contrast is below ``min_contrast_levels`` grey levels.
        """
        H, W = image.shape[:2]
        Hm = self._cv2.getPerspectiveTransform(self._square, c_ideal.astype(np.float32))
        p = self._edge_samples @ Hm.T  # (2 * 32, 3) homogeneous
        w = p[:, 2]
        if not np.all(w > 1e-9):
            return 0.0
        ij = np.rint(self.lens.distort(np.asarray(p[:, :2] / w[:, None], float))).astype(np.intp)
        if ij.min() < 0 or ij[:, 0].max() >= W or ij[:, 1].max() >= H:
            np.clip(ij[:, 0], 0, W - 1, out=ij[:, 0])
            np.clip(ij[:, 1], 0, H - 1, out=ij[:, 1])
        px = image[ij[:, 1], ij[:, 0]]
        vals = px @ self._gray_weights if px.ndim == 2 else px.astype(np.float64)
        m = len(vals) // 2
        contrast = np.sort(vals[m:] - vals[:m])  # outside - inside
        med = float(0.5 * (contrast[(m - 1) // 2] + contrast[m // 2]))
        if med < self.min_contrast_levels:
            return 0.0
        return float(contrast[0] / med)
