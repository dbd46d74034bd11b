"""A live camera through OpenCV's ``VideoCapture`` (a device index such as ``0``, a V4L2
path, or a stream URL). Frames are converted to mono8; the capture time is the host clock
when the frame was returned (OpenCV gives no reliable exposure timestamp)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, ClassVar

import cv2

from services.camera.sources.base import (
    Frame,
    FrameSource,
    FrameTimeoutError,
    SourceUnavailableError,
    new_trace,
)
from services.camera.sources.files import to_mono8


@dataclass(frozen=True)
class OpenCVSourceConfig:
    """device: index ("0") or path/URL; width/height/fps requested from the driver (0: leave)."""

    RULES: ClassVar[dict[str, Any]] = {"fps": (0.0, 10_000.0), "width": (0, 100_000),
                                       "height": (0, 100_000)}

    device: str = "0"
    width: int = 0
    height: int = 0
    fps: float = 0.0


class OpenCVSource(FrameSource):
    """cv2.VideoCapture device."""

    kind = "opencv"

    def __init__(self, camera: str, width: int, height: int, config: OpenCVSourceConfig,
                 on_drop=None) -> None:
        super().__init__(camera, width, height, on_drop)
        self.cfg = config
        self._cap: cv2.VideoCapture | None = None
        self._trigger = 0

    @property
    def is_connected(self) -> bool:
        return self._cap is not None and self._cap.isOpened()

    def connect(self) -> None:
        dev: int | str = int(self.cfg.device) if self.cfg.device.isdigit() else self.cfg.device
        cap = cv2.VideoCapture(dev)
        if not cap.isOpened():
            raise SourceUnavailableError(f"opencv source: field 'device' = {self.cfg.device!r}: "
                                    "cannot be opened")
        for prop, value in ((cv2.CAP_PROP_FRAME_WIDTH, self.cfg.width),
                            (cv2.CAP_PROP_FRAME_HEIGHT, self.cfg.height),
                            (cv2.CAP_PROP_FPS, self.cfg.fps)):
            if value:
                cap.set(prop, value)
        self._cap = cap

    def _grab(self, timeout_s: float) -> Frame:
        if self._cap is None:
            raise SourceUnavailableError("opencv source: not connected")
        t0 = time.monotonic()
        ok, img = self._cap.read()
        if not ok:
            if time.monotonic() - t0 < timeout_s and self._cap.isOpened():
                raise FrameTimeoutError(f"opencv source {self.cfg.device!r}: no frame")
            raise SourceUnavailableError(f"opencv source {self.cfg.device!r}: read failed")
        self._trigger += 1
        return Frame(image=to_mono8(img), trace=new_trace(self._trigger, time.time_ns()))

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
