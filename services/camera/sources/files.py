"""Recorded frames: a folder of images (sorted by name) or a video file, read with OpenCV
and paced at ``fps`` (0: as fast as they are read). Colour is converted to mono8. At the end
the source loops (``loop``) or reports itself disconnected."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np

from services.camera.sources.base import (
    EndOfStreamError,
    Frame,
    FrameSource,
    SourceUnavailableError,
    new_trace,
)

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm")


@dataclass(frozen=True)
class FilesSourceConfig:
    """path: an image folder or a video file; fps: pacing (0 = unpaced); loop at the end."""

    RULES: ClassVar[dict[str, Any]] = {"fps": (0.0, 10_000.0)}

    path: str = ""
    fps: float = 15.0
    loop: bool = False
    exposure_s: float = 0.0


def to_mono8(img: np.ndarray) -> np.ndarray:
    """Grey 8-bit version of what OpenCV read (BGR → grey; 16-bit scaled down)."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    return img


class FilesSource(FrameSource):
    """Image folder or video file."""

    kind = "files"

    def __init__(self, camera: str, width: int, height: int, config: FilesSourceConfig,
                 on_drop=None) -> None:
        super().__init__(camera, width, height, on_drop)
        self.cfg = config
        self._files: list[Path] = []
        self._video: cv2.VideoCapture | None = None
        self._index = 0
        self._trigger = 0
        self._next_t = 0.0
        self._open = False

    @property
    def is_connected(self) -> bool:
        return self._open

    def connect(self) -> None:
        p = Path(self.cfg.path)
        if not self.cfg.path or not p.exists():
            raise SourceUnavailableError(
                f"files source: field 'path' = {self.cfg.path!r}: not found"
            )
        if p.is_dir():
            self._files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
            if not self._files:
                raise SourceUnavailableError(
                    f"files source: no images ({', '.join(IMAGE_SUFFIXES)}) in {str(p)!r}"
                )
        else:
            self._video = cv2.VideoCapture(str(p))
            if not self._video.isOpened():
                raise SourceUnavailableError(
                    f"files source: {str(p)!r} is not a video OpenCV opens"
                )
        self._index = 0
        self._next_t = time.monotonic()
        self._open = True

    def _next_image(self) -> np.ndarray | None:
        if self._video is not None:
            ok, img = self._video.read()
            if not ok and self.cfg.loop:
                self._video.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, img = self._video.read()
            return img if ok else None
        if self._index >= len(self._files):
            if not self.cfg.loop:
                return None
            self._index = 0
        path = self._files[self._index]
        self._index += 1
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:  # unreadable file: an empty image that check_frame refuses
            return np.zeros((0, 0), np.uint8)
        return img

    def _grab(self, timeout_s: float) -> Frame:
        if not self._open:
            raise SourceUnavailableError("files source: not connected")
        if self.cfg.fps > 0:
            delay = self._next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self._next_t = max(self._next_t + 1.0 / self.cfg.fps, time.monotonic() - 1.0)
        img = self._next_image()
        if img is None:
            self._open = False
            raise EndOfStreamError("files source: end of the recording")
        self._trigger += 1
        return Frame(image=to_mono8(img), trace=new_trace(self._trigger, time.time_ns()),
                     exposure_s=self.cfg.exposure_s)

    def _close(self) -> None:
        if self._video is not None:
            self._video.release()
            self._video = None
        self._open = False
