"""Frames in and out: a video file, a folder of images or a camera as one source of RGB frames,
and the annotated video written as MP4 (OpenCV's VideoWriter, codec mp4v).

`open_source(SOURCE)` takes an integer (a camera index), a folder (its images in name order) or a
video file OpenCV reads; its first frame is read on opening, so an unreadable video, an empty
folder or a camera that cannot be opened fails there, in one line (VideoError). `frames()` then
yields every frame in order; a frame of another size than the first is a VideoError, a frame that
cannot be decoded a FrameError (the frames before it are good), and a camera that stops
delivering simply ends the stream (`end_reason` says so).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cvmljax.core import atomic, images

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
DEFAULT_FPS = 30.0  # image folders, and videos or cameras that report no frame rate
VIDEO_CODEC = "mp4v"  # in every OpenCV build with FFmpeg; H.264 encoders are optional there


class VideoError(ValueError):
    """A source or output that cannot be used (unreadable video, empty folder, camera that cannot
    be opened, frames that change size), in one line naming it."""


class FrameError(VideoError):
    """One frame of a source that cannot be decoded; every frame before it was good."""


@dataclass(frozen=True)
class Frame:
    """One frame of a source: its index (0, 1, ...), the uint8 (H, W, 3) RGB image and where it came from."""

    index: int
    image: np.ndarray
    name: str  # the image file, or "VIDEO frame N" / "camera N frame N"


class FrameSource:
    """The common part of the sources: the first frame read on opening, size checks, closing."""

    kind = "source"

    def __init__(self, name: str, fps: float, count: int | None, first: np.ndarray):
        self.name = name
        self.fps = float(fps) if fps and math.isfinite(fps) and fps > 0 else DEFAULT_FPS
        self.count = count  # frames in the source where known (None: a camera)
        self.first = first
        self.end_reason: str | None = None  # why frames() ended early without an error (a camera)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) px of the first frame: every frame must keep it."""
        return int(self.first.shape[1]), int(self.first.shape[0])

    def _read(self, index: int) -> tuple[np.ndarray, str] | None:
        """Frame `index` (> 0) as (RGB image, name), None at the end; FrameError when it is broken."""
        raise NotImplementedError

    def frames(self, max_frames: int | None = None) -> Iterator[Frame]:
        """Every frame in order (at most max_frames), starting with the first."""
        index = 0
        image, name = self.first, self._frame_name(0)
        while max_frames is None or index < max_frames:
            if image.shape != self.first.shape:
                width, height = self.size
                raise VideoError(
                    f"{name}: {image.shape[1]}x{image.shape[0]} px, the first frame is {width}x{height}; "
                    "every frame must have one size"
                )
            yield Frame(index, image, name)
            index += 1
            got = self._read(index)
            if got is None:
                return
            image, name = got

    def _frame_name(self, index: int) -> str:
        return f"{self.name} frame {index}"

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ImageFolderSource(FrameSource):
    """The images of a folder (IMAGE_SUFFIXES), in name order: frame i is the i-th name."""

    kind = "folder"

    def __init__(self, folder: Path, fps: float | None = None):
        self.paths = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.paths:
            raise VideoError(f"{folder}: no images in the folder (expected {', '.join(IMAGE_SUFFIXES)} files)")
        first = images.read_rgb(self.paths[0])
        super().__init__(str(folder), fps or DEFAULT_FPS, len(self.paths), first)

    def _frame_name(self, index: int) -> str:
        return str(self.paths[index])

    def _read(self, index: int):
        if index >= len(self.paths):
            return None
        try:
            return images.read_rgb(self.paths[index]), str(self.paths[index])
        except images.ImageError as err:
            raise FrameError(f"frame {index}: {err}") from None


class _CaptureSource(FrameSource):
    """A cv2.VideoCapture (a file or a camera): BGR frames turned RGB."""

    def __init__(self, capture: cv2.VideoCapture, name: str, count: int | None, first_bgr: np.ndarray):
        self.capture = capture
        fps = capture.get(cv2.CAP_PROP_FPS)
        super().__init__(name, fps, count, _rgb(first_bgr))

    def close(self) -> None:
        self.capture.release()


def _rgb(bgr: np.ndarray) -> np.ndarray:
    if bgr.ndim == 2:
        return np.ascontiguousarray(np.repeat(bgr[:, :, None], 3, axis=2))
    return np.ascontiguousarray(bgr[:, :, 2::-1])


