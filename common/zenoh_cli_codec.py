"""A zenoh-cli decoder for acoustrap's msgpack messages (``--decoder acoustrap``).

zenoh-cli hands a decoder only the key and the payload bytes (not the Zenoh encoding), so the
schema is recognised from the msgpack map's field names: the catalogue class whose fields
match is used to decode and validate it. The result is one line of JSON prefixed with the
schema, arrays summarised when large. Anything else is shown as plain msgpack → JSON, or as a
clear note when it is not msgpack at all. Registered through the
``zenoh_cli.codecs.decoders`` entry point in pyproject.toml.
"""

from __future__ import annotations

import json
from dataclasses import MISSING, fields
from typing import Any

import msgpack

from common import messages as m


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
