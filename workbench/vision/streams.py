"""Recorded and live camera streams for the vision estimator.

- :class:`ImageFolderSource`: a folder of images (PNG/JPEG/BMP/TIFF, sorted by name), with
  times from a ``frames.csv`` (``t,file``) in the folder or from a frame rate;
- :class:`VideoFileSource`: a video file (anything OpenCV's ``VideoCapture`` opens);
- :class:`LiveCamera`: a live ``cv2.VideoCapture`` device or URL, for use during experiments;
- :func:`read_calibration` / :func:`load_camera`: intrinsics from a TOML file (``[camera]``
  as in a session: ``width``, ``height``, ``K``, ``dist``, ``T_palm_camera``, ``fps``), an
  OpenCV calibration file (YAML/XML/JSON with ``camera_matrix``, ``distortion_coefficients``
  and, when present, ``image_width``, ``image_height``) or a ROS ``camera_info`` YAML; a file
  without the image size takes it from the frames (:func:`frame_size`), and a file with one
  must match them;
- :func:`track_stream`: run an :class:`~workbench.vision.ArucoEstimator` over any of them.

The first two are :class:`~workbench.episode.FrameSource` objects (``times``, ``len``, ``get``),
so :func:`workbench.pipeline.run_episode` can use them as an episode's frames. Images are
returned RGB uint8 (H, W, 3).
"""

from __future__ import annotations

import csv
import math
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..episode import CameraSpec
from ..errors import VisionError
from .aruco import ArucoEstimator, VisionEstimate

Array = NDArray[np.float64]

__all__ = [
    "IMAGE_SUFFIXES",
    "Calibration",
    "frame_size",
    "read_calibration",
    "ImageFolderSource",
    "LiveCamera",
    "VideoFileSource",
    "load_camera",
    "track_stream",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _read_rgb(path: Path) -> NDArray[np.uint8] | None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return None
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), np.uint8)


class ImageFolderSource:
    """Frames from image files in ``folder``.

    Times: ``frames.csv`` (``t,file``; files relative to the folder) when present, else
    ``fps`` (frame ``i`` at ``i / fps``); neither raises VisionError. An unreadable file gives
    None from ``get`` (counted in ``unreadable``).
    """

    def __init__(self, folder: str | Path, *, fps: float | None = None) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"image folder not found: {self.folder}")
        listing = self.folder / "frames.csv"
        if listing.is_file():
            times: list[float] = []
            files: list[Path] = []
            with open(listing, newline="") as f:
                r = csv.reader(f)
                header = next(r, None)
                if header is None or [h.strip() for h in header[:2]] != ["t", "file"]:
                    raise VisionError(f"{listing}: expected header 't,file', got {header}")
                for line_no, row in enumerate(r, 2):
                    if not row:
                        continue
                    try:
                        t = float(row[0])
                    except (ValueError, IndexError):
                        raise VisionError(
                            f"{listing}:{line_no}: t must be a number, got {row}"
                        ) from None
                    if not math.isfinite(t) or (times and t <= times[-1]):
                        raise VisionError(
                            f"{listing}:{line_no}: t must be finite and increasing, got {t}"
                        )
                    times.append(t)
                    files.append(self.folder / row[1].strip())
            self.paths = files
            self.times = np.array(times, dtype=float)
        else:
            self.paths = sorted(
                p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES
            )
            if not self.paths:
                raise VisionError(f"{self.folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
            if fps is None or not fps > 0:
                raise VisionError(
                    f"{self.folder}: no frames.csv to give frame times; pass fps (> 0), got {fps!r}"
                )
            self.times = np.arange(len(self.paths)) / float(fps)
        self.unreadable: set[int] = set()

    def __len__(self) -> int:
        return len(self.paths)

    def get(self, i: int) -> NDArray[np.uint8] | None:
        img = _read_rgb(self.paths[i])
        if img is None:
            self.unreadable.add(i)
        return img


class VideoFileSource:
    """Frames of a video file. ``fps`` overrides the container's frame rate.

    Sequential ``get`` calls read on; a jump seeks (slower). Frame count and times come from
    the container (``CAP_PROP_FRAME_COUNT``, frame rate); a count the container does not know
    is found by reading the file once.
    """

    def __init__(self, path: str | Path, *, fps: float | None = None) -> None:
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"video file not found: {self.path}")
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise VisionError(f"{self.path}: OpenCV cannot open this video")
        rate = float(fps) if fps else float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if not rate > 0:
            raise VisionError(f"{self.path}: the video does not state its frame rate; pass fps")
        n = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        if n <= 0:
            n = 0
            while self._cap.grab():
                n += 1
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        self.fps = rate
        self.times = np.arange(n) / rate
        self._next = 0
        self._cv2 = cv2

    def __len__(self) -> int:
        return len(self.times)

    def get(self, i: int) -> NDArray[np.uint8] | None:
        cv2 = self._cv2
        if i != self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, i)
        ok, img = self._cap.read()
        self._next = i + 1
        if not ok or img is None:
            return None
        return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), np.uint8)

    def close(self) -> None:
        self._cap.release()