class VideoFileSource(_CaptureSource):
    """A video file that OpenCV's FFmpeg back end reads."""

    kind = "video"

    def __init__(self, path: Path, fps: float | None = None):
        if not path.is_file():
            raise VideoError(f"{path}: no such video file")
        capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        ok, first = capture.read() if capture.isOpened() else (False, None)
        if not ok or first is None:
            capture.release()
            raise VideoError(f"{path}: not a video OpenCV can read (no frame could be decoded)")
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        super().__init__(capture, str(path), count if count > 0 else None, first)
        if fps:
            self.fps = float(fps)

    def _read(self, index: int):
        ok, bgr = self.capture.read()
        if not ok or bgr is None:
            if self.count is not None and index < self.count:
                raise FrameError(f"{self.name}: frame {index} of {self.count} cannot be decoded (broken or truncated)")
            return None
        return _rgb(bgr), self._frame_name(index)


class CameraSource(_CaptureSource):
    """A camera by its OpenCV index; the stream ends when the camera stops delivering frames."""

    kind = "camera"

    def __init__(self, index: int, fps: float | None = None):
        capture = cv2.VideoCapture(index)
        if not capture.isOpened():
            capture.release()
            raise VideoError(f"camera {index}: cannot be opened (no such camera, or it is in use)")
        ok, first = capture.read()
        if not ok or first is None:
            capture.release()
            raise VideoError(f"camera {index}: opened but delivers no frames")
        super().__init__(capture, f"camera {index}", None, first)
        if fps:
            self.fps = float(fps)

    def _read(self, index: int):
        ok, bgr = self.capture.read()
        if not ok or bgr is None:
            self.end_reason = f"{self.name} stopped delivering frames after {index}"
            return None
        return _rgb(bgr), self._frame_name(index)


def open_source(source, fps: float | None = None) -> FrameSource:
    """A FrameSource for SOURCE: an integer (camera index), a folder of images or a video file.

    fps: the frame rate to assume (image folders have none; default DEFAULT_FPS); a video or a
    camera reports its own, which fps overrides."""
    text = str(source).strip()
    if text.isdigit():
        return CameraSource(int(text), fps)
    path = Path(text)
    if path.is_dir():
        return ImageFolderSource(path, fps)
    if not path.exists():
        raise VideoError(f"{path}: no such video file, image folder or camera index")
    return VideoFileSource(path, fps)


class Mp4Writer:
    """Writes RGB frames to an MP4 (mp4v) under a temporary name; `close()` (or leaving the
    `with` block, also on an error or Ctrl-C) finishes the file and renames it to `path`, so the
    video there is always a playable one holding every frame written. No frame written: no file."""

    def __init__(self, path, fps: float, size: tuple[int, int]):
        self.path = Path(path)
        self.size = (int(size[0]), int(size[1]))
        self.frames = 0
        self._stack = contextlib.ExitStack()
        tmp = self._stack.enter_context(atomic.temporary_path(self.path, keep_on_error=True))
        self._writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*VIDEO_CODEC), float(fps), self.size)
        if not self._writer.isOpened():
            self._stack.close()
            raise VideoError(f"{self.path}: OpenCV cannot write an {VIDEO_CODEC} MP4 here")
        self._tmp = tmp

    def write(self, image_rgb: np.ndarray) -> None:
        image = np.asarray(image_rgb)
        if image.dtype != np.uint8 or image.shape != (self.size[1], self.size[0], 3):
            raise VideoError(
                f"{self.path}: frame {self.frames} is {image.dtype} {image.shape}, expected uint8 "
                f"({self.size[1]}, {self.size[0]}, 3)"
            )
        self._writer.write(np.ascontiguousarray(image[:, :, ::-1]))
        self.frames += 1

    def close(self) -> None:
        if self._writer is None:
            return
        self._writer.release()
        self._writer = None
        if self.frames == 0:
            self._tmp.unlink(missing_ok=True)
        self._stack.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_strip(video_path, png_path, n: int = 4, width: int = 320) -> Path:
    """n frames of a video, evenly spaced from the first to the last, each scaled to `width` px
    and set side by side, as one PNG (a strip for a report)."""
    with VideoFileSource(Path(video_path)) as source:
        count = source.count or sum(1 for _ in source.frames())
    picks = set(np.linspace(0, count - 1, max(1, n)).round().astype(int).tolist())
    tiles = []
    with VideoFileSource(Path(video_path)) as source:
        scale = width / source.size[0]
        size = (width, max(1, round(source.size[1] * scale)))
        for frame in source.frames(count):
            if frame.index in picks:
                tiles.append(cv2.resize(frame.image, size, interpolation=cv2.INTER_AREA))
    return atomic.write_png(png_path, np.concatenate(tiles, axis=1))
