"""Recorded and live camera streams for the vision estimator.

- :class:`ImageFolderSource`: a folder of images (PNG/JPEG/BMP/TIFF, sorted by name), with
  times from a ``frames.csv`` (``t,file``) in the folder or from a frame rate;
- :class:`VideoFileSource`: a video file (anything OpenCV's ``VideoCapture`` opens);
- :class:`LiveCamera`: a live ``cv2.VideoCapture`` device or URL, for use during experiments;
- :func:`load_camera`: a :class:`~workbench.episode.CameraSpec` from a TOML file (``[camera]``
  as in a session: ``width``, ``height``, ``K``, ``dist``, ``T_palm_camera``, ``fps``) or from an
  OpenCV calibration file (YAML/XML/JSON with ``camera_matrix``, ``distortion_coefficients``,
  ``image_width``, ``image_height``);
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
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..episode import CameraSpec
from ..errors import VisionError
from .aruco import ArucoEstimator, VisionEstimate

__all__ = [
    "IMAGE_SUFFIXES",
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


def _camera_from_mapping(c: dict[str, Any], where: str) -> CameraSpec:
    missing = {"width", "height", "K"} - set(c)
    if missing:
        raise VisionError(f"{where}: missing keys {sorted(missing)}")
    try:
        return CameraSpec(
            width=int(c["width"]),
            height=int(c["height"]),
            K=np.asarray(c["K"], dtype=float),
            T_palm_camera=np.asarray(c.get("T_palm_camera", np.eye(4)), dtype=float),
            dist=np.asarray(c.get("dist", np.zeros(5)), dtype=float),
            fps=float(c.get("fps", 30.0)),
        )
    except (ValueError, TypeError) as e:
        raise VisionError(f"{where}: {e}") from None


def load_camera(path: str | Path, *, T_palm_camera: Any = None) -> CameraSpec:
    """Camera intrinsics (and pose) from a TOML ``[camera]`` table or an OpenCV calibration file.

    ``T_palm_camera`` (4, 4) overrides the file's pose; without either, the identity (poses
    then come out in the camera frame).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera file not found: {path}")
    if path.suffix.lower() == ".toml":
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise VisionError(f"{path}: not valid TOML: {e}") from None
        table = data.get("camera", data)
        if T_palm_camera is not None:
            table = {**table, "T_palm_camera": T_palm_camera}
        return _camera_from_mapping(dict(table), f"{path} [camera]")
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise VisionError(f"{path}: not an OpenCV YAML/XML/JSON calibration file")
    try:
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        w = fs.getNode("image_width").real()
        h = fs.getNode("image_height").real()
    finally:
        fs.release()
    if K is None:
        raise VisionError(f"{path}: no camera_matrix node")
    table = {
        "width": int(w),
        "height": int(h),
        "K": K,
        "dist": np.zeros(5) if dist is None else dist.ravel(),
        "T_palm_camera": np.eye(4) if T_palm_camera is None else T_palm_camera,
    }
    return _camera_from_mapping(table, str(path))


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
