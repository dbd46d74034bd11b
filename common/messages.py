"""The message catalogue: every message the loop exchanges, its encoder and its validating
decoder (ARCHITECTURE §4).

Wire format: a msgpack map of field name to value; numpy arrays travel as a map
``{"dtype": "<f8", "shape": [3], "data": <raw bytes>}``; nested messages as maps. The Zenoh
encoding names schema and version: ``application/msgpack;Detection/1``.

Every field carries a spec (type, range, shape). :func:`decode` refuses wrong types, wrong
shapes, NaN/inf and out-of-range values, unknown or missing fields, and any msgpack garbage,
always with :class:`MessageError` and a message that names the field and the value.
:func:`encode` applies the same checks, so nothing invalid is ever sent.

Messages descending from a camera trigger carry a :class:`Trace` (trigger id, capture time,
one :class:`Stamp` per stage) so any sample can be traced back to its frames (§4, §5).
Units are SI; timestamps are integer nanoseconds (``time.time_ns()`` of the stamping host
unless a field says otherwise).
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import MISSING, dataclass, field, fields, replace
from typing import Any

import msgpack
import numpy as np

ENCODING_PREFIX = "application/msgpack;"
# The Zenoh encoding of a put that names none (zenoh-cli's put, for one): the payload is then
# decoded as the single schema the receiver expects on that key, and validated the same way.
UNNAMED_ENCODING = "zenoh/bytes"
MAX_PAYLOAD = 64 * 1024 * 1024  # bytes: refuse anything larger before parsing
I64_MAX = 2**63 - 1


class MessageError(ValueError):
    """A payload could not be decoded or a message failed validation. Names field and value."""


# ---------------------------------------------------------------------------------------
# Field specs


def _short(value: Any) -> str:
    """A bounded repr of a bad value for error messages."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


class Spec:
    """A field's type and constraints; ``check`` validates a python value and returns it
    normalised, ``to_wire``/``from_wire`` convert to and from msgpack primitives."""

    def check(self, value: Any, path: str) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def to_wire(self, value: Any) -> Any:
        return value

    def from_wire(self, value: Any, path: str) -> Any:
        return self.check(value, path)


