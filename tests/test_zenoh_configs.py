"""Every Zenoh config the project ships has multicast scouting off and loopback endpoints
(except the multi-host deploy configs, which must still not multicast)."""

from __future__ import annotations

from pathlib import Path

import json5
import pytest

from common.keys import Keys
from common.zsession import ZenohConfigError, make_config, read_config

REPO = Path(__file__).resolve().parent.parent
SHIPPED = sorted(p for p in REPO.rglob("*.json5") if ".venv" not in p.parts)


def test_configs_are_shipped() -> None:
    assert any(p.name == "peer.json5" for p in SHIPPED)
    assert any(p.name == "router.json5" for p in SHIPPED)


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(REPO)))
def test_multicast_scouting_is_off(path: Path) -> None:
    data = json5.loads(path.read_text())
    assert data["scouting"]["multicast"]["enabled"] is False
    read_config(path)  # the factory accepts it
    make_config(path)  # and Zenoh parses it


@pytest.mark.parametrize("name", ["peer.json5", "router.json5"])
def test_loopback_configs_use_loopback_tcp(name: str) -> None:
    data = json5.loads((REPO / "deploy" / "zenoh" / name).read_text())
    endpoints = data.get("listen", {}).get("endpoints", []) + data.get("connect", {}).get(
        "endpoints", [])
    assert endpoints and all(e.startswith("tcp/127.0.0.1:") for e in endpoints)


def test_factory_refuses_multicast(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } } }')
    with pytest.raises(ZenohConfigError, match=r"scouting\.multicast\.enabled' = True"):
        make_config(bad)


def test_factory_switches_multicast_off_when_absent(tmp_path: Path) -> None:
    cfg = tmp_path / "plain.json5"
    cfg.write_text('{ mode: "peer" }')
    conf = make_config(cfg)
    assert json5.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_keys() -> None:
    k = Keys("sim")
    assert k.topic("camera", "detection", "H") == "acoustrap/sim/camera/H/detection"
    assert k.topic("hologram", "phases") == "acoustrap/sim/hologram/phases"
    assert k.alive("camera", "V") == "acoustrap/sim/alive/camera/V"
    assert k.status("timing") == "acoustrap/sim/timing/main/status"
    assert Keys.parse_alive("acoustrap/sim/alive/camera/H") == ("sim", "camera", "H")
    with pytest.raises(ValueError, match="instance"):
        k.topic("camera", "detection", "H/x")
    with pytest.raises(ValueError, match="rig"):
        Keys("a*b")
