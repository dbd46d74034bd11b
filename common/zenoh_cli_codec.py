"""zenoh-cli codecs for acoustrap's msgpack messages (``--decoder acoustrap``,
``--encoder acoustrap``).

zenoh-cli hands a decoder only the key and the payload bytes (not the Zenoh encoding), so the
schema is recognised from the msgpack map's field names: the catalogue class whose fields
match is used to decode and validate it. The result is one line of JSON prefixed with the
schema, arrays summarised when large. Anything else is shown as plain msgpack → JSON, or as a
clear note when it is not msgpack at all. Registered through the
``zenoh_cli.codecs.decoders`` entry point in pyproject.toml.

The encoder (``zenoh_cli.codecs.encoders``) turns the JSON of ``-v`` into a validated message
whose schema is chosen from the key (:func:`schema_for_key`): ``zenoh put -k
acoustrap/<rig>/controller/command --encoder acoustrap -v '{"action": "arm", "material":
"positive"}'``. Values are in SI as in the messages (``position_m`` in metres), arrays as JSON
lists, nested messages as objects; fields left out take their defaults. A bad value stops the
put with the codec's error naming the field and the value. zenoh-cli's encoder hook returns
bytes only, so its put names no Zenoh encoding: receivers decode such a payload as the one
schema they expect on that key (``messages.UNNAMED_ENCODING``), with the same validation.
"""

from __future__ import annotations

import json
from dataclasses import MISSING, fields
from typing import Any

import msgpack

from common import messages as m
from common.keys import PREFIX, Topic


def _match_schema(raw: Any) -> type | None:
    if not isinstance(raw, dict):
        return None
    keys = set(raw)
    for cls in m.catalogue().values():
        names = {f.name for f in fields(cls)}
        required = {
            f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING
        }
        if keys <= names and required <= keys:
            return cls
    return None


def _plain(value: Any) -> Any:
    if isinstance(value, bytes):
        return f"<{len(value)} bytes>"
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


# (service, topic) → schema, after the topics of common.keys.Topic; status and clock replies
# under any service.
_KEY_SCHEMAS: dict[tuple[str, str], str] = {
    ("simulator", Topic.FRAME): "CameraFrame", ("camera", Topic.DETECTION): "Detection",
    ("camera", Topic.PREVIEW): "Preview", ("locator", Topic.STATE): "ParticleState",
    ("locator", Topic.PREDICTION): "Prediction", ("calibration", Topic.CALIBRATION): "Calibration",
    ("controller", Topic.TRAP): "TrapCommand", ("controller", Topic.COMMAND): "ControllerCommand",
    ("controller", Topic.STATE): "ControllerState", ("controller", Topic.HEARTBEAT): "Heartbeat",
    ("hologram", Topic.PHASES): "Hologram", ("gateway", Topic.APPLIED): "Applied",
    ("gateway", Topic.SENDING): "Sending",
    ("fpga", Topic.ARRAY): "ArrayState", ("timing", Topic.ESTIMATE): "TimingEstimate",
    ("simulator", Topic.TRUTH): "SimTruth",
}
_ANY_SERVICE = {"status": "Status", "clock": "ClockReply"}


class EncodeError(ValueError):
    """The JSON given to the encoder is not a valid message for its key."""


def schema_for_key(key: Any) -> type:
    """The message class published on ``key`` (``acoustrap/<rig>/<service>/[<inst>/]<topic>``);
    EncodeError when the key is not one of the rig's data keys."""
    parts = str(key).split("/")
    if len(parts) not in (4, 5) or parts[0] != PREFIX or any(c in str(key) for c in "*$?#"):
        raise EncodeError(f"key {str(key)!r}: expected {PREFIX}/<rig>/<service>/[<instance>/]"
                          "<topic> with no wildcards")
    service, topic = parts[2], parts[-1]
    name = _ANY_SERVICE.get(topic) or _KEY_SCHEMAS.get((service, topic))
    if name is None:
        raise EncodeError(f"key {str(key)!r}: no message schema is published on "
                          f"{service}/{topic}")
    return m.catalogue()[name]


def _from_json(cls: type, data: Any, prefix: str = "") -> Any:
    """A catalogue dataclass from JSON-like data (nested messages as objects)."""
    if not isinstance(data, dict):
        raise EncodeError(f"{prefix or cls.__name__}: expected a JSON object, got "
                          f"{json.dumps(data)[:80]}")
    known = {fl.name: fl for fl in fields(cls)}
    for name in data:
        if name not in known:
            raise EncodeError(f"{cls.__name__}: unknown field '{prefix}{name}' (fields: "
                              f"{', '.join(known)})")
    kwargs = {}
    for name, fl in known.items():
        if name not in data:
            if fl.default is MISSING and fl.default_factory is MISSING:
                raise EncodeError(f"{cls.__name__}: missing field '{prefix}{name}'")
            continue
        kwargs[name] = _value(fl.metadata["spec"], data[name], f"{prefix}{name}")
    return cls(**kwargs)


def _value(spec: m.Spec, value: Any, path: str) -> Any:
    if isinstance(spec, m.Opt):
        return None if value is None else _value(spec.inner, value, path)
    if isinstance(spec, m.Nested):
        return _from_json(spec.cls, value, path + ".")
    if isinstance(spec, m.List) and isinstance(value, list):
        return [_value(spec.item, v, f"{path}[{i}]") for i, v in enumerate(value)]
    return value  # arrays from lists and every check: m.encode validates


def encode_from_json(key: Any, value: str) -> bytes:
    """zenoh-cli encoder entry point: (key, JSON text) → validated msgpack payload of the
    key's schema. Raises EncodeError (a ValueError) naming the field and the bad value."""
    cls = schema_for_key(key)
    try:
        data = json.loads(value)
    except json.JSONDecodeError as exc:
        raise EncodeError(f"{cls.SCHEMA} for {key}: the value is not JSON ({exc})") from exc
    try:
        payload, _ = m.encode(_from_json(cls, data))
    except m.MessageError as exc:
        raise EncodeError(f"{cls.SCHEMA} for {key}: {exc}") from exc
    return payload


def decode_to_text(key: Any, payload: bytes) -> str:
    """zenoh-cli decoder entry point: (key, payload bytes) → one line of text."""
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return f"<not msgpack: {len(payload)} bytes>"
    cls = _match_schema(raw)
    if cls is not None:
        try:
            msg = m.decode(payload, cls.ENCODING, cls)
            return f"{cls.SCHEMA}/{cls.VERSION} " + json.dumps(m.to_plain(msg), sort_keys=True)
        except m.MessageError as exc:
            return f"<invalid {cls.SCHEMA}: {exc}>"
    return "msgpack " + json.dumps(_plain(raw), sort_keys=True, default=str)
