"""ArUco marker pose: the vision baseline the paper compares touch with (Garrido-Jurado 2014).

:class:`ArucoEstimator` turns one camera image into ``T_palm_object`` or a "lost" state:

1. detection: ``cv2.aruco.ArucoDetector`` once on the image; only the scene's marker id counts
   (dictionary, id and size come from the :class:`workbench.episode.MarkerSpec`, never from a
   constant). Corner refinement (``refine``): ``"edges"`` (default) fits a straight line to
   each of the black square's four edges, through sub-pixel edge points (the gradient centroid
   of 12 intensity profiles across the edge, bilinear samples over +-0.6 module) and intersects
   neighbouring lines. OpenCV's ``CORNER_REFINE_SUBPIX`` assumes a right-angled corner and is
   off by 0.5-1.5 px on a marker seen obliquely (measured here on rendered and on exactly warped
   images), which at 25 px per side is several degrees; the line fit is within ~0.1 px.
   ``"subpix"`` and ``"none"`` select OpenCV's own;
2. pose: ``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` returns both solutions of the
   planar pose problem with their reprojection errors ``e1 <= e2``. When ``e2 / e1`` exceeds
   ``ambiguity_ratio`` the first is taken; otherwise the marker is seen nearly head-on and the
   two are ambiguous, and the one nearer (geodesic angle) the previous trusted pose is taken, or
   the ``prior`` (the episode's known initial pose, the paper's A5) before there is one;
3. ``T_palm_object = T_palm_camera T_camera_marker inv(T_object_marker)``;
4. trust: a marker partly under a finger can still be "found" with a corner pulled onto the
   finger's outline. Such a pose is rejected ("lost", no pose) when
   - the RMS reprojection error of the chosen solution exceeds ``max_reprojection_rel`` times
     the marker's mean side in pixels (1.5 %: a 40 px marker allows 0.6 px), clamped to
     [``min_reprojection_px``, ``max_reprojection_px``] (four points give 8 equations for 6
     unknowns: a quad that is no calibrated square leaves a residual, and the pose error a
     residual implies grows as it over the side), or
   - an edge is not straight: the RMS distance of its edge points from the fitted line exceeds
     ``max_edge_residual_px`` (a finger on the quiet zone bends the dark-to-light transition), or
   - the corners are inconsistent with the marker's own border: across every edge the image
     must go from the black border to the white quiet zone; a profile (with ``"edges"``: the
     48 fitting profiles' ends, +-0.6 module; else samples half a module either side, mapped
     through the corners' homography, plus one pair on each corner's diagonal) whose contrast
     is below ``min_edge_contrast`` of the median one means something else lies there, or
   - a corner touches the image border, or
   - the pose jumps from the last trusted one by more than ``max_jump_deg`` / ``max_jump_m``
     plus ``max_speed_deg_s`` / ``max_speed_m_s`` times the elapsed time (checked while the last
     trusted pose is at most ``jump_window_s`` old).

The refinement and checks cost one ``cv2.remap`` of ~600 points and one 4-point PnP (about
0.2 ms). While the marker is tracked (``roi``, default), detection runs on a view of the image
around the last corners (one marker side of margin), and on the whole image only when the
marker is not there: ``workbench.vision.bench`` times the whole estimate against the bare
``detectMarkers`` on the same frames.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..episode import CameraSpec, MarkerSpec
from ..errors import VisionError
from ..geometry import check_transform, inv_T
from ..markers import aruco_dictionary, marker_corners_marker

Array = NDArray[np.float64]

__all__ = ["ArucoEstimator", "VisionEstimate", "make_detector"]

Reason = Literal["ok", "not_found", "reprojection", "edges", "border", "jump", "duplicate"]


@dataclass(frozen=True)
class VisionEstimate:
    """One frame's vision result.

    ``status`` "ok" (``T_palm_object`` (4, 4) given) or "lost" (``T_palm_object`` None;
    ``reason`` says why: not_found, reprojection, edges, border, jump, duplicate).
    ``corners_px`` (4, 2) the detected corners when the marker was found (also when rejected);
    ``T_camera_marker`` (4, 4) the chosen PnP solution when there was one;
    ``reprojection_error_px`` RMS [px] of the chosen solution; ``ambiguity_ratio`` e2/e1 of the
    two IPPE solutions (inf when only one); ``ambiguous`` whether the prior decided;
    ``edge_contrast`` the worst edge sample's contrast over the median; ``latency_s`` [s];
    ``view_angle_deg`` the angle between the marker's normal and the line of sight to it [deg]
    (0: seen head-on, where the marker's tilt is least determined: the foreshortening a tilt
    causes changes with ``sin`` of this angle).
    """

    t: float
    status: Literal["ok", "lost"]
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


def _angle_between(Ra: Array, Rb: Array) -> float:
    """Geodesic angle [rad] between two rotation matrices (3, 3)."""
    c = 0.5 * (float(np.sum(Ra * Rb)) - 1.0)  # trace(Ra^T Rb) = sum of elementwise products
    return math.acos(min(1.0, max(-1.0, c)))


class ArucoEstimator:
    """Per-frame ArUco pose of the object, with ambiguity resolution and trust checks.

    ``camera``: intrinsics and ``T_palm_camera`` (OpenCV axes); ``marker``: dictionary, id, size
    [m] and ``T_object_marker``. ``prior``: a T_palm_object (4, 4) used to pick between
    ambiguous solutions before any pose was trusted (e.g. the known initial pose). Thresholds are
    described in the module docstring; units px, deg, m, s.
    """

    def __init__(
        self,
        camera: CameraSpec,
        marker: MarkerSpec,
        *,
        prior: Array | None = None,
        refine: Literal["edges", "subpix", "none"] = "edges",
        max_edge_residual_px: float = 0.25,
        max_reprojection_px: float = 1.0,
        max_reprojection_rel: float = 0.015,
        min_reprojection_px: float = 0.3,
        ambiguity_ratio: float = 3.0,
        min_edge_contrast: float = 0.5,
        min_contrast_levels: float = 20.0,
        border_px: float = 2.0,
        max_jump_deg: float = 8.0,
        max_jump_m: float = 0.02,
        max_speed_deg_s: float = 180.0,
        max_speed_m_s: float = 0.5,
        jump_window_s: float = 0.5,
        roi: bool = True,
        roi_margin: float = 1.0,
    ) -> None:
        import cv2

        if not isinstance(marker, MarkerSpec):
            raise VisionError(f"marker must be a MarkerSpec, got {type(marker).__name__}")
        self.camera = camera
        self.marker = marker
        self.refine = refine
        self.detector = make_detector(marker.dictionary, refine=refine)
        self.max_edge_residual_px = float(max_edge_residual_px)
        self._bits = int(aruco_dictionary(marker.dictionary).markerSize)
        self._obj = marker_corners_marker(marker.size)
        self._K = np.ascontiguousarray(camera.K, dtype=np.float64)
        self._dist = np.ascontiguousarray(camera.dist, dtype=np.float64)
        self._T_palm_camera = camera.T_palm_camera
        self._T_marker_object = inv_T(marker.T_object_marker)
        self._R_camera_palm = camera.T_palm_camera[:3, :3].T.copy()
        self._R_object_marker = marker.T_object_marker[:3, :3].copy()
        self.max_reprojection_px = float(max_reprojection_px)
        self.max_reprojection_rel = float(max_reprojection_rel)
        self.min_reprojection_px = float(min_reprojection_px)
        self.ambiguity_ratio = float(ambiguity_ratio)
        self.min_edge_contrast = float(min_edge_contrast)
        self.min_contrast_levels = float(min_contrast_levels)
        self.border_px = float(border_px)
        self.max_jump_rad = math.radians(max_jump_deg)
        self.max_jump_m = float(max_jump_m)
        self.max_speed_rad_s = math.radians(max_speed_deg_s)
        self.max_speed_m_s = float(max_speed_m_s)
        self.jump_window_s = float(jump_window_s)
        self._prior = None if prior is None else check_transform(prior, name="prior")
        self._last_T: Array | None = None
        self._last_t = -math.inf
        self._last_corners: Array | None = None
        self._state = "lost"
        self._cv2 = cv2
        self.roi = bool(roi)
        self.roi_margin = float(roi_margin)
        # Edge samples in marker-plane module units (square from (0, 0) to (n, n), y down as in
        # the image, ArUco corner order): 7 per edge, inside (first half) then outside.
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
        # and one pair on each corner's diagonal, where a finger touching the corner sits
        corner_pts = self._square.astype(float)
        diag = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * 0.5
        inside = np.concatenate([pts - 0.5 * np.array(d) for pts, d in edges] + [corner_pts - diag])
        outside = np.concatenate(
            [pts + 0.5 * np.array(d) for pts, d in edges] + [corner_pts + diag]
        )
        both = np.concatenate([inside, outside])
        self._edge_samples = np.column_stack([both, np.ones(len(both))])
        self._gray_weights = np.array([0.299, 0.587, 0.114])  # RGB -> luma
        # Edge-line refinement: 12 profiles per edge (15..85 % of its length, away from the
        # corners), each 13 samples across it over +-0.6 module [module units].
        self._line_s = np.linspace(0.15, 0.85, 12)
        self._line_offs = np.linspace(-0.6, 0.6, 13)
        self._line_mid = 0.5 * (self._line_offs[1:] + self._line_offs[:-1])
        self._next = np.array([1, 2, 3, 0])
        self._prev = np.array([3, 0, 1, 2])
        self._next2 = np.array([2, 3, 0, 1])
        self._flip = np.array([1.0, -1.0])

    @property
    def state(self) -> str:
        """ "ok" after a trusted pose, "lost" before any or after a rejected/missing frame."""
        return self._state

    def reset(self, prior: Array | None = None) -> None:
        """Forget the last trusted pose (and set a new prior when given)."""
        self._last_T = None
        self._last_corners = None
        self._last_t = -math.inf
        self._state = "lost"
        if prior is not None:
            self._prior = check_transform(prior, name="prior")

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
            found = self._detect(image, self._roi_box(image.shape, self._last_corners))
        if found is None:
            found = self._detect(image, None)
        self._last_corners = None
        if isinstance(found, str):
            return self._lost(t, found, t0)
        c = found
        contrast = math.nan
        if self.refine == "edges":
            refined = self._refine_edges(image, c)
            if refined is None:
                return self._lost(t, "edges", t0, corners_px=c)
            c, residual, contrast = refined
            if residual > self.max_edge_residual_px or not contrast >= self.min_edge_contrast:
                return self._lost(t, "edges", t0, corners_px=c, edge_contrast=contrast)
        return self._from_corners(image, c, t, t0, contrast)

    def estimate_corners(
        self,
        image: NDArray[np.uint8],
        corners: Array,
        t: float = math.nan,
        *,
        reference: tuple[Array | None, float] | None = None,
    ) -> VisionEstimate:
        """The per-marker step on corners (4, 2) a caller detected (a marker set runs one
        detection for all its markers, :mod:`workbench.vision.markerset`): the same corner
        refinement, IPPE pose and trust checks as :meth:`estimate`. ``reference`` = (pose,
        time) replaces the last trusted pose (for the ambiguity choice and the jump check) by
        the caller's, e.g. the set's last pose; (None, -inf) means none (the prior decides)."""
        t0 = time.perf_counter()
        if reference is not None:
            self._last_T, self._last_t = reference
        c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
        contrast = math.nan
        if self.refine == "edges":
            refined = self._refine_edges(image, c)
            if refined is None:
                return self._lost(t, "edges", t0, corners_px=c)
            c, residual, contrast = refined
            if residual > self.max_edge_residual_px or not contrast >= self.min_edge_contrast:
                return self._lost(t, "edges", t0, corners_px=c, edge_contrast=contrast)
        return self._from_corners(image, c, t, t0, contrast)

    def _roi_box(self, shape: tuple[int, ...], c: Array) -> tuple[int, int, int, int]:
        """Pixel box (x0, y0, x1, y1) around corners ``c``, grown by ``roi_margin`` sides."""
        lo = c.min(axis=0)
        hi = c.max(axis=0)
        m = self.roi_margin * float(np.max(hi - lo)) + 8.0
        x0 = max(int(lo[0] - m), 0)
        y0 = max(int(lo[1] - m), 0)
        x1 = min(int(hi[0] + m) + 1, shape[1])
        y1 = min(int(hi[1] + m) + 1, shape[0])
        return x0, y0, x1, y1

    def _detect(self, image: NDArray[np.uint8], box: tuple[int, int, int, int] | None) -> Any:
        """The marker's corners (4, 2) in full-image pixels, None when ``box`` was given and it
        is not in it, or the reason it is lost ("not_found", "duplicate")."""
        if box is None:
            view, dx, dy = image, 0, 0
        else:
            x0, y0, x1, y1 = box
            view, dx, dy = image[y0:y1, x0:x1], x0, y0
        corners, ids, _ = self.detector.detectMarkers(view)
        # OpenCV 5 may give ids that are not None while corners is empty: test both.
        where = np.zeros(0, dtype=np.intp)
        if ids is not None and len(corners) > 0:
            where = np.flatnonzero(ids.ravel() == self.marker.id)
        if len(where) > 1:
            return "duplicate"
        if len(where) == 0:
            return None if box is not None else "not_found"
        c = corners[int(where[0])].reshape(4, 2).astype(np.float64)
        if dx or dy:
            c += (dx, dy)
        return c

    def _lost(self, t: float, reason: str, t0: float, **kw: Any) -> VisionEstimate:
        self._state = "lost"
        return VisionEstimate(
            t=t, status="lost", reason=reason, latency_s=time.perf_counter() - t0, **kw
        )

    def _from_corners(
        self, image: NDArray[np.uint8], c: Array, t: float, t0: float, contrast: float
    ) -> VisionEstimate:
        cv2 = self._cv2
        H, W = image.shape[:2]
        b = self.border_px
        lo = c.min(axis=0)
        hi = c.max(axis=0)
        if lo[0] < b or lo[1] < b or hi[0] > W - 1 - b or hi[1] > H - 1 - b:
            return self._lost(t, "border", t0, corners_px=c)
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
            self._obj, c, self._K, self._dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        if n < 1:
            return self._lost(t, "reprojection", t0, corners_px=c)
        errs = np.asarray(errs, dtype=float).ravel()
        k = 0 if n == 1 or errs[0] <= errs[1] else 1
        ratio = float(errs[1 - k] / max(errs[k], 1e-9)) if n > 1 else math.inf
        ambiguous = n > 1 and ratio < self.ambiguity_ratio
        Rs = [cv2.Rodrigues(rvecs[j])[0] for j in range(n)]
        reference = self._last_T if self._last_T is not None else self._prior
        if ambiguous and reference is not None:
            # the reference marker orientation in the camera frame
            R_ref = self._R_camera_palm @ reference[:3, :3] @ self._R_object_marker
            d = [_angle_between(R_ref, R) for R in Rs]
            k = 0 if d[0] <= d[1] else 1
        T_cm = np.eye(4)
        T_cm[:3, :3] = Rs[k]
        T_cm[:3, 3] = tvecs[k].ravel()
        rms = float(errs[k])
        T_po = self._T_palm_camera @ T_cm @ self._T_marker_object
        tv = T_cm[:3, 3]
        dist = math.sqrt(float(tv @ tv))
        cos_view = abs(float(T_cm[:3, 2] @ tv)) / dist if dist > 0.0 else 1.0
        common: dict[str, Any] = {
            "corners_px": c,
            "T_camera_marker": T_cm,
            "reprojection_error_px": rms,
            "ambiguity_ratio": ratio,
            "ambiguous": bool(ambiguous),
            "view_angle_deg": math.degrees(math.acos(min(1.0, cos_view))),
        }
        side = 0.25 * float(np.sum(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
        limit = min(
            self.max_reprojection_px,
            max(self.min_reprojection_px, self.max_reprojection_rel * side),
        )
        if rms > limit:
            return self._lost(t, "reprojection", t0, **common)
        if self.refine != "edges":
            contrast = self._edge_contrast(image, c)
            if not contrast >= self.min_edge_contrast:
                common["edge_contrast"] = contrast
                return self._lost(t, "edges", t0, **common)
        common["edge_contrast"] = contrast
        if self._jumped(T_po, t):
            return self._lost(t, "jump", t0, **common)
        self._last_T = T_po
        self._last_t = t if math.isfinite(t) else self._last_t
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

    # ------------------------------------------------------------------ refinement
    def _refine_edges(
        self, image: NDArray[np.uint8], c: Array
    ) -> tuple[Array, float, float] | None:
        """Corners (4, 2) from straight lines fitted to the square's edges, the worst edge's
        RMS line residual [px] and the worst profile's contrast over the median one; None when
        an edge shows no dark-to-light transition."""
        d = c[self._next] - c
        L = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
        if L.min() < 4.0:
            return None
        d /= L[:, None]
        nrm = d[:, ::-1] * self._flip  # (dy, -dx): outward (corners run clockwise, y down)
        module = L * (1.0 / (self._bits + 2))
        # the module across each edge (foreshortened differently from the one along it): the
        # two neighbouring edges' extents along this edge's normal
        e_prev = c - c[self._prev]
        e_next = c[self._next2] - c[self._next]
        across = (
            0.5
            * (np.abs((e_prev * nrm).sum(axis=1)) + np.abs((e_next * nrm).sum(axis=1)))
            * (1.0 / (self._bits + 2))
        )
        if across.min() < 0.5:
            return None
        ns, npf = len(self._line_s), len(self._line_offs)
        pts = c[:, None, :] + (self._line_s[None, :, None] * L[:, None, None]) * d[:, None, :]
        off = self._line_offs[None, :] * across[:, None]  # (4, P) px
        grid = pts[:, :, None, :] + off[:, None, :, None] * nrm[:, None, None, :]
        prof = self._cv2.remap(
            image, grid.reshape(4 * ns, npf, 2).astype(np.float32), None, self._cv2.INTER_LINEAR
        )
        prof = prof @ self._gray_weights if prof.ndim == 3 else prof.astype(np.float64)
        # contrast of each profile: quiet zone (outer end) minus black border (inner end)
        contrast = np.sort(prof[:, -1] - prof[:, 0])
        med = 0.5 * (contrast[(len(contrast) - 1) // 2] + contrast[len(contrast) // 2])
        if med < self.min_contrast_levels:
            return None
        g = prof[:, 1:] - prof[:, :-1]  # dark border -> white quiet zone: positive outward
        np.maximum(g, 0.0, out=g)
        wsum = g.sum(axis=1)
        loc = (g @ self._line_mid) / np.maximum(wsum, 1e-9)  # in module units
        loc = loc.reshape(4, ns) * across[:, None]
        p = pts + loc[:, :, None] * nrm[:, None, :]  # (4, ns, 2) edge points
        cen = p.mean(axis=1)
        q = p - cen[:, None, :]
        qx, qy = q[..., 0], q[..., 1]
        sxx = (qx * qx).sum(axis=1)
        syy = (qy * qy).sum(axis=1)
        sxy = (qx * qy).sum(axis=1)
        ang = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # principal direction of each edge
        ux, uy = np.cos(ang), np.sin(ang)
        resid = qy * ux[:, None] - qx * uy[:, None]
        worst = math.sqrt(float((resid * resid).mean(axis=1).max()))
        # corner k is where edge k-1 (ending at it) meets edge k (starting at it)
        pv = self._prev
        cross = ux[pv] * uy - uy[pv] * ux
        if np.abs(cross).min() < 1e-3:
            return None
        w = cen - cen[pv]
        s1 = (w[:, 0] * uy - w[:, 1] * ux) / cross
        out = np.empty((4, 2))
        out[:, 0] = cen[pv, 0] + s1 * ux[pv]
        out[:, 1] = cen[pv, 1] + s1 * uy[pv]
        if np.abs(out - c).max() > 0.5 * float(module.min()) + 2.0:
            return None  # the fit wandered: not the square the detector found
        return out, worst, float(contrast[0] / med)

    # ------------------------------------------------------------------ checks
    def _jumped(self, T_po: Array, t: float) -> bool:
        if self._last_T is None or not (math.isfinite(t) and math.isfinite(self._last_t)):
            return False
        dt = t - self._last_t
        if dt > self.jump_window_s:
            return False
        dt = max(dt, 0.0)
        ang = _angle_between(self._last_T[:3, :3], T_po[:3, :3])
        dist = float(np.linalg.norm(T_po[:3, 3] - self._last_T[:3, 3]))
        return bool(
            ang > self.max_jump_rad + self.max_speed_rad_s * dt
            or dist > self.max_jump_m + self.max_speed_m_s * dt
        )

    def _edge_contrast(self, image: NDArray[np.uint8], c: Array) -> float:
        """Worst edge-sample contrast (white outside minus black inside) over the median one.

        The samples are placed in the marker's own plane, half a module inside and outside each
        edge at 7 points along it and on each corner's diagonal, and mapped to the image by the
        homography of the detected corners, so they stay in the black border and the quiet zone
        under any perspective. A corner pulled onto a finger bends that homography and puts the
        samples near it on the finger. Returns 0 when the median contrast is below
        ``min_contrast_levels`` grey levels.
        """
        H, W = image.shape[:2]
        Hm = self._cv2.getPerspectiveTransform(self._square, c.astype(np.float32))
        p = self._edge_samples @ Hm.T  # (2 * 32, 3) homogeneous
        w = p[:, 2]
        if not np.all(w > 1e-9):
            return 0.0
        ij = np.rint(p[:, :2] / w[:, None]).astype(np.intp)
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