class LiveCamera:
    """A live camera (``cv2.VideoCapture(device)``): iterate for ``(t, rgb)`` pairs.

    ``device``: an index (0) or a URL/pipeline string; ``width``/``height``/``fps`` are
    requested from the driver. ``t`` is seconds since the first frame (monotonic clock).
    Raises VisionError when the device cannot be opened.
    """

    def __init__(
        self,
        device: int | str = 0,
        *,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
    ) -> None:
        import cv2

        self._cv2 = cv2
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise VisionError(f"cannot open camera {device!r} with cv2.VideoCapture")
        if width:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        if fps:
            self._cap.set(cv2.CAP_PROP_FPS, fps)
        self.device = device
        self._t0: float | None = None

    @property
    def size(self) -> tuple[int, int] | None:
        """(W, H) the driver reports (None when it reports none)."""
        w = int(self._cap.get(self._cv2.CAP_PROP_FRAME_WIDTH) or 0)
        h = int(self._cap.get(self._cv2.CAP_PROP_FRAME_HEIGHT) or 0)
        return (w, h) if w > 0 and h > 0 else None

    def read(self) -> tuple[float, NDArray[np.uint8]] | None:
        """The next frame as ``(t, rgb)``, or None when the device gives none."""
        ok, img = self._cap.read()
        now = time.monotonic()
        if not ok or img is None:
            return None
        if self._t0 is None:
            self._t0 = now
        return now - self._t0, np.asarray(
            self._cv2.cvtColor(img, self._cv2.COLOR_BGR2RGB), np.uint8
        )

    def __iter__(self) -> Iterator[tuple[float, NDArray[np.uint8]]]:
        while True:
            f = self.read()
            if f is None:
                return
            yield f

    def close(self) -> None:
        self._cap.release()

    def __enter__(self) -> LiveCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Calibration:
    """Camera intrinsics as read from a calibration file.

    ``K`` (3, 3) [px]; ``dist`` OpenCV distortion coefficients; ``width`` / ``height`` [px]
    the image size the file states (None when it does not); ``path`` the file; ``format``
    "toml", "opencv" (YAML/XML/JSON written by ``cv::FileStorage``) or "ros" (a ROS
    ``camera_info`` YAML); ``fps`` and ``T_palm_camera`` when the file has them (TOML).
    """

    K: Array
    dist: Array
    width: int | None
    height: int | None
    path: str
    format: str
    fps: float | None = None
    T_palm_camera: Array | None = None

    def camera(
        self, *, image_size: tuple[int, int] | None = None, T_palm_camera: Any = None
    ) -> CameraSpec:
        """The :class:`CameraSpec`: size from the file, or ``image_size`` (W, H) (e.g. the
        frames'); both given must agree. ``T_palm_camera`` overrides the file's (identity
        without either)."""
        w, h = self.width, self.height
        if image_size is not None:
            W, H = int(image_size[0]), int(image_size[1])
            if w is not None and h is not None and (w, h) != (W, H):
                raise VisionError(
                    f"{self.path}: image_width x image_height: the file says {w}x{h}, "
                    f"the frames are {W}x{H}; expected the calibration of this camera mode"
                )
            w, h = W, H
        if w is None or h is None:
            raise VisionError(
                f"{self.path}: image_width/image_height: not in the file and no frames to take "
                "the size from; expected them in the file or image_size=(W, H)"
            )
        T = T_palm_camera if T_palm_camera is not None else self.T_palm_camera
        try:
            return CameraSpec(
                width=w,
                height=h,
                K=self.K,
                T_palm_camera=np.eye(4) if T is None else np.asarray(T, dtype=float),
                dist=self.dist,
                fps=float(self.fps) if self.fps else 30.0,
            )
        except ValueError as e:
            raise VisionError(f"{self.path}: {e}") from None


