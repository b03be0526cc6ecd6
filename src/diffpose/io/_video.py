"""AVI / MP4 / MOV video files as `Radiographs`, decoded lazily through OpenCV (FFmpeg).

XROMM labs often keep their X-ray videos as AVI (MJPEG or uncompressed) files; XMALab reads them
with OpenCV too. Frames are decoded on access (`LazyFrames`: one decoded frame in memory per
access, sequential iteration without seeking). OpenCV returns 3-channel BGR frames; a frame whose
three channels are equal (grey content, the usual case) becomes its first channel unchanged,
otherwise the ITU-R BT.601 luma (`cv2.cvtColor(..., COLOR_BGR2GRAY)`).

**Frame times.** A video container stores a *playback* rate, which for high-speed X-ray video is
usually not the capture rate (the example trial's AVIs play at 30 frames/s). `times_s` is
`k / fps` from that rate with `times_source = "container frame rate"` and a note saying so;
pass the capture rate to the tracker or solver yourself when it differs.
"""

from __future__ import annotations

import dataclasses
import os
import threading
from typing import cast

import numpy as np

from ._radiographs import GeometryHints, LazyFrames, RadiographReadError, Radiographs


def _cv2():
    try:
        import cv2
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        raise RadiographReadError("video", "reading video needs OpenCV (pip install "
                                  "opencv-python-headless)") from None
    return cv2


def _grey(cv2, frame: np.ndarray) -> np.ndarray:
    if frame.ndim == 2:
        return frame
    if frame.shape[2] == 1:
        return frame[..., 0]
    b = frame[..., 0]
    if np.array_equal(b, frame[..., 1]) and np.array_equal(b, frame[..., 2]):
        return np.ascontiguousarray(b)
    if frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY)
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


class _Capture:
    """One open `cv2.VideoCapture` that reads forwards and seeks only when asked to jump."""

    def __init__(self, path: str):
        self.path = path
        self.lock = threading.Lock()
        self.cap = None
        self.next = 0

    def _open(self):
        cv2 = _cv2()
        cap = cv2.VideoCapture(self.path)
        if not cap.isOpened():
            raise RadiographReadError(self.path, "OpenCV cannot open the video (unknown codec "
                                      "or not a video file)")
        return cap

    def read(self, k: int) -> np.ndarray:
        cv2 = _cv2()
        with self.lock:
            if self.cap is None:
                self.cap = self._open()
                self.next = 0
            if k != self.next:
                self.cap.set(cv2.CAP_PROP_POS_FRAMES, k)
            ok, frame = self.cap.read()
            if not ok or frame is None:
                self.cap.release()
                self.cap = None
                raise RadiographReadError(self.path, f"frame {k} cannot be decoded (the file is "
                                          "truncated or corrupt)")
            self.next = k + 1
            return frame

    def __del__(self):
        if self.cap is not None:
            self.cap.release()


def read_video(path: str | os.PathLike[str]) -> Radiographs:
    """Read an AVI / MP4 / MOV (anything OpenCV's FFmpeg back end decodes) as `Radiographs`.

    Frames are `(T, H, W)` grey (`uint8` for 8-bit video), decoded lazily. The frame count is
    the container's; the last frame is decoded once when the file is opened, so a truncated
    file is reported here rather than in the middle of tracking.

    Raises:
        RadiographReadError: (a ValueError) OpenCV cannot open the file, it has no frames, or
            the last frame the container announces cannot be decoded (truncated file); the
            message names the file.
    """
    cv2 = _cv2()
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    cap = cv2.VideoCapture(path)
    try:
        if not cap.isOpened():
            raise RadiographReadError(path, "OpenCV cannot open the video (unknown codec or not "
                                      "a video file)")
        n = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        ok, first = cap.read()
        if not ok or first is None:
            raise RadiographReadError(path, "the video holds no decodable frame")
        if n <= 0:
            raise RadiographReadError(path, "the container does not give a frame count")
        if n > 1:
            cap.set(cv2.CAP_PROP_POS_FRAMES, n - 1)
            ok, last = cap.read()
            if not ok or last is None:
                raise RadiographReadError(
                    path, f"the container announces {n} frames but frame {n - 1} cannot be "
                    "decoded: the file is truncated or corrupt")
    finally:
        cap.release()
    grey0 = _grey(cv2, first)
    shape, dtype = grey0.shape, grey0.dtype
    source = _Capture(path)

    def read_frame(k: int) -> np.ndarray:
        out = _grey(cv2, source.read(k))
        if out.shape != shape or out.dtype != dtype:
            raise RadiographReadError(path, f"frame {k} decodes to {out.shape} {out.dtype}, "
                                      f"the first to {shape} {dtype}")
        return out

    def iterate():
        cap = cv2.VideoCapture(path)
        try:
            for k in range(n):
                ok, frame = cap.read()
                if not ok or frame is None:
                    raise RadiographReadError(path, f"frame {k} cannot be decoded (the file is "
                                              "truncated or corrupt)")
                yield _grey(cv2, frame)
        finally:
            cap.release()

    frames = LazyFrames(n, shape, dtype, read_frame, f"video {os.path.basename(path)}",
                        iterate=iterate)
    notes = [f"decoded with OpenCV {cv2.__version__}; colour frames become BT.601 luma"]
    times, source_name = None, None
    if np.isfinite(fps) and fps > 0:
        times = np.arange(n, dtype=np.float64) / fps
        source_name = "container frame rate"
        notes.append(f"frame times from the container's playback rate {fps:g} frames/s, which "
                     "may not be the capture rate")
    return Radiographs(frames=frames, pixel_spacing_mm=None, pixel_spacing_source=None,
                       times_s=times, times_source=source_name,
                       geometry_hints=GeometryHints(), paths=(path,), notes=tuple(notes))


def invert_radiographs(rad: Radiographs, invert: bool | None) -> Radiographs:
    """Videos and CINE files have no MONOCHROME1: only `invert=True` flips (`max - value`)."""
    if not invert:
        return rad
    frames = cast(LazyFrames, rad.frames)  # read_video and read_cine give LazyFrames
    top = np.iinfo(frames.dtype).max

    def read(k):
        return (top - frames.frame(k)).astype(frames.dtype)

    def iterate():
        for f in frames:
            yield (top - f).astype(frames.dtype)

    lazy = LazyFrames(len(frames), frames.shape[1:], frames.dtype, read,
                      repr(frames) + ", inverted", iterate=iterate)
    return dataclasses.replace(rad, frames=lazy, inverted=True)
