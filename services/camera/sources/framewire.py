"""Decoding a ``CameraFrame`` payload without copying its image.

``common.messages.decode`` unpacks the payload with msgpack, which copies the 5 MB of pixels
into a new bytes object (≈ 1.1 ms per full frame on the project's 2-core machine). Here the
payload is walked instead: the image's pixels stay where they are (the returned image is a
read-only numpy view of ``payload``) and every other field goes through the catalogue's
validating decoder, on a re-packed copy of the message whose image is a 1 × 1 stand-in of
the same dtype. The image itself is then checked as the decoder checks it (dtype, 2-D shape,
byte count). Anything the walk does not expect (another layout, a truncated or malformed
payload, unknown fields) goes to ``common.messages.decode`` on the whole payload, so what is
refused, and the error that says why, is the catalogue's.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import msgpack
import numpy as np

from common import messages as m

_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8,
          0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8, 0xD4: 2, 0xD5: 3, 0xD6: 5, 0xD7: 9, 0xD8: 17}
_SIZED = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xD9: 1, 0xDA: 2, 0xDB: 4}  # bin / str: length bytes
_EXT = {0xC7: 1, 0xC8: 2, 0xC9: 4}


class _LayoutError(Exception):
    """The payload is not laid out as the walk expects: decode it the ordinary way."""


def _uint(buf: bytes, i: int, n: int) -> int:
    if i + n > len(buf):
        raise _LayoutError
    return int.from_bytes(buf[i : i + n], "big")


def _container(buf: bytes, i: int) -> tuple[str, int, int]:
    """('map' | 'array' | '', number of items, index after the header) at ``i``."""
    b = buf[i]
    if 0x80 <= b <= 0x8F:
        return "map", b & 0x0F, i + 1
    if 0x90 <= b <= 0x9F:
        return "array", b & 0x0F, i + 1
    if b in (0xDC, 0xDE):
        return ("array" if b == 0xDC else "map"), _uint(buf, i + 1, 2), i + 3
    if b in (0xDD, 0xDF):
        return ("array" if b == 0xDD else "map"), _uint(buf, i + 1, 4), i + 5
    return "", 0, i


def _skip(buf: bytes, i: int) -> int:
    """Index just after the msgpack object that starts at ``i``."""
    if i >= len(buf):
        raise _LayoutError
    b = buf[i]
    if b <= 0x7F or b >= 0xE0:
        return i + 1
    if 0xA0 <= b <= 0xBF:
        return i + 1 + (b & 0x1F)
    kind, n, j = _container(buf, i)
    if kind:
        for _ in range(n * (2 if kind == "map" else 1)):
            j = _skip(buf, j)
        return j
    if b in _FIXED:
        return i + 1 + _FIXED[b]
    if b in _SIZED:
        k = _SIZED[b]
        return i + 1 + k + _uint(buf, i + 1, k)
    if b in _EXT:
        k = _EXT[b]
        return i + 2 + k + _uint(buf, i + 1, k)
    raise _LayoutError  # 0xC1: never used


def _bin(buf: bytes, i: int) -> tuple[int, int]:
    """(offset, length) of the bytes of the bin object at ``i``."""
    b = buf[i]
    if b not in (0xC4, 0xC5, 0xC6):
        raise _LayoutError
    k = _SIZED[b]
    n = _uint(buf, i + 1, k)
    start = i + 1 + k
    if start + n > len(buf):
        raise _LayoutError
    return start, n


def _walk(payload: bytes, encoding: Any) -> m.CameraFrame:
    kind, n, i = _container(payload, 0)
    if kind != "map":
        raise _LayoutError
    wire: dict[str, Any] = {}
    pixels: tuple[int, int] | None = None
    shape: Any = None
    for _ in range(n):
        k_end = _skip(payload, i)
        key = msgpack.unpackb(payload[i:k_end], raw=False)
        if key != "image":
            v_end = _skip(payload, k_end)
            wire[key] = msgpack.unpackb(payload[k_end:v_end], raw=False)
            i = v_end
            continue
        kind, n_img, j = _container(payload, k_end)
        if kind != "map":
            raise _LayoutError
        image: dict[str, Any] = {}
        for _ in range(n_img):
            s_end = _skip(payload, j)
            sub = msgpack.unpackb(payload[j:s_end], raw=False)
            v_end = _skip(payload, s_end)
            if sub == "data":
                pixels = _bin(payload, s_end)
                image[sub] = b"\x00"
            else:
                image[sub] = msgpack.unpackb(payload[s_end:v_end], raw=False)
            j = v_end
        shape = image.get("shape")
        image["shape"] = [1, 1]
        wire[key] = image
        i = j
    if i != len(payload) or pixels is None:
        raise _LayoutError
    if not (isinstance(shape, list) and len(shape) == 2
            and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
            and math.prod(shape) == pixels[1]):
        raise _LayoutError  # the catalogue decoder says what is wrong with it
    msg = m.decode(msgpack.packb(wire, use_bin_type=True), encoding, m.CameraFrame)
    img = np.frombuffer(payload, dtype=np.uint8, count=pixels[1], offset=pixels[0])
    return replace(msg, image=img.reshape(shape))


def decode_frame(payload: bytes, encoding: Any = None) -> m.CameraFrame:
    """The ``CameraFrame`` in ``payload`` (as ``common.messages.decode(payload, encoding,
    CameraFrame)`` gives it, the image a read-only view of ``payload``); raises
    ``MessageError`` for what the catalogue refuses."""
    if len(payload) > m.MAX_PAYLOAD:
        return m.decode(payload, encoding, m.CameraFrame)  # refused there, with its message
    try:
        return _walk(payload, encoding)
    except (_LayoutError, IndexError, ValueError, msgpack.UnpackException):
        return m.decode(payload, encoding, m.CameraFrame)