def _matrix(path: Path, field_name: str, value: Any, shape: tuple[int, int] | None) -> Array:
    """A matrix from a ROS-style ``{rows, cols, data}`` mapping or a nested list."""
    try:
        if isinstance(value, dict):
            if "data" not in value:
                raise ValueError("no 'data'")
            a: Any = np.asarray(value["data"], dtype=float).ravel()
            rows, cols = int(value.get("rows", 1)), int(value.get("cols", a.size))
            if a.size != rows * cols:
                raise VisionError(
                    f"{path}: {field_name}: expected {rows}x{cols} ({rows * cols} numbers in "
                    f"data), got {a.size}"
                )
            a = a.reshape(rows, cols)
        else:
            a = np.asarray(value, dtype=float)
    except (ValueError, TypeError) as e:
        raise VisionError(
            f"{path}: {field_name}: expected a matrix (rows, cols, data), got {value!r} ({e})"
        ) from None
    if shape is not None:
        if a.size != shape[0] * shape[1]:
            raise VisionError(
                f"{path}: {field_name}: expected {shape[0]}x{shape[1]} numbers, got {a.size}"
            )
        a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise VisionError(f"{path}: {field_name}: expected finite numbers, got {a.tolist()}")
    return a


def _size_field(path: Path, name: str, v: Any) -> int | None:
    if v is None:
        return None
    try:
        n = float(v)
    except (TypeError, ValueError):
        raise VisionError(f"{path}: {name}: expected a positive integer, got {v!r}") from None
    if n == 0:
        return None  # OpenCV reads a missing node as 0
    if not (n > 0 and n == int(n)):
        raise VisionError(f"{path}: {name}: expected a positive integer, got {v!r}")
    return int(n)


def _dist_field(path: Path, d: Any, model: str | None = None) -> Array:
    if d is None:
        return np.zeros(5)
    a = _matrix(path, "distortion_coefficients", d, None).ravel()
    if model is not None and model not in ("plumb_bob", "rational_polynomial"):
        raise VisionError(
            f"{path}: distortion_model: expected plumb_bob or rational_polynomial (OpenCV's "
            f"pinhole model), got {model!r}"
        )
    if a.size == 0:
        return np.zeros(5)
    if a.size not in (4, 5, 8, 12, 14):
        raise VisionError(
            f"{path}: distortion_coefficients: expected 4, 5, 8, 12 or 14 numbers, got {a.size}"
        )
    return a


