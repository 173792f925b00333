"""One object pose from every visible marker of a marker set (what a lab would build).

The paper puts one ArUco marker on the object; :class:`MarkerSetEstimator` takes the object's
whole set (``Episode.markers``, scene ``[[markers]]``) and per camera frame:

1. detection: one ``cv2.aruco.ArucoDetector.detectMarkers`` per dictionary in the set (ArUco
   and AprilTag families, ``DICT_APRILTAG_*``, alike); while the set is tracked, only on a view
   around the projection of every label at the last pose (every marker is on the object, so a
   marker that comes into view shows there), on the whole image when nothing is found there;
2. per marker, the single-marker step, built on the functions of
   :mod:`workbench.vision.aruco` (:class:`~workbench.vision.aruco.EdgeFitter`,
   :func:`~workbench.vision.aruco.estimate_noise`, :func:`~workbench.vision.aruco.check_marker`,
   :func:`~workbench.vision.aruco.ippe_candidates`,
   :func:`~workbench.vision.aruco.choose_candidate`) with each marker's thresholds: edge-line
   corners in undistorted pixels, the noise-aware straightness, contrast, border and
   reprojection checks, both IPPE solutions, and the set's last pose (or the prior) as the
   reference that picks between them;
3. one PnP over all corners of all trusted markers: ``cv2.solvePnPRefineLM`` (Levenberg-
   Marquardt on the reprojection error of the 4M undistorted corners against the object-frame
   corners ``T_object_marker @ corner``, pinhole ``K``) from every trusted marker's
   seeds (both IPPE solutions of every trusted marker, and the last pose); the seed that
   converges to the smallest error wins. Two markers on different faces fix the tilt that one
   small square seen head-on leaves ambiguous: the other IPPE branch then converges to a far
   worse minimum (``ambiguity_ratio``: its RMS over the best's, inf when every seed ends in
   the same minimum), and the estimate is not ``ambiguous``. Coplanar markers close together
   seen head-on can still leave two near-equal minima (ratio below the single marker's
   ``ambiguity_ratio``): then the reference pose picks as for one marker
   (:func:`~workbench.vision.aruco.choose_candidate`), and when it cannot the status is
   ``"ambiguous"`` with both poses in ``Ts_palm_object_candidates`` (as the single marker's);
4. outliers: a marker whose corners stay more than ``outlier_px`` (RMS) off the joint fit is
   dropped and the fit redone (of two markers that disagree, the one nearer the reference pose
   is kept);
5. covariance of the pose from the fit (Gauss-Newton): ``s^2 (J^T J)^-1`` with ``J`` the
   Jacobian of the 2 x 4M reprojection residuals with respect to a perturbation of
   ``T_palm_object`` (rotation vector in palm axes about the object origin [rad], then
   translation [m]; 6 x 6) and ``s^2`` the residual variance ``SSR / (2 * 4M - 6)`` (floored at
   ``min_sigma_px^2``);
6. "uncertain" (no pose) when three standard deviations of the position (the covariance's
   worst direction; with one marker, the single estimator's distance sigma) exceed the single
   marker's ``max_depth_error_m``; the jump check (the single marker's limits) on the set's
   pose against its last pose (a
   marker's own pose is not jump-checked: a wrong IPPE branch of one marker is no reason to
   drop its corners, the joint fit sorts it out).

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
    VisionEstimate,
    _angle_between,
    check_marker,
    choose_candidate,
    corner_sigma_px,
    depth_sigma_m,
    estimate_noise,
    ippe_candidates,
    make_detector,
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
    ids dropped as outliers; ``per_marker`` every seen marker's own estimate.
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


def _box(shape: tuple[int, ...], c: Array, margin: float) -> tuple[int, int, int, int]:
    """Pixel box (x0, y0, x1, y1) around corners ``c`` (4, 2), grown by ``margin`` sides + 8 px
    (as the single-marker estimator's noise window)."""
    lo, hi = c.min(axis=0), c.max(axis=0)
    m = margin * float(np.max(hi - lo)) + 8.0
    return (
        max(int(lo[0] - m), 0),
        max(int(lo[1] - m), 0),
        min(int(hi[0] + m) + 1, shape[1]),
        min(int(hi[1] + m) + 1, shape[0]),
    )


def _Rt_to_T(rvec: Any, tvec: Any) -> Array:
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
    return T


class MarkerSetEstimator:
    """Per-frame object pose from every visible marker of a set (see the module docstring).

    ``camera``: intrinsics and ``T_palm_camera``; ``markers``: the set (ids distinct per
    dictionary); ``prior``: a T_palm_object (4, 4) for the first frames (the known initial
    pose). ``outlier_px``: a marker whose corners are off the joint fit by more than this RMS
    [px] is dropped; ``min_sigma_px``: floor of the residual sigma in the covariance [px];
    ``roi``: detect around the set's last pose. Other keywords (thresholds, ``refine``) go to
    every marker's :class:`ArucoEstimator` and its jump limits are the set's too.
    """

    def __init__(
        self,
        camera: CameraSpec,
        markers: Sequence[MarkerSpec],
        *,
        prior: Array | None = None,
        outlier_px: float = 1.5,
        min_sigma_px: float = 0.05,
        roi: bool = True,
        roi_margin: float = 0.5,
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
        opts = {k: v for k, v in marker_options.items() if k not in ("roi", "roi_margin")}
        self._per = [ArucoEstimator(camera, m, prior=prior, roi=False, **opts) for m in ms]
        refine = opts.get("refine", "edges")
        self._detectors: dict[str, Any] = {}
        self._index: dict[str, dict[int, int]] = {}
        for k, m in enumerate(ms):
            if m.dictionary not in self._detectors:
                self._detectors[m.dictionary] = make_detector(m.dictionary, refine=refine)
                self._index[m.dictionary] = {}
            self._index[m.dictionary][int(m.id)] = k
        self._X = set_corners_object(ms)  # (M, 4, 3)
        # the whole labels (quiet zone included) in the object frame, for the detection view
        self._labels = self._X * 1.6 - 0.6 * self._X.mean(axis=1, keepdims=True)
        self._normals = np.array([m.T_object_marker[:3, 2] for m in ms])
        self._K = np.ascontiguousarray(camera.K, dtype=np.float64)
        self._dist = np.ascontiguousarray(camera.dist, dtype=np.float64)
        self._T_palm_camera = camera.T_palm_camera
        self._T_camera_palm = inv_T(camera.T_palm_camera)
        ref = self._per[0]
        self.max_jump_rad = ref.max_jump_rad
        self.max_jump_m = ref.max_jump_m
        self.max_speed_rad_s = ref.max_speed_rad_s
        self.max_speed_m_s = ref.max_speed_m_s
        self.jump_window_s = ref.jump_window_s
        self._prior = None if prior is None else check_transform(prior, name="prior")
        self._last_T: Array | None = None
        self._last_t = -math.inf
        self._state = "lost"

    @property
    def state(self) -> str:
        """ "ok" after a trusted pose, "lost" before any or after a lost frame."""
        return self._state

    def reset(self, prior: Array | None = None) -> None:
        """Forget the last pose (and set a new prior when given)."""
        self._last_T = None
        self._last_t = -math.inf
        self._state = "lost"
        if prior is not None:
            self._prior = check_transform(prior, name="prior")
        for e in self._per:
            e.reset(prior)

    # ------------------------------------------------------------------ detection
    def _view_box(self, shape: tuple[int, ...]) -> tuple[int, int, int, int] | None:
        """Pixel box around the labels that face the camera at the last pose, grown by
        ``roi_margin`` label sides (None: use the whole image)."""
        if self._last_T is None:
            return None
        T_co = self._T_camera_palm @ self._last_T
        labels = self._labels @ T_co[:3, :3].T + T_co[:3, 3]  # (M, 4, 3) camera frame
        centre = labels.mean(axis=1)
        normal = self._normals @ T_co[:3, :3].T
        # labels turned towards the camera (more than 15 deg from edge-on): the others are
        # not detectable, and their outline would only widen the window
        cos = -np.einsum("ij,ij->i", normal, centre) / np.linalg.norm(centre, axis=1)
        facing = cos > 0.26
        if not facing.any():
            return None
        ps = labels[facing].reshape(-1, 3)
        if np.any(ps[:, 2] <= 1e-3):
            return None
        uv = ps[:, :2] / ps[:, 2:3] * (self._K[0, 0], self._K[1, 1]) + self._K[:2, 2]
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        side = float(np.max(np.ptp(uv.reshape(-1, 4, 2), axis=1)))
        m = self.roi_margin * side + 8.0
        x0, y0 = max(int(lo[0] - m), 0), max(int(lo[1] - m), 0)
        x1, y1 = min(int(hi[0] + m) + 1, shape[1]), min(int(hi[1] + m) + 1, shape[0])
        if x1 - x0 < 16 or y1 - y0 < 16:
            return None
        return x0, y0, x1, y1

    def _detect(
        self, image: NDArray[np.uint8], box: tuple[int, int, int, int] | None
    ) -> tuple[dict[int, Array], set[int]]:
        """Detected corners per set index (full-image px) and the indices seen twice."""
        if box is None:
            view, dx, dy = image, 0, 0
        else:
            x0, y0, x1, y1 = box
            view, dx, dy = image[y0:y1, x0:x1], x0, y0
        found: dict[int, Array] = {}
        dup: set[int] = set()
        for name, det in self._detectors.items():
            corners, ids, _ = det.detectMarkers(view)
            if ids is None or len(corners) == 0:  # OpenCV 5: ids may be set, corners empty
                continue
            index = self._index[name]
            for c, i in zip(corners, ids.ravel(), strict=False):
                k = index.get(int(i))
                if k is None:
                    continue
                if k in found:
                    dup.add(k)
                cc = c.reshape(4, 2).astype(np.float64)
                if dx or dy:
                    cc += (dx, dy)
                found[k] = cc
        for k in dup:
            found.pop(k, None)
        return found, dup

    # ------------------------------------------------------------------ main entry
    def _marker_step(
        self,
        image: NDArray[np.uint8],
        k: int,
        c: Array,
        t: float,
        R_reference: Array | None,
        noise: float,
    ) -> tuple[VisionEstimate, Array | None, Array]:
        """Marker ``k``'s own step on its detected corners (4, 2), with the functions of
        :mod:`workbench.vision.aruco` (edge-line fit, noise-aware trust checks, IPPE
        candidates, the reference's choice): its estimate, its undistorted corners (None when
        rejected) and both IPPE solutions as T_palm_object (n, 4, 4). ``noise``: the image
        noise [grey levels], measured once per frame (around the largest marker in view)."""
        t0 = time.perf_counter()
        est = self._per[k]
        th = est.thresholds
        none = np.zeros((0, 4, 4))
        extra: dict[str, Any] = {}
        sigma = 0.0
        contrast = math.nan
        if est.refine == "edges":
            fit = est.fitter.fit(image, c)
            if fit is None:
                return VisionEstimate(t, "lost", "edges", corners_px=c), None, none
            reason, limit = check_marker(fit, image.shape, noise_levels=noise, thresholds=th)
            c, c_ideal, contrast = fit.corners_px, fit.corners_ideal, fit.contrast
            extra = {
                "edge_residual_px": fit.residual_px,
                "edge_limit_px": limit,
                "noise_levels": noise,
                "edge_width_px": fit.width_px,
                "edge_contrast": contrast,
            }
            if reason != "ok":
                return VisionEstimate(t, "lost", reason, corners_px=c, **extra), None, none
            sigma = corner_sigma_px(fit)
        else:
            c_ideal = est.lens.undistort(c)
            H, W = image.shape[:2]
            b = th.border_px
            if c.min() < b or c[:, 0].max() > W - 1 - b or c[:, 1].max() > H - 1 - b:
                return VisionEstimate(t, "lost", "border", corners_px=c), None, none
        # the corners' standard deviation, never below what sub-pixel corners achieve on real
        # images (the single-marker estimator's floor, more with blurred edges)
        w = float(extra.get("edge_width_px", math.nan))
        blur = 0.1 * max(0.0, w - 0.5) if math.isfinite(w) else 0.0
        sigma_amb = max(sigma, est.ambiguity_sigma_floor_px + blur)  # (as the single's)
        sigma = max(sigma, th.corner_sigma_floor_px + blur)
        Ts_cm, errs = ippe_candidates(est._obj, c_ideal, self._K, None)
        if len(errs) < 1:
            return VisionEstimate(t, "lost", "reprojection", corners_px=c, **extra), None, none
        Ts_po = np.array([self._T_palm_camera @ T @ est._T_marker_object for T in Ts_cm])
        R_ref_cm = (
            None if R_reference is None else est._R_camera_palm @ R_reference @ est._R_object_marker
        )
        j, near_equal, ratio = choose_candidate(
            Ts_cm[:, :3, :3],
            errs,
            R_reference=R_ref_cm,
            corner_sigma_px=sigma_amb,
            ambiguity_ratio=est.ambiguity_ratio,
            sep_deg=est.ambiguity_sep_deg,
            margin_deg=est.ambiguity_margin_deg,
            reference_deg=est.ambiguity_reference_deg,
        )
        jj = 0 if j is None else j
        T_cm = Ts_cm[jj]
        tv = T_cm[:3, 3]
        dist = math.sqrt(float(tv @ tv))
        cos_view = abs(float(T_cm[:3, 2] @ tv)) / dist if dist > 0.0 else 1.0
        common: dict[str, Any] = {
            "corners_px": c,
            "T_camera_marker": T_cm,
            "reprojection_error_px": float(errs[jj]),
            "ambiguity_ratio": ratio,
            "ambiguous": bool(near_equal),
            "view_angle_deg": math.degrees(math.acos(min(1.0, cos_view))),
            "latency_s": time.perf_counter() - t0,
            **extra,
        }
        common.setdefault("edge_contrast", contrast)
        common["depth_sigma_m"] = depth_sigma_m(dist, self._side(c_ideal), sigma)
        if errs[jj] > th.reprojection_limit_px(self._side(c_ideal), sigma):
            return VisionEstimate(t, "lost", "reprojection", **common), None, none
        if j is None:
            common["T_camera_marker"] = None
            v = VisionEstimate(
                t, "ambiguous", "ambiguous", Ts_palm_object_candidates=Ts_po[:2], **common
            )
            return v, c_ideal, Ts_po
        return VisionEstimate(t, "ok", "ok", T_palm_object=Ts_po[j], **common), c_ideal, Ts_po

    @staticmethod
    def _side(c: Array) -> float:
        return 0.25 * float(np.sum(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))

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
        box = self._view_box(image.shape) if (self.roi and recent) else None
        found, dup = self._detect(image, box)
        if box is not None and not found:
            found, dup = self._detect(image, None)
        ref = self._last_T if self._last_T is not None else self._prior
        R_ref = None if ref is None else ref[:3, :3]
        per: list[tuple[int, VisionEstimate]] = []
        ideal: dict[int, Array] = {}
        cands: dict[int, Array] = {}
        noise = math.nan
        if found and self._per[0].refine == "edges":
            # on the window the single estimator uses, around the largest marker in view
            big = max(found.values(), key=lambda c: float(np.ptp(c, axis=0).prod()))
            noise = estimate_noise(image, _box(image.shape, big, 0.25))
        for k in sorted(found):
            v, c_ideal, Ts = self._marker_step(image, k, found[k], t, R_ref, noise)
            per.append((k, v))
            if c_ideal is not None:
                ideal[k] = c_ideal
                cands[k] = Ts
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
        alt: Any = None
        T_po = cov = None
        rms = math.nan
        while len(used) > 1:
            # the best-fitting candidates first: the LM runs from them, the others only
            # when they come close (see _joint)
            seeds = [
                T
                for k in sorted(used, key=lambda k: vmap[k].reprojection_error_px)
                for T in cands[k]
            ]
            if self._last_T is not None:
                seeds.insert(0, self._last_T)
            T_po, cov, rms, alt = self._joint(used, seeds, found_c=ideal, second=True)
            r = self._per_marker_rms(used, T_po, ideal)
            worst = int(np.argmax(r))
            if r[worst] <= self.outlier_px:
                break
            if len(used) == 2 and R_ref is not None:
                # two that disagree: keep the one nearer the reference pose
                d = [min(_angle_between(R_ref, T[:3, :3]) for T in cands[k]) for k in used]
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
            # one marker: its own IPPE pose (or its ambiguity), as the single estimator
            v1 = vmap[used[0]]
            out_kw.update(
                ambiguity_ratio=v1.ambiguity_ratio,
                ambiguous=v1.ambiguous,
                reprojection_error_px=v1.reprojection_error_px,
            )
            if v1.status == "ambiguous":
                return self._ambiguous(t, t0, v1.Ts_palm_object_candidates, used, common, out_kw)
            T_po = v1.T_palm_object
            cov = self._covariance(T_po, self._X[used[0]], 4.0 * v1.reprojection_error_px**2)
        else:
            # a second local minimum as good as the best (coplanar markers close together,
            # seen head-on): the reference decides as for one marker, else "ambiguous"
            ratio = math.inf if alt is None else alt[0] / max(rms, 1e-9)
            out_kw.update(ambiguity_ratio=ratio, ambiguous=False, reprojection_error_px=rms)
            if alt is not None:
                est = self._per[used[0]]
                j, near_equal, _ = choose_candidate(
                    np.array([T_po[:3, :3], alt[1][:3, :3]]),
                    np.array([rms, alt[0]]),
                    R_reference=R_ref,
                    ambiguity_ratio=est.ambiguity_ratio,
                    sep_deg=est.ambiguity_sep_deg,
                    margin_deg=est.ambiguity_margin_deg,
                    reference_deg=est.ambiguity_reference_deg,
                )
                out_kw["ambiguous"] = bool(near_equal)
                if j is None:
                    return self._ambiguous(t, t0, np.array([T_po, alt[1]]), used, common, out_kw)
                if j == 1:
                    T_po, out_kw["reprojection_error_px"] = alt[1], alt[0]
                    cov = self._covariance(alt[1], alt[2], alt[3])
        ids_used = tuple(int(self.markers[k].id) for k in used)
        # too uncertain (a marker too small for its distance, as the single estimator's
        # "uncertain"): 3 sigma of the position along the worst direction over the limit
        max_err = self._per[used[0]].thresholds.max_depth_error_m
        if len(used) == 1:
            sigma_pos = vmap[used[0]].depth_sigma_m
        else:
            sigma_pos = math.sqrt(max(float(np.linalg.eigvalsh(cov[3:, 3:]).max()), 0.0))
        if 3.0 * sigma_pos > max_err:
            return self._lost(t, "uncertain", t0, **common, **out_kw)
        if self._jumped(T_po, t):
            return self._lost(t, "jump", t0, **common, **out_kw)
        self._last_T = T_po
        self._last_t = t if math.isfinite(t) else self._last_t
        self._state = "ok"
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

    # ------------------------------------------------------------------ joint fit
    def _joint(
        self,
        used: Sequence[int],
        seeds: Sequence[Array],
        *,
        found_c: dict[int, Array],
        second: bool = False,
    ) -> Any:
        """LM over the corners of markers ``used`` from the seeds T_palm_object; the best
        (T_palm_object, covariance (6, 6), RMS [px]), and with ``second`` also the best other
        local minimum (more than 1 deg away) as (RMS, T_palm_object, covariance), or None.

        LM runs from the first seed, then only from seeds more than 1 deg from every seed
        already run whose raw squared error is within ``25x`` that of the best minimum so far
        (plus 4 px^2 a corner): a seed that far off (e.g. a marker's wrong IPPE branch, which
        the other markers contradict) cannot end in a minimum that rivals the best one, and
        skipping it saves the LM (the cost that matters at 30 fps)."""
        cv2 = self._cv2
        X = np.ascontiguousarray(self._X[list(used)].reshape(-1, 3))
        x = np.ascontiguousarray(np.concatenate([found_c[k] for k in used]).reshape(-1, 2))
        n = len(X)
        minima: list[tuple[float, Array]] = []
        tried: list[Array] = []
        close = math.radians(1.0)
        R_cp, t_cp = self._T_camera_palm[:3, :3], self._T_camera_palm[:3, 3]
        for T_seed in seeds:
            if any(_angle_between(T_seed[:3, :3], R) < close for R in tried):
                continue
            R_co = R_cp @ T_seed[:3, :3]
            t_co = R_cp @ T_seed[:3, 3] + t_cp
            if minima:
                pc = X @ R_co.T + t_co
                if np.any(pc[:, 2] <= 1e-6):
                    continue
                uv = pc[:, :2] / pc[:, 2:3] * (self._K[0, 0], self._K[1, 1]) + self._K[:2, 2]
                raw = float(np.sum((uv - x) ** 2))
                if raw > 25.0 * minima[0][0] + 4.0 * n:
                    continue
            tried.append(T_seed[:3, :3])
            rvec = cv2.Rodrigues(np.ascontiguousarray(R_co))[0]
            tvec = t_co.reshape(3, 1).copy()
            rvec, tvec = cv2.solvePnPRefineLM(X, x, self._K, None, rvec, tvec)
            proj, _ = cv2.projectPoints(X, rvec, tvec, self._K, None)
            ssr = float(np.sum((proj.reshape(-1, 2) - x) ** 2))
            minima.append((ssr, self._T_palm_camera @ _Rt_to_T(rvec, tvec)))
            minima.sort(key=lambda m: m[0])
        ssr, T_po = minima[0]
        best = (T_po, self._covariance(T_po, X, ssr), math.sqrt(ssr / n))
        if not second:
            return best
        alt = None
        for ssr2, T2 in minima[1:]:
            if _angle_between(T2[:3, :3], T_po[:3, :3]) > close:
                alt = (math.sqrt(ssr2 / n), T2, X, ssr2)  # covariance only when chosen
                break
        return (*best, alt)

    def _covariance(self, T_po: Array, X: Array, ssr: float) -> Array:
        """``s^2 (J^T J)^-1`` (6, 6) at ``T_po`` for object points ``X`` (N, 3)."""
        dof = max(2 * len(X) - 6, 1)
        s2 = max(ssr / dof, self.min_sigma_px**2)
        J = self._jacobian(T_po, X)
        try:
            return s2 * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            return np.full((6, 6), np.inf)

    def _jacobian(self, T_po: Array, X: Array) -> Array:
        """d(pixels) / d(rotation vector in palm axes about the object origin, translation
        [m]) of ``T_palm_object``; (2N, 6). Pinhole (distortion ignored in the derivative)."""
        R_cp = self._T_camera_palm[:3, :3]
        q = X @ T_po[:3, :3].T  # object points rotated into palm axes (about the origin)
        Xc = (q + T_po[:3, 3]) @ R_cp.T + self._T_camera_palm[:3, 3]
        fx, fy = self._K[0, 0], self._K[1, 1]
        z = Xc[:, 2]
        n = len(X)
        dproj = np.zeros((n, 2, 3))
        dproj[:, 0, 0] = fx / z
        dproj[:, 0, 2] = -fx * Xc[:, 0] / z**2
        dproj[:, 1, 1] = fy / z
        dproj[:, 1, 2] = -fy * Xc[:, 1] / z**2
        # dX_palm = dtheta x q + dp, dX_cam = R_cp dX_palm: a row a of dproj R_cp gives
        # a . (dtheta x q) = dtheta . (q x a) for the rotation and a for the translation
        A = dproj @ R_cp  # (n, 2, 3)
        J = np.empty((n, 2, 6))
        J[:, :, :3] = np.cross(q[:, None, :], A)
        J[:, :, 3:] = A
        return J.reshape(2 * n, 6)

    def _per_marker_rms(self, used: Sequence[int], T_po: Array, corners: dict[int, Array]) -> Array:
        cv2 = self._cv2
        T_co = self._T_camera_palm @ T_po
        rvec = cv2.Rodrigues(np.ascontiguousarray(T_co[:3, :3]))[0]
        tvec = T_co[:3, 3].reshape(3, 1)
        X = np.ascontiguousarray(self._X[list(used)].reshape(-1, 3))
        proj, _ = cv2.projectPoints(X, rvec, tvec, self._K, None)
        d = proj.reshape(len(used), 4, 2) - np.array([corners[k] for k in used])
        return np.sqrt((d**2).sum(axis=2).mean(axis=1))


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
    set_only = {"outlier_px", "min_sigma_px"}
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
