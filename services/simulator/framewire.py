"""Camera frames on the wire without whole-frame copies: the simulator's publishing side.

``common.messages.encode`` packs a ``CameraFrame`` with ``msgpack.packb``, which copies the
5 MB image into its buffer and again into the returned bytes, and the runtime's shared-memory
publisher copies that payload once more into a Zenoh SHM buffer: three 5 MB copies per frame
(≈ 3.3 ms on the project's 2-core machine, more than rendering the frame). Here:

- the renderer writes each frame into a ``bytearray`` (:func:`image_buffer`; a numpy view of
  it is what ``render_frame`` fills);
- :func:`frame_parts` packs the message's fields around the image as msgpack, byte for byte
  what ``common.messages.encode`` gives (the frame's other fields are validated by that
  encoder on a 1 × 1 stand-in of the image; the test checks the bytes are identical);
- :class:`FramePublisher` copies the three parts straight into one SHM buffer and puts it
  (one copy per frame), or joins them into bytes when the pool is exhausted or SHM is off.

Receivers decode with the ordinary validating decoder (or the camera service's zero-copy
reader, ``services/camera/sources/framewire.py``): nothing on the wire changes.
"""

from __future__ import annotations

import contextlib
from typing import Any

import msgpack
import numpy as np

from common import messages as m


def image_buffer(height: int, width: int) -> tuple[bytearray, np.ndarray]:
    """A ``bytearray`` of ``height × width`` bytes and its writable (rows, columns) uint8
    view (render into the view, publish the bytearray)."""
    raw = bytearray(height * width)
    return raw, np.frombuffer(raw, dtype=np.uint8).reshape(height, width)


def _bin_header(n: int) -> bytes:
    """msgpack's header of a bin of ``n`` bytes, in the shortest form (as ``packb`` writes)."""
    if n < 0x100:
        return b"\xc4" + n.to_bytes(1, "big")
    if n < 0x10000:
        return b"\xc5" + n.to_bytes(2, "big")
    if n < 0x1_0000_0000:
        return b"\xc6" + n.to_bytes(4, "big")
    raise ValueError(f"image of {n} bytes: too large for msgpack")


def _map_header(n: int) -> bytes:
    packer = msgpack.Packer(use_bin_type=True, autoreset=False)
    packer.pack_map_header(n)
    return bytes(packer.bytes())


def frame_parts(msg: m.CameraFrame) -> tuple[bytes, bytes, str]:
    """(prefix, suffix, encoding) such that ``prefix + msg.image bytes + suffix`` is
    exactly ``common.messages.encode(msg)[0]``. Every field but the image's pixels is
    validated by that encoder; the image must be a C-contiguous 2-D uint8 array."""
    img = msg.image
    if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 2
            and img.flags.c_contiguous):
        raise m.MessageError("field 'image': expected a C-contiguous 2-D uint8 array")
    n = int(img.nbytes)
    if n > m.MAX_PAYLOAD:
        raise m.MessageError(f"field 'image': {n} bytes, more than {m.MAX_PAYLOAD}")
    stand_in = m.CameraFrame(camera=msg.camera, image=np.zeros((1, 1), np.uint8),
                             exposure_s=msg.exposure_s, trace=msg.trace,
                             offset_u=msg.offset_u, offset_v=msg.offset_v)
    small, encoding = m.encode(stand_in)
    wire: dict[str, Any] = msgpack.unpackb(small, raw=False)
    pack = msgpack.Packer(use_bin_type=True).pack
    head, tail = [_map_header(len(wire))], []
    out = head
    for key, value in wire.items():
        out.append(pack(key))
        if key != "image":
            out.append(pack(value))
            continue
        out.append(_map_header(len(value)))
        for k2, v2 in value.items():
            out.append(pack(k2))
            if k2 == "shape":
                out.append(pack(list(img.shape)))
            elif k2 == "data":
                out.append(_bin_header(n))
                out = tail  # everything after the pixels
            else:
                out.append(pack(v2))
    return b"".join(head), b"".join(tail), encoding


class FramePublisher:
    """Publishes camera frames on one key, the image's bytes copied once (into Zenoh shared
    memory when ``shm_bytes`` > 0 and a buffer is free, else joined into one bytes object).
    ``fallbacks`` counts frames sent without SHM (pool exhausted)."""

    def __init__(self, session: Any, key: str, shm_bytes: int = 0) -> None:
        self.key = key
        self._pub = session.declare_publisher(key)
        self._provider = None
        if shm_bytes > 0:
            import zenoh.shm as zshm

            self._provider = zshm.ShmProvider.default_backend(int(shm_bytes))
            self._policy = zshm.GarbageCollect(zshm.JustAlloc())
        self.fallbacks = 0

    def put(self, msg: m.CameraFrame, pixels: bytes | bytearray | None = None) -> int:
        """Publish ``msg``; ``pixels`` is the bytes-like object behind ``msg.image`` (its
        ``bytearray`` from :func:`image_buffer`), else the image is copied out. Returns the
        payload's size in bytes."""
        prefix, suffix, encoding = frame_parts(msg)
        if pixels is None or len(pixels) != msg.image.nbytes:
            pixels = msg.image.tobytes()
        a, b = len(prefix), len(prefix) + len(pixels)
        size = b + len(suffix)
        payload: Any = None
        if self._provider is not None:
            try:
                buf = self._provider.alloc(size, self._policy)
            except Exception:
                self.fallbacks += 1
            else:
                buf[0:a] = prefix
                buf[a:b] = pixels
                buf[b:size] = suffix
                payload = buf
        if payload is None:
            payload = b"".join((prefix, pixels, suffix))
        self._pub.put(payload, encoding=encoding)
        return size

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):  # already closed with the session
            self._pub.undeclare()
