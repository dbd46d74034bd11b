"""The low-rate JPEG preview: the frame downscaled, with the search region and the
detection (circle of the measured diameter, cross at the centre) drawn in."""

from __future__ import annotations

import cv2
import numpy as np

from services.camera.vision.feature import Feature


def preview_jpeg(image: np.ndarray, feature: Feature | None, scale: int, quality: int) -> bytes:
    """JPEG bytes of ``image`` reduced ``scale`` times with the overlay of ``feature``."""
    h, w = image.shape
    small = cv2.resize(image, (max(w // scale, 1), max(h // scale, 1)),
                       interpolation=cv2.INTER_AREA)
    canvas = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    if feature is not None:
        u0, v0, u1, v1 = feature.roi
        if u1 > u0 and v1 > v0:
            cv2.rectangle(canvas, (u0 // scale, v0 // scale), (u1 // scale, v1 // scale),
                          (255, 160, 0), 1)
        if feature.found and feature.u is not None and feature.v is not None:
            # sub-pixel drawing: 4 fractional bits; pixel centres at integers on both scales
            shift = 4
            cu = round((feature.u + 0.5) / scale * (1 << shift) - (1 << (shift - 1)))
            cv = round((feature.v + 0.5) / scale * (1 << shift) - (1 << (shift - 1)))
            r = max(round(feature.diameter_px / 2 / scale * (1 << shift)), 1 << shift)
            cv2.circle(canvas, (cu, cv), r, (0, 220, 0), 1, cv2.LINE_AA, shift)
            arm = 4 << shift
            cv2.line(canvas, (cu - arm, cv), (cu + arm, cv), (0, 0, 255), 1, cv2.LINE_AA, shift)
            cv2.line(canvas, (cu, cv - arm), (cu, cv + arm), (0, 0, 255), 1, cv2.LINE_AA, shift)
        label = f"{feature.mode} {'found' if feature.found else 'miss'}"
        cv2.putText(canvas, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1)
    ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
