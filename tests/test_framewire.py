"""Camera frames on the wire without whole-frame copies: the simulator's encoder gives the
catalogue's bytes exactly, the camera's zero-copy decoder gives the catalogue's message (and
refuses what it refuses, with its words)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from common import messages as m
from services.camera.sources.framewire import decode_frame
from services.simulator.framewire import frame_parts, image_buffer


def frame(shape: tuple[int, int], seed: int = 0,
          stamps: int = 3) -> tuple[bytearray, m.CameraFrame]:
    raw, img = image_buffer(*shape)
    img[:] = np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)
    trace = m.Trace(trigger_id=7, capture_ns=1_700_000_000_000_000_000, stamps=[
        m.Stamp(stage=f"s{i}", host="h", t_ns=1_700_000_000_000_000_000 + i)
        for i in range(stamps)])
    return raw, m.CameraFrame(camera="V", image=img, exposure_s=0.002, trace=trace,
                              offset_u=12, offset_v=300)


@pytest.mark.parametrize("shape", [(1, 1), (3, 5), (16, 17), (240, 256), (300, 300)])
def test_the_parts_around_the_pixels_are_the_catalogue_encoding(shape) -> None:
    raw, msg = frame(shape)
    prefix, suffix, encoding = frame_parts(msg)
    payload, enc = m.encode(msg)
    assert prefix + bytes(raw) + suffix == payload and encoding == enc


def test_the_encoder_refuses_what_the_catalogue_refuses() -> None:
    _, msg = frame((4, 4))
    with pytest.raises(m.MessageError, match="exposure_s"):
        frame_parts(m.CameraFrame(camera="V", image=msg.image, exposure_s=-1.0,
                                  trace=msg.trace))
    with pytest.raises(m.MessageError, match="image"):
        frame_parts(m.CameraFrame(camera="V", image=np.zeros((4, 4), np.uint16),
                                  exposure_s=0.0, trace=msg.trace))


@pytest.mark.parametrize("shape", [(1, 1), (240, 256), (512, 640)])
def test_the_zero_copy_decoder_gives_the_catalogue_message(shape) -> None:
    _, msg = frame(shape, stamps=5)
    payload, enc = m.encode(msg)
    got, ref = decode_frame(payload, enc), m.decode(payload, enc, m.CameraFrame)
    assert got.image.shape == ref.image.shape and np.array_equal(got.image, ref.image)
    assert got.image.base is not None  # a view of the payload, not a copy
    for name in ("camera", "exposure_s", "trace", "offset_u", "offset_v"):
        assert getattr(got, name) == getattr(ref, name)


def test_the_zero_copy_decoder_refuses_with_the_catalogues_words() -> None:
    _, msg = frame((6, 8))
    payload, enc = m.encode(msg)
    wire = msgpack.unpackb(payload)
    bad_shape = {**wire, "image": {**wire["image"], "shape": [5, 8]}}
    extra = {**wire, "extra": 1}
    bad_image = {**wire, "image": {**wire["image"], "more": 1}}
    no_camera = {k: v for k, v in wire.items() if k != "camera"}
    for bad in (payload[:-2], payload[:40], msgpack.packb(bad_shape), msgpack.packb(extra),
                msgpack.packb(bad_image), msgpack.packb(no_camera), b"\xc1", b""):
        with pytest.raises(m.MessageError) as ref:
            m.decode(bad, enc, m.CameraFrame)
        with pytest.raises(m.MessageError) as got:
            decode_frame(bad, enc)
        assert str(got.value) == str(ref.value)
    with pytest.raises(m.MessageError, match="where CameraFrame"):
        decode_frame(payload, m.Detection.ENCODING)