@dataclass(frozen=True)
class Int(Spec):
    lo: int = -(2**63)
    hi: int = I64_MAX

    def check(self, value: Any, path: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise MessageError(f"field '{path}' = {_short(value)}: expected an integer")
        value = int(value)
        if not self.lo <= value <= self.hi:
            raise MessageError(f"field '{path}' = {value}: out of range [{self.lo}, {self.hi}]")
        return value


@dataclass(frozen=True)
class Float(Spec):
    lo: float = -math.inf
    hi: float = math.inf

    def check(self, value: Any, path: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
            raise MessageError(f"field '{path}' = {_short(value)}: expected a number")
        value = float(value)
        if not math.isfinite(value):
            raise MessageError(f"field '{path}' = {value}: must be finite")
        if not self.lo <= value <= self.hi:
            raise MessageError(f"field '{path}' = {value}: out of range [{self.lo}, {self.hi}]")
        return value


@dataclass(frozen=True)
class Bool(Spec):
    def check(self, value: Any, path: str) -> bool:
        if not isinstance(value, bool | np.bool_):
            raise MessageError(f"field '{path}' = {_short(value)}: expected true or false")
        return bool(value)


@dataclass(frozen=True)
class Str(Spec):
    choices: tuple[str, ...] = ()
    max_len: int = 4096

    def check(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise MessageError(f"field '{path}' = {_short(value)}: expected a string")
        if len(value) > self.max_len:
            raise MessageError(f"field '{path}': string longer than {self.max_len}")
        if self.choices and value not in self.choices:
            raise MessageError(
                f"field '{path}' = {value!r}: must be one of {', '.join(self.choices)}"
            )
        return value


@dataclass(frozen=True)
class Bytes(Spec):
    max_len: int = MAX_PAYLOAD

    def check(self, value: Any, path: str) -> bytes:
        if not isinstance(value, bytes | bytearray | memoryview):
            raise MessageError(f"field '{path}' = {_short(value)}: expected bytes")
        value = bytes(value)
        if len(value) > self.max_len:
            raise MessageError(f"field '{path}': {len(value)} bytes, more than {self.max_len}")
        return value


@dataclass(frozen=True)
class Opt(Spec):
    """``None`` or a value of ``inner``."""

    inner: Spec = field(default_factory=Float)

    def check(self, value: Any, path: str) -> Any:
        return None if value is None else self.inner.check(value, path)

    def to_wire(self, value: Any) -> Any:
        return None if value is None else self.inner.to_wire(value)

    def from_wire(self, value: Any, path: str) -> Any:
        return None if value is None else self.inner.from_wire(value, path)


@dataclass(frozen=True)
class Array(Spec):
    """A numpy array of one dtype; ``shape`` entries of -1 are free; ``ndim`` must match.

    Floating arrays must be finite; ``lo``/``hi`` bound every element when given.
    """

    dtype: str = "<f8"
    shape: tuple[int, ...] = (-1,)
    lo: float | None = None
    hi: float | None = None
    max_bytes: int = MAX_PAYLOAD

    def check(self, value: Any, path: str) -> np.ndarray:
        if not isinstance(value, np.ndarray):
            try:
                value = np.asarray(value, dtype=np.dtype(self.dtype))
            except (TypeError, ValueError) as exc:
                raise MessageError(f"field '{path}' = {_short(value)}: not an array") from exc
        want = np.dtype(self.dtype)
        if value.dtype != want:
            if value.dtype.kind == want.kind or (want.kind == "f" and value.dtype.kind in "iu"):
                value = value.astype(want)
            else:
                raise MessageError(
                    f"field '{path}': dtype {value.dtype} where {want} is expected"
                )
        self._check_shape(value.shape, path)
        if value.nbytes > self.max_bytes:
            raise MessageError(f"field '{path}': {value.nbytes} bytes, more than {self.max_bytes}")
        if want.kind == "f" and value.size and not np.isfinite(value).all():
            raise MessageError(f"field '{path}': contains NaN or inf")
        if self.lo is not None and value.size and value.min() < self.lo:
            raise MessageError(f"field '{path}': element {value.min()} below {self.lo}")
        if self.hi is not None and value.size and value.max() > self.hi:
            raise MessageError(f"field '{path}': element {value.max()} above {self.hi}")
        return value

    def _check_shape(self, shape: tuple[int, ...], path: str) -> None:
        if len(shape) != len(self.shape) or any(
            w not in (-1, s) for w, s in zip(self.shape, shape)
        ):
            want = tuple("*" if s == -1 else s for s in self.shape)
            raise MessageError(f"field '{path}': shape {tuple(shape)} where {want} is expected")

    def to_wire(self, value: np.ndarray) -> dict[str, Any]:
        arr = np.ascontiguousarray(value)
        return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.reshape(-1).data}

    def from_wire(self, value: Any, path: str) -> np.ndarray:
        if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
            raise MessageError(
                f"field '{path}' = {_short(value)}: expected an array map (dtype, shape, data)"
            )
        dtype_s, shape, data = value["dtype"], value["shape"], value["data"]
        if dtype_s != np.dtype(self.dtype).str:
            raise MessageError(f"field '{path}': dtype {dtype_s!r} where {self.dtype} is expected")
        if not isinstance(shape, list) or not all(
            isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31 for s in shape
        ):
            raise MessageError(f"field '{path}': bad shape {_short(shape)}")
        if not isinstance(data, bytes):
            raise MessageError(f"field '{path}': data is not bytes")
        self._check_shape(tuple(shape), path)
        itemsize = np.dtype(self.dtype).itemsize
        if math.prod(shape) * itemsize != len(data):
            raise MessageError(
                f"field '{path}': {len(data)} bytes do not fill shape {tuple(shape)} of {dtype_s}"
            )
        arr = np.frombuffer(data, dtype=np.dtype(self.dtype)).reshape(shape)
        return self.check(arr, path)


@dataclass(frozen=True)
class List(Spec):
    item: Spec = field(default_factory=Float)
    max_len: int = 1024

    def check(self, value: Any, path: str) -> list[Any]:
        if not isinstance(value, list | tuple):
            raise MessageError(f"field '{path}' = {_short(value)}: expected a list")
        if len(value) > self.max_len:
            raise MessageError(f"field '{path}': {len(value)} items, more than {self.max_len}")
        return [self.item.check(v, f"{path}[{i}]") for i, v in enumerate(value)]

    def to_wire(self, value: list[Any]) -> list[Any]:
        return [self.item.to_wire(v) for v in value]

    def from_wire(self, value: Any, path: str) -> list[Any]:
        if not isinstance(value, list):
            raise MessageError(f"field '{path}' = {_short(value)}: expected a list")
        if len(value) > self.max_len:
            raise MessageError(f"field '{path}': {len(value)} items, more than {self.max_len}")
        return [self.item.from_wire(v, f"{path}[{i}]") for i, v in enumerate(value)]


@dataclass(frozen=True)
class Map(Spec):
    """A map of string keys to values of one spec."""

    value: Spec = field(default_factory=Float)
    max_len: int = 1024

    def check(self, value: Any, path: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise MessageError(f"field '{path}' = {_short(value)}: expected a map")
        if len(value) > self.max_len:
            raise MessageError(f"field '{path}': {len(value)} entries, more than {self.max_len}")
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise MessageError(f"field '{path}': key {_short(k)} is not a string")
            out[k] = self.value.check(v, f"{path}.{k}")
        return out

    def to_wire(self, value: dict[str, Any]) -> dict[str, Any]:
        return {k: self.value.to_wire(v) for k, v in value.items()}

    def from_wire(self, value: Any, path: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise MessageError(f"field '{path}' = {_short(value)}: expected a map")
        if len(value) > self.max_len:
            raise MessageError(f"field '{path}': {len(value)} entries, more than {self.max_len}")
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise MessageError(f"field '{path}': key {_short(k)} is not a string")
            out[k] = self.value.from_wire(v, f"{path}.{k}")
        return out


@dataclass(frozen=True)
class Json(Spec):
    """Free-form detail (status details): None, bool, finite numbers, strings, lists and
    string-keyed maps, nested at most ``depth`` levels."""

    depth: int = 6

    def check(self, value: Any, path: str, level: int = 0) -> Any:
        if level > self.depth:
            raise MessageError(f"field '{path}': nested deeper than {self.depth}")
        if value is None or isinstance(value, bool | str):
            return value
        if isinstance(value, int | np.integer):
            return Int().check(value, path)
        if isinstance(value, float | np.floating):
            return Float().check(value, path)
        if isinstance(value, list | tuple):
            return [self.check(v, f"{path}[{i}]", level + 1) for i, v in enumerate(value)]
        if isinstance(value, dict):
            out = {}
            for k, v in value.items():
                if not isinstance(k, str):
                    raise MessageError(f"field '{path}': key {_short(k)} is not a string")
                out[k] = self.check(v, f"{path}.{k}", level + 1)
            return out
        raise MessageError(f"field '{path}' = {_short(value)}: not a JSON-like value")


@dataclass(frozen=True)
class Nested(Spec):
    """A nested message of class ``cls`` (a catalogue dataclass)."""

    cls: type = object

    def check(self, value: Any, path: str) -> Any:
        if not isinstance(value, self.cls):
            raise MessageError(f"field '{path}' = {_short(value)}: expected {self.cls.__name__}")
        _validate(value, path + ".")
        return value

    def to_wire(self, value: Any) -> dict[str, Any]:
        return _to_wire(value)

    def from_wire(self, value: Any, path: str) -> Any:
        return _from_wire(self.cls, value, path + ".")


def f(spec: Spec, default: Any = MISSING) -> Any:
    """Declare a message field with its spec (and default, copied per instance if mutable)."""
    meta = {"spec": spec}
    if isinstance(default, list | dict):
        template = default
        return field(default_factory=lambda: type(template)(template), metadata=meta)
    if isinstance(default, np.ndarray):
        template_a = default
        return field(default_factory=template_a.copy, metadata=meta)
    if default is MISSING:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def _validate(msg: Any, prefix: str = "") -> None:
    for fl in fields(msg):
        spec: Spec = fl.metadata["spec"]
        object.__setattr__(msg, fl.name, spec.check(getattr(msg, fl.name), prefix + fl.name))


def _to_wire(msg: Any) -> dict[str, Any]:
    return {fl.name: fl.metadata["spec"].to_wire(getattr(msg, fl.name)) for fl in fields(msg)}


def _from_wire(cls: type, data: Any, prefix: str = "") -> Any:
    if not isinstance(data, dict):
        raise MessageError(f"{prefix or cls.__name__}: expected a map, got {_short(data)}")
    known = {fl.name: fl for fl in fields(cls)}
    for key in data:
        if key not in known:
            raise MessageError(f"{cls.__name__}: unknown field '{prefix}{_short(key)}'")
    kwargs = {}
    for name, fl in known.items():
        if name not in data:
            if fl.default is MISSING and fl.default_factory is MISSING:
                raise MessageError(f"{cls.__name__}: missing field '{prefix}{name}'")
            continue
        kwargs[name] = fl.metadata["spec"].from_wire(data[name], prefix + name)
    return cls(**kwargs)


# ---------------------------------------------------------------------------------------
# The catalogue

_CATALOGUE: dict[str, type] = {}
HOST = socket.gethostname()


def message(schema: str, version: int):
    """Class decorator: register a dataclass as catalogue message ``schema/version``."""

    def wrap(cls: type) -> type:
        cls = dataclass(cls, kw_only=True)
        cls.SCHEMA = schema
        cls.VERSION = version
        cls.ENCODING = f"{ENCODING_PREFIX}{schema}/{version}"
        _CATALOGUE[schema] = cls
        return cls

    return wrap


def _nested(cls: type) -> type:
    """Decorator for dataclasses only used inside messages (no schema of their own)."""
    return dataclass(cls, kw_only=True)


T_NS = Int(0, I64_MAX)
CAMERA = Str(choices=("H", "V"))
TRAP_KINDS = ("focus", "octahedron", "octahedron-paper", "vortex", "twin", "ib", "off")
POSITION = Array("<f8", (3,), lo=-1.0, hi=1.0)  # metres in {C_T}; the tank is < 0.2 m
VELOCITY = Array("<f8", (3,), lo=-10.0, hi=10.0)  # m/s


@_nested
class Stamp:
    """One stage's mark: stage name, the host that stamped, its wall-clock time (ns)."""

    stage: str = f(Str(max_len=64))
    host: str = f(Str(max_len=128))
    t_ns: int = f(T_NS)


@_nested
class Trace:
    """The trigger a message descends from and the stamps each stage added (ARCHITECTURE §4)."""

    trigger_id: int = f(Int(0, I64_MAX))
    capture_ns: int = f(T_NS)
    stamps: list = f(List(Nested(Stamp), max_len=64), [])

    def stamped(self, stage: str, t_ns: int | None = None, host: str | None = None) -> Trace:
        """A copy with one more stamp (now, on this host, unless given)."""
        stamp = Stamp(stage=stage, host=host or HOST, t_ns=time.time_ns() if t_ns is None else t_ns)
        return replace(self, stamps=[*self.stamps, stamp])

    def stamp_of(self, stage: str) -> Stamp | None:
        """The last stamp of ``stage``, or None."""
        for s in reversed(self.stamps):
            if s.stage == stage:
                return s
        return None


@message("CameraFrame", 1)
class CameraFrame:
    """A mono8 image from one camera (simulator or driver): the whole sensor or a region of
    interest whose first pixel is sensor pixel (``offset_u``, ``offset_v``), so ``image[v,
    u]`` is sensor pixel (u + offset_u, v + offset_v). The trace's stamps say when the
    camera exposed, read out and transferred it (``exposure_start``, ``exposure_end``,
    ``readout_end``, ``transfer_end``, docs/timing.md); the offsets are 0 on old senders."""

    camera: str = f(CAMERA)
    image: np.ndarray = f(Array("|u1", (-1, -1)))
    exposure_s: float = f(Float(0.0, 10.0))
    trace: Trace = f(Nested(Trace))
    offset_u: int = f(Int(0, 100_000), 0)
    offset_v: int = f(Int(0, 100_000), 0)


@message("RoiRequest", 1)
class RoiRequest:
    """A camera service asks its camera for a region of interest: ``width`` × ``height``
    px from sensor pixel (``offset_u``, ``offset_v``); width = height = 0 asks for the full
    sensor. ``frame_rate_hz`` caps the trigger rate (0: as fast as the sensor then allows).
    ``seq`` counts the requests of one sender (latest wins); ``t_ns`` when it was sent."""

    camera: str = f(CAMERA)
    offset_u: int = f(Int(0, 100_000), 0)
    offset_v: int = f(Int(0, 100_000), 0)
    width: int = f(Int(0, 100_000), 0)
    height: int = f(Int(0, 100_000), 0)
    frame_rate_hz: float = f(Float(0.0, 100_000.0), 0.0)
    seq: int = f(Int(0, I64_MAX), 0)
    t_ns: int = f(T_NS, 0)

    @property
    def full(self) -> bool:
        """True when this asks for the whole sensor."""
        return self.width == 0 or self.height == 0


@message("Detection", 1)
class Detection:
    """The particle's image feature in one frame, or an explicit miss (found=False, u=v=None).

    (u, v) = (column, row), pixel centres at integers (ARCHITECTURE §2). ``roi`` is the search
    region [u0, v0, u1, v1] (px, half-open). ``t_dip_ns`` is capture → publication (§5),
    measured on the camera host against the trace's ``capture_ns`` (the capturing host's wall
    clock: the simulator's, or a camera driver's timestamp mapped to this host's clock)."""

    camera: str = f(CAMERA)
    found: bool = f(Bool())
    u: float | None = f(Opt(Float(-1e5, 1e5)), None)
    v: float | None = f(Opt(Float(-1e5, 1e5)), None)
    diameter_px: float = f(Float(0.0, 1e5), 0.0)
    confidence: float = f(Float(0.0, 1.0), 0.0)
    roi: list = f(List(Int(-(10**6), 10**6), max_len=4), [])
    mode: str = f(Str(max_len=32), "")
    t_dip_ns: int = f(Int(0, 60 * 10**9), 0)
    trace: Trace = f(Nested(Trace))


@message("Preview", 1)
class Preview:
    """A low-rate JPEG of one camera with the detection overlay drawn in."""

    camera: str = f(CAMERA)
    jpeg: bytes = f(Bytes(max_len=8 * 1024 * 1024))
    width: int = f(Int(1, 100_000))
    height: int = f(Int(1, 100_000))
    trigger_id: int = f(Int(0, I64_MAX))


@message("ParticleState", 1)
class ParticleState:
    """The particle's estimated state in {C_T} at capture time ``t_ns`` of its trigger.

    ``covariance`` is over [x, y, z, vx, vy, vz] (m², m²/s², ...). ``known_axes`` says which
    position axes the cameras that saw it can determine ("HV" both; one camera: two axes)."""

    position_m: np.ndarray = f(POSITION)
    velocity_m_s: np.ndarray = f(VELOCITY)
    covariance: np.ndarray = f(Array("<f8", (6, 6), lo=-1e3, hi=1e3))
    known_axes: list = f(List(Bool(), max_len=3), [True, True, True])
    cameras: str = f(Str(choices=("HV", "H", "V")), "HV")
    method: str = f(Str(max_len=32), "kalman")
    held: bool = f(Bool(), False)
    t_ns: int = f(T_NS, 0)
    trace: Trace = f(Nested(Trace))


@message("Prediction", 1)
class Prediction:
    """Where the particle will be at ``at_ns`` (= capture + t_dip + t_trans, §5)."""

    position_m: np.ndarray = f(POSITION)
    velocity_m_s: np.ndarray = f(VELOCITY)
    covariance: np.ndarray = f(Array("<f8", (3, 3), lo=-1e3, hi=1e3))
    at_ns: int = f(T_NS)
    horizon_s: float = f(Float(0.0, 10.0))
    method: str = f(Str(max_len=32), "kalman")
    trace: Trace = f(Nested(Trace))


@message("TrapCommand", 1)
class TrapCommand:
    """Place a trap of ``kind`` at ``position_m`` ({C_T}); ``off`` switches the array off."""

    trap_id: int = f(Int(0, I64_MAX))
    kind: str = f(Str(choices=TRAP_KINDS))
    position_m: np.ndarray = f(POSITION)
    # trap parameters (numbers, strings, lists such as ib foci_m); the hologram service
    # validates them per trap kind
    params: dict = f(Map(Json(depth=3), max_len=64), {})
    trace: Trace | None = f(Opt(Nested(Trace)), None)


@message("Hologram", 1)
class Hologram:
    """A phase-only hologram: ``levels[iy, ix]`` with phase = 2π level / 2**bits."""

    trap_id: int = f(Int(0, I64_MAX))
    kind: str = f(Str(choices=TRAP_KINDS))
    position_m: np.ndarray = f(POSITION)
    levels: np.ndarray = f(Array("<u2", (-1, -1), lo=0, hi=65535, max_bytes=2**20))
    bits: int = f(Int(1, 16))
    enabled: bool = f(Bool())
    trace: Trace | None = f(Opt(Nested(Trace)), None)


@message("ArrayState", 1)
class ArrayState:
    """What the FPGA boards drive after a commit (published by the boards / their emulator)."""

    trap_id: int = f(Int(0, I64_MAX))
    levels: np.ndarray = f(Array("<u2", (-1, -1), lo=0, hi=65535, max_bytes=2**20))
    bits: int = f(Int(1, 16))
    enabled: bool = f(Bool())
    commit_ns: int = f(T_NS)
    checksum: int = f(Int(0, 2**32 - 1), 0)


@message("Applied", 1)
class Applied:
    """The gateway's report that a hologram was committed on every board (or why not)."""

    trap_id: int = f(Int(0, I64_MAX))
    ok: bool = f(Bool())
    enabled: bool = f(Bool())
    t_tx_start_ns: int = f(T_NS)
    t_commit_ns: int = f(T_NS)
    board_acks_ns: dict = f(Map(T_NS, max_len=4096), {})
    frames: int = f(Int(0, 10**7), 0)
    payload_bytes: int = f(Int(0, 10**9), 0)
    retries: int = f(Int(0, 10**6), 0)
    error: str = f(Str(), "")
    trace: Trace | None = f(Opt(Nested(Trace)), None)


@message("Sending", 1)
class Sending:
    """The gateway's report that a hologram's transfer began: BEGIN and the first chunks are on
    the bus, so the gateway's one-place slot is free again and a hologram sent now goes on the
    wire right after this one commits, not dropped (latest wins only among waiting ones). A
    carry commands its next step on it, overlapping the step's turn-around with the wire
    (docs/results.md, "The next step while the last is on the wire")."""

    trap_id: int = f(Int(0, I64_MAX))
    t_tx_start_ns: int = f(T_NS)  # wall clock: when BEGIN was handed to the bus


@_nested
class LatencyStat:
    """Running statistics of one latency: median, 90th percentile and sample count (s)."""

    median_s: float = f(Float(0.0, 3600.0))
    p90_s: float = f(Float(0.0, 3600.0))
    count: int = f(Int(0, I64_MAX))
    source: str = f(Str(choices=("measured", "default")))


@message("TimingEstimate", 1)
class TimingEstimate:
    """t_dip, t_trans and frame-to-field latency over a sliding window (ARCHITECTURE §5).

    With no samples yet, the configured defaults are published with source="default"."""

    t_dip: LatencyStat = f(Nested(LatencyStat))
    t_trans: LatencyStat = f(Nested(LatencyStat))
    frame_to_field: LatencyStat = f(Nested(LatencyStat))
    defaults_used: bool = f(Bool())
    window_s: float = f(Float(0.0, 1e6))
    clock_offsets_ns: dict = f(Map(Int(-(10**15), 10**15)), {})
    t_ns: int = f(T_NS, 0)


@message("Calibration", 1)
class Calibration:
    """An eye-to-hand calibration (Eq. 1, 2 and optionally a projective model per camera).

    ``jacobian_px_per_m`` rows [uH, vH, uV, vV]; ``reference_uv_px`` is [uH, vH, uV, vV]."""

    rig: str = f(Str(max_len=64))
    model: str = f(Str(choices=("jacobian", "projective")))
    format_version: int = f(Int(1, 1000))
    created: str = f(Str(max_len=64))
    jacobian_px_per_m: np.ndarray = f(Array("<f8", (4, 3)))
    reference_xyz_m: np.ndarray = f(POSITION)
    reference_uv_px: np.ndarray = f(Array("<f8", (4,)))
    projection_h: np.ndarray | None = f(Opt(Array("<f8", (3, 4))), None)
    projection_v: np.ndarray | None = f(Opt(Array("<f8", (3, 4))), None)
    residual_rms_px: float = f(Float(0.0, 1e6), 0.0)
    holdout_rms_m: float = f(Float(0.0, 1.0), 0.0)
    n_points: int = f(Int(0, 10**6), 0)


@message("Status", 1)
class Status:
    """A process's answer to a status query (ARCHITECTURE §4)."""

    service: str = f(Str(max_len=64))
    instance: str = f(Str(max_len=64))
    host: str = f(Str(max_len=128))
    state: str = f(Str(max_len=64))
    uptime_s: float = f(Float(0.0, 1e10))
    version: str = f(Str(max_len=64))
    pid: int = f(Int(0, 2**31), 0)
    counters: dict = f(Map(Int(0, I64_MAX), max_len=256), {})
    last_error: str = f(Str(), "")
    details: Any = f(Json(), None)


@message("SimTruth", 1)
class SimTruth:
    """The simulator's ground truth (for tests, benchmarks and the visualiser only)."""

    t_ns: int = f(T_NS)
    sim_time_s: float = f(Float(0.0, 1e9))
    episode: int = f(Int(0, I64_MAX))
    present: bool = f(Bool())
    position_m: np.ndarray = f(POSITION)
    velocity_m_s: np.ndarray = f(VELOCITY)
    diameter_m: float = f(Float(0.0, 0.01))
    material: str = f(Str(max_len=32))
    trigger_id: int = f(Int(0, I64_MAX), 0)
    array_trap_id: int = f(Int(0, I64_MAX), 0)
    array_enabled: bool = f(Bool(), False)
    real_time_factor: float = f(Float(0.0, 1e6), 0.0)


@message("HydrophoneReading", 1)
class HydrophoneReading:
    """The hydrophone stage's answer: where the needle tip is (stage coordinates, m), the
    pressure amplitude it reads there (Pa), and whether the needle is in the tank."""

    stage_m: np.ndarray = f(POSITION)
    pressure_pa: float = f(Float(0.0, 1e8))
    installed: bool = f(Bool())
    t_ns: int = f(T_NS)


@message("ControllerCommand", 1)
class ControllerCommand:
    """An operator's command to the trapping controller (Fig. 9).

    ``arm`` (material, strategy, params), ``disarm``, ``reset``; ``off``: the array off now,
    accepted in any state; ``trap``: a manual trap of ``kind`` at ``position_m`` (m, {C_T});
    ``move``: carry the held particle to ``position_m``, through ``waypoints_m`` (N × 3, m,
    in order) when given, at the controller's speed limit (``params.speed_m_s`` may lower it).
    The controller answers a command sent as a query on the same key with the resulting
    ControllerState, or an error reply with its reason for refusing it."""

    action: str = f(Str(choices=("arm", "disarm", "reset", "off", "trap", "move")))
    material: str = f(Str(choices=("", "positive", "negative")), "")
    strategy: str = f(Str(max_len=32), "")
    params: dict = f(Map(Float(), max_len=64), {})
    kind: str = f(Str(choices=("", *TRAP_KINDS)), "")  # trap: the trap kind
    position_m: np.ndarray | None = f(Opt(POSITION), None)  # trap, move: target (m, {C_T})
    waypoints_m: np.ndarray | None = f(  # move: points to pass before position_m (m)
        Opt(Array("<f8", (-1, 3), lo=-1.0, hi=1.0, max_bytes=64 * 24)), None)


@message("ControllerState", 1)
class ControllerState:
    """The controller's state and the reason for the last transition."""

    state: str = f(Str(max_len=32))
    previous: str = f(Str(max_len=32))
    reason: str = f(Str())
    material: str = f(Str(max_len=32), "")
    strategy: str = f(Str(max_len=32), "")
    trap_id: int = f(Int(0, I64_MAX), 0)
    attempts: int = f(Int(0, 10**6), 0)
    t_ns: int = f(T_NS, 0)
    # where the controller means the particle to rest (m, {C_T}): the trap's commanded point,
    # or, when it learns the rest offset, that point while the trap centre is moved off it
    target_m: np.ndarray | None = f(Opt(POSITION), None)
    # what is missing while the controller goes on (e.g. "locator gone since 05:40:01.2 UTC;
    # camera V not in the locator's states since ..."); empty when nothing is
    degraded: str = f(Str(), "")


@message("Heartbeat", 1)
class Heartbeat:
    """A liveness beat the controller sends to the gateway's watchdog."""

    service: str = f(Str(max_len=64))
    seq: int = f(Int(0, I64_MAX))
    t_ns: int = f(T_NS)


@message("ClockReply", 1)
class ClockReply:
    """Answer to a clock probe: the replying host and its wall clock when it answered."""

    host: str = f(Str(max_len=128))
    t_ns: int = f(T_NS)


# ---------------------------------------------------------------------------------------
# Codec


def catalogue() -> dict[str, type]:
    """Schema name → message class, for tools that decode anything (recorder, zenoh-cli)."""
    return dict(_CATALOGUE)


def encode(msg: Any) -> tuple[bytes, str]:
    """Validate and pack a catalogue message; returns (payload, Zenoh encoding string)."""
    schema = getattr(type(msg), "SCHEMA", None)
    if schema not in _CATALOGUE:
        raise MessageError(f"{type(msg).__name__} is not a catalogue message")
    _validate(msg)
    return msgpack.packb(_to_wire(msg), use_bin_type=True), type(msg).ENCODING


def parse_encoding(encoding: Any) -> tuple[str, int]:
    """``application/msgpack;Detection/1`` → ("Detection", 1)."""
    text = str(encoding) if encoding is not None else ""
    if not text.startswith(ENCODING_PREFIX):
        raise MessageError(f"encoding {text!r}: expected {ENCODING_PREFIX}<Schema>/<version>")
    name, _, ver = text[len(ENCODING_PREFIX) :].partition("/")
    if name not in _CATALOGUE:
        raise MessageError(f"encoding {text!r}: unknown schema {name!r}")
    if not ver.isdigit() or int(ver) != _CATALOGUE[name].VERSION:
        raise MessageError(
            f"encoding {text!r}: version {ver!r} where {_CATALOGUE[name].VERSION} is expected"
        )
    return name, int(ver)


def decode(payload: Any, encoding: Any = None, expected: type | tuple[type, ...] | None = None):
    """Decode and validate one payload. ``encoding`` (the Zenoh encoding string) picks the
    schema; without it (or with Zenoh's default, :data:`UNNAMED_ENCODING`) ``expected`` must
    be a single class. Raises :class:`MessageError` only."""
    try:
        data_bytes = payload if isinstance(payload, bytes) else bytes(payload)
    except Exception as exc:  # zenoh ZBytes and friends convert; anything else is refused
        raise MessageError(f"payload of type {type(payload).__name__} is not bytes") from exc
    if len(data_bytes) > MAX_PAYLOAD:
        raise MessageError(f"payload of {len(data_bytes)} bytes exceeds {MAX_PAYLOAD}")
    if encoding is not None and str(encoding) not in ("", UNNAMED_ENCODING):
        name, _ = parse_encoding(encoding)
        cls = _CATALOGUE[name]
    elif isinstance(expected, type):
        cls = expected
    else:
        raise MessageError("no encoding given and no single expected type")
    if expected is not None:
        allowed = expected if isinstance(expected, tuple) else (expected,)
        if cls not in allowed:
            names = ", ".join(c.__name__ for c in allowed)
            raise MessageError(f"got {cls.SCHEMA} where {names} is expected")
    try:
        raw = msgpack.unpackb(data_bytes, raw=False, use_list=True, strict_map_key=True)
    except Exception as exc:
        why = f"{type(exc).__name__}: {exc}"
        raise MessageError(f"{cls.SCHEMA}: not valid msgpack ({why})") from exc
    try:
        return _from_wire(cls, raw)
    except MessageError:
        raise
    except Exception as exc:  # a validation path we did not anticipate: still one error type
        raise MessageError(f"{cls.SCHEMA}: malformed ({type(exc).__name__}: {exc})") from exc


def to_plain(msg: Any) -> Any:
    """A JSON-friendly view of a message (arrays as lists, bytes summarised) for people."""
    if hasattr(msg, "__dataclass_fields__"):
        return {fl.name: to_plain(getattr(msg, fl.name)) for fl in fields(msg)}
    if isinstance(msg, np.ndarray):
        if msg.size > 64:
            return {"dtype": msg.dtype.str, "shape": list(msg.shape)}
        return msg.tolist()
    if isinstance(msg, bytes):
        return f"<{len(msg)} bytes>"
    if isinstance(msg, dict):
        return {k: to_plain(v) for k, v in msg.items()}
    if isinstance(msg, list):
        return [to_plain(v) for v in msg]
    return msg