def read_calibration(path: str | Path) -> Calibration:
    """Read a camera calibration file as users have them:

    - TOML: a ``[camera]`` table (or the top level) with ``K``, ``dist``, and optionally
      ``width``, ``height``, ``fps``, ``T_palm_camera``;
    - OpenCV (``cv::FileStorage`` YAML with the ``%YAML:1.0`` header, XML or JSON):
      ``camera_matrix``, ``distortion_coefficients``, optionally ``image_width`` and
      ``image_height`` (OpenCV's calibration sample writes them; many files do not);
    - ROS ``camera_info`` YAML (``camera_calibration``'s output): ``image_width``,
      ``image_height``, ``camera_matrix`` / ``distortion_coefficients`` as
      ``{rows, cols, data}``, ``distortion_model`` plumb_bob or rational_polynomial.

    Errors (VisionError) name the file and the field.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".toml":
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise VisionError(f"{path}: not valid TOML: {e}") from None
        c = dict(data.get("camera", data))
        where = Path(f"{path} [camera]")
        if "K" not in c:
            raise VisionError(f"{where}: missing keys ['K']: expected a 3x3 camera matrix [px]")
        T = c.get("T_palm_camera")
        return Calibration(
            K=_matrix(where, "K", c["K"], (3, 3)),
            dist=_dist_field(where, c.get("dist")),
            width=_size_field(where, "width", c.get("width")),
            height=_size_field(where, "height", c.get("height")),
            path=str(where),
            format="toml",
            fps=float(c["fps"]) if "fps" in c else None,
            T_palm_camera=None if T is None else _matrix(where, "T_palm_camera", T, (4, 4)),
        )
    head = path.read_bytes()[:64].lstrip()
    if suffix in (".yaml", ".yml") and not head.startswith(b"%YAML"):
        import yaml

        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise VisionError(f"{path}: not valid YAML: {e}") from None
        if not isinstance(data, dict) or "camera_matrix" not in data:
            raise VisionError(
                f"{path}: camera_matrix: missing; expected a ROS camera_info YAML or an "
                "OpenCV calibration file"
            )
        return Calibration(
            K=_matrix(path, "camera_matrix", data["camera_matrix"], (3, 3)),
            dist=_dist_field(
                path, data.get("distortion_coefficients"), data.get("distortion_model")
            ),
            width=_size_field(path, "image_width", data.get("image_width")),
            height=_size_field(path, "image_height", data.get("image_height")),
            path=str(path),
            format="ros",
        )
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise VisionError(f"{path}: not an OpenCV YAML/XML/JSON calibration file ({e})") from None
    if not fs.isOpened():
        raise VisionError(f"{path}: not an OpenCV YAML/XML/JSON calibration file")
    try:
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        wn, hn = fs.getNode("image_width"), fs.getNode("image_height")
        w = None if wn.empty() else wn.real()
        h = None if hn.empty() else hn.real()
    finally:
        fs.release()
    if K is None:
        raise VisionError(f"{path}: camera_matrix: missing; expected a 3x3 opencv-matrix")
    return Calibration(
        K=_matrix(path, "camera_matrix", K, (3, 3)),
        dist=_dist_field(path, dist),
        width=_size_field(path, "image_width", w),
        height=_size_field(path, "image_height", h),
        path=str(path),
        format="opencv",
    )


def frame_size(source: Any) -> tuple[int, int] | None:
    """(W, H) of a frame source's first readable frame (None when it has none)."""
    for i in range(min(len(source), 5)):
        img = source.get(i)
        if img is not None:
            return int(img.shape[1]), int(img.shape[0])
    return None


def load_camera(
    path: str | Path,
    *,
    T_palm_camera: Any = None,
    image_size: tuple[int, int] | None = None,
) -> CameraSpec:
    """Camera intrinsics (and pose) from a calibration file (:func:`read_calibration`).

    ``image_size`` (W, H): the frames' size, used when the file has none and checked against
    it when it has. ``T_palm_camera`` (4, 4) overrides the file's pose; without either, the
    identity (poses then come out in the camera frame).
    """
    return read_calibration(path).camera(image_size=image_size, T_palm_camera=T_palm_camera)


def track_stream(
    source: Any,
    estimator: ArucoEstimator,
    *,
    max_frames: int | None = None,
) -> Iterator[VisionEstimate]:
    """Yield a VisionEstimate per frame of a FrameSource (times from it) or a LiveCamera.

    A missing frame (None) yields a "lost" estimate with reason "missing".
    """
    if isinstance(source, LiveCamera):
        n = 0
        for t, img in source:
            yield estimator.estimate(img, t)
            n += 1
            if max_frames is not None and n >= max_frames:
                return
        return
    count = len(source) if max_frames is None else min(len(source), max_frames)
    for i in range(count):
        t = float(source.times[i])
        img = source.get(i)
        if img is None:
            yield VisionEstimate(t=t, status="lost", reason="missing")
            continue
        yield estimator.estimate(img, t)
