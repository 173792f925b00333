"""A real-camera model for rendered frames: what a phone or webcam does to the ideal image.

The renderer draws an ideal pinhole image (:mod:`workbench.render.offscreen`). Real frames
differ (see the vision notes): lens distortion, motion blur while the object turns, defocus,
vignetting, auto-exposure changes, shot and read noise, JPEG blocks. :class:`RealCameraModel`
applies them to a rendered frame, in the order light meets them:

1. **lens distortion** (:func:`distortion_maps`): render ideal, then remap. For every pixel
   ``(u, v)`` of the distorted image, the ideal pixel it sees is ``K undistort(K^-1 (u, v))``
   with the camera's OpenCV ``dist`` (``cv2.undistortPoints``, iterated to convergence); the
   ideal image is sampled there (bilinear). Pixels that see outside the ideal view replicate
   its border;
2. **motion blur** (``exposure_time`` [s]): a line kernel along the marker's image velocity
   times the exposure (the caller passes the displacement ``blur_px`` (2,), e.g. the marker
   centre's image motion over the exposure, from the ground truth);
3. **defocus** (``defocus_px``): a pillbox (disk) kernel of that radius [px];
4. **vignetting** (``vignetting``): the relative loss of light at the image corner, with the
   ``cos^4`` falloff shape ``1 / (1 + a r^2)^2`` (r: distance from the principal point over
   its distance to the farthest corner), and **exposure** changes: a gain
   ``exp(exposure_amplitude sin(2 pi t / exposure_period) + exposure_jitter N(0, 1))`` (slow
   auto-exposure drift plus frame-to-frame flicker);
5. **sensor noise**: shot noise (Poisson, approximated Gaussian with variance ``I 255 /
   full_well`` grey levels^2 at intensity ``I``; ``full_well`` electrons at white) and read
   noise (``read_noise`` grey levels), then rounding to 8 bits;
6. **JPEG** at ``jpeg_quality`` (OpenCV's encoder, 4:2:0 chroma).

Every effect is off at its default (0), so ``RealCameraModel()`` changes nothing. Scene key:
a ``[camera.realcam]`` table with these names (``scenes/*_realcam.toml``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..episode import CameraSpec

Array = NDArray[np.float64]

__all__ = ["RealCameraModel", "distort_points", "distortion_maps"]


@dataclass(frozen=True)
class RealCameraModel:
    """Degradations of a real camera (see the module docstring); every one off at 0.

    ``jpeg_quality`` 1-100 (0: no JPEG); ``full_well`` [electrons at white] (0: no shot noise);
    ``read_noise`` [grey levels]; ``exposure_time`` [s] (motion blur); ``defocus_px`` [px];
    ``vignetting`` [0, 0.95) light lost at the corner; ``exposure_amplitude`` [log gain],
    ``exposure_period`` [s], ``exposure_jitter`` [log gain std per frame]; ``distortion``
    whether the camera's ``dist`` is applied (render ideal, then remap).
    """

    jpeg_quality: int = 0
    full_well: float = 0.0
    read_noise: float = 0.0
    exposure_time: float = 0.0
    defocus_px: float = 0.0
    vignetting: float = 0.0
    exposure_amplitude: float = 0.0
    exposure_period: float = 4.0
    exposure_jitter: float = 0.0
    distortion: bool = True

    def __post_init__(self) -> None:
        q = self.jpeg_quality
        if not (isinstance(q, int | np.integer) and 0 <= int(q) <= 100):
            raise ValueError(f"jpeg_quality must be an integer in 0..100 (0: off), got {q!r}")
        for name, hi in (
            ("full_well", 1e7),
            ("read_noise", 100.0),
            ("exposure_time", 1.0),
            ("defocus_px", 50.0),
            ("exposure_amplitude", 3.0),
            ("exposure_jitter", 3.0),
        ):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and 0.0 <= v <= hi):
                raise ValueError(f"{name} must be in [0, {hi:g}], got {v!r}")
        if not (0.0 <= float(self.vignetting) < 0.95):
            raise ValueError(f"vignetting must be in [0, 0.95), got {self.vignetting!r}")
        if not (math.isfinite(self.exposure_period) and self.exposure_period > 0):
            raise ValueError(f"exposure_period must be > 0 s, got {self.exposure_period!r}")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def apply(
        self,
        rgb: NDArray[np.uint8],
        camera: CameraSpec,
        *,
        rng: np.random.Generator,
        t: float = 0.0,
        blur_px: Array | None = None,
    ) -> NDArray[np.uint8]:
        """The frame a real camera would give of the ideal render ``rgb`` (H, W, 3) uint8
        taken at ``t`` [s]; ``blur_px`` (2,) the image displacement over the exposure [px]."""
        import cv2

        img: Any = np.ascontiguousarray(rgb)
        H, W = img.shape[:2]
        if self.distortion and np.any(camera.dist != 0):
            mx, my = distortion_maps(camera)
            img = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        work = img.astype(np.float32)
        if self.exposure_time > 0 and blur_px is not None:
            k = _line_kernel(np.asarray(blur_px, dtype=float))
            if k is not None:
                work = cv2.filter2D(work, -1, k, borderType=cv2.BORDER_REPLICATE)
        if self.defocus_px > 0:
            work = cv2.filter2D(
                work, -1, _disk_kernel(float(self.defocus_px)), borderType=cv2.BORDER_REPLICATE
            )
        gain = 1.0
        if self.exposure_amplitude > 0:
            gain *= math.exp(
                self.exposure_amplitude * math.sin(2.0 * math.pi * t / self.exposure_period)
            )
        if self.exposure_jitter > 0:
            gain *= math.exp(self.exposure_jitter * float(rng.standard_normal()))
        if self.vignetting > 0:
            work *= _vignette(camera, W, H, float(self.vignetting))[:, :, None] * gain
        elif gain != 1.0:
            work *= gain
        np.clip(work, 0.0, 255.0, out=work)
        if self.full_well > 0 or self.read_noise > 0:
            var = np.full_like(work, float(self.read_noise) ** 2)
            if self.full_well > 0:
                var += work * (255.0 / float(self.full_well))
            noise = rng.standard_normal(work.shape, dtype=np.float32)
            work += noise * np.sqrt(var)
        out = np.clip(np.rint(work), 0, 255).astype(np.uint8)
        if self.jpeg_quality > 0:
            ok, buf = cv2.imencode(
                ".jpg",
                cv2.cvtColor(out, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)],
            )
            dec = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
            if dec is not None:
                out = cv2.cvtColor(dec, cv2.COLOR_BGR2RGB)
        return np.ascontiguousarray(out)


def _line_kernel(d: Array) -> NDArray[np.float32] | None:
    """Normalised line kernel along displacement ``d`` (2,) [px] (anti-aliased); None < 0.5 px."""
    L = float(np.hypot(d[0], d[1]))
    if L < 0.5:
        return None
    r = int(math.ceil(L / 2.0)) + 1
    size = 2 * r + 1
    k = np.zeros((size, size), np.float32)
    n = max(int(math.ceil(L * 4)), 2)
    s = np.linspace(-0.5, 0.5, n)
    xs = r + s * d[0]
    ys = r + s * d[1]
    x0 = np.floor(xs).astype(int)
    y0 = np.floor(ys).astype(int)
    fx = xs - x0
    fy = ys - y0
    for dx, dy, w in (
        (0, 0, (1 - fx) * (1 - fy)),
        (1, 0, fx * (1 - fy)),
        (0, 1, (1 - fx) * fy),
        (1, 1, fx * fy),
    ):
        np.add.at(k, (np.clip(y0 + dy, 0, size - 1), np.clip(x0 + dx, 0, size - 1)), w)
    return k / k.sum()


@lru_cache(maxsize=16)
def _disk_cached(r10: int) -> NDArray[np.float32]:
    r = r10 / 10.0
    n = int(math.ceil(r)) + 1
    ss = 8  # supersampled coverage of each kernel pixel
    g = (np.arange(-n * ss, (n + 1) * ss) + 0.5) / ss - 0.5
    X, Y = np.meshgrid(g, g)
    inside = (X * X + Y * Y <= r * r).astype(np.float32)
    k = inside.reshape(2 * n + 1, ss, 2 * n + 1, ss).mean(axis=(1, 3))
    return (k / k.sum()).astype(np.float32)


def _disk_kernel(radius: float) -> NDArray[np.float32]:
    """Pillbox kernel of ``radius`` [px] (pixel coverage, normalised)."""
    return _disk_cached(max(1, int(round(10 * radius))))


def _vignette(camera: CameraSpec, W: int, H: int, a: float) -> NDArray[np.float32]:
    return _vignette_cached(W, H, float(camera.K[0, 2]), float(camera.K[1, 2]), round(a, 6))


@lru_cache(maxsize=8)
def _vignette_cached(W: int, H: int, cx: float, cy: float, a: float) -> NDArray[np.float32]:
    """``1 / (1 + b r^2)^2`` with ``b`` such that the farthest corner keeps ``1 - a``."""
    rmax2 = max((x - cx) ** 2 + (y - cy) ** 2 for x in (0, W - 1) for y in (0, H - 1))
    b = (1.0 / math.sqrt(1.0 - a)) - 1.0
    u = np.arange(W, dtype=np.float32) - cx
    v = np.arange(H, dtype=np.float32) - cy
    r2 = (u[None, :] ** 2 + v[:, None] ** 2) / rmax2
    return (1.0 / (1.0 + b * r2) ** 2).astype(np.float32)


def distortion_maps(camera: CameraSpec) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``cv2.remap`` maps (H, W) float32 taking an ideal render of ``camera`` (its K, no
    distortion) to the distorted image its ``dist`` gives: the ideal pixel each real pixel sees.
    Cached per camera intrinsics."""
    key = (
        camera.width,
        camera.height,
        tuple(np.round(camera.K.ravel(), 9)),
        tuple(np.round(camera.dist, 12)),
    )
    return _maps_cached(key)


@lru_cache(maxsize=4)
def _maps_cached(key: tuple[Any, ...]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    import cv2

    W, H, k, d = key
    K = np.array(k, dtype=np.float64).reshape(3, 3)
    dist = np.array(d, dtype=np.float64)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(
        pts,
        K,
        dist,
        R=None,
        P=K,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-7),
    ).reshape(H, W, 2)
    return ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32)


def distort_points(camera: CameraSpec, px_ideal: Array) -> Array:
    """Image pixels (N, 2) of ideal (undistorted) pixels ``px_ideal`` (N, 2) of ``camera``."""
    import cv2

    p = np.asarray(px_ideal, dtype=np.float64).reshape(-1, 2)
    if not np.any(camera.dist != 0):
        return p.copy()
    K = camera.K
    x = (p[:, 0] - K[0, 2]) / K[0, 0]
    y = (p[:, 1] - K[1, 2]) / K[1, 1]
    pts = np.column_stack([x, y, np.ones_like(x)])
    out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, camera.dist)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)
