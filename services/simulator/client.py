"""Client side of the simulator's queryables, for tests, benchmarks and tools (trials,
calibration): reset, drop, truth and the hydrophone, over an open Zenoh session.

Errors (a refused parameter, a missing simulator) raise :class:`SimulatorError` with the
simulator's own message.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import zenoh

from common import messages as m
from common.keys import Keys, Topic
from common.zsession import get_replies
from services.simulator.service import SERVICE, TOPIC_DROP, TOPIC_HYDROPHONE, TOPIC_RESET


class SimulatorError(RuntimeError):
    """The simulator refused a query, or did not answer."""


class SimulatorClient:
    """Ask the simulator of rig ``keys`` to reset, drop a particle, tell the truth, or move
    and read the hydrophone."""

    def __init__(self, session: zenoh.Session, keys: Keys, timeout_s: float = 5.0) -> None:
        self.session = session
        self.keys = keys
        self.timeout_s = timeout_s

    def _get(self, topic: str, params: dict[str, str], expected: type) -> Any:
        key = self.keys.topic(SERVICE, topic)
        selector = zenoh.Selector(key, params) if params else key
        for reply in get_replies(self.session, selector, self.timeout_s):
            if reply.ok is not None:
                return m.decode(reply.ok.payload.to_bytes(), reply.ok.encoding, expected)
            why = reply.err.payload.to_bytes().decode(errors="replace")
            raise SimulatorError(f"{key}: {why}")
        raise SimulatorError(f"{key}: no reply within {self.timeout_s} s (is the simulator up?)")

    def reset(self, seed: int | None = None) -> m.SimTruth:
        """New episode without a particle (re-seeded with ``seed`` when given)."""
        return self._get(TOPIC_RESET, {} if seed is None else {"seed": str(int(seed))},
                         m.SimTruth)

    def drop(
        self,
        position_m: Sequence[float] | None = None,
        velocity_m_s: Sequence[float] | None = None,
    ) -> m.SimTruth:
        """Release the particle at a given state (m, m/s), or from the scenario's ranges."""
        params: dict[str, str] = {}
        if position_m is not None:
            params.update({n: repr(float(v)) for n, v in zip("xyz", position_m, strict=True)})
        if velocity_m_s is not None:
            params.update(
                {n: repr(float(v)) for n, v in zip(("vx", "vy", "vz"), velocity_m_s, strict=True)}
            )
        return self._get(TOPIC_DROP, params, m.SimTruth)

    def truth(self) -> m.SimTruth:
        """The present ground truth."""
        return self._get(Topic.TRUTH, {}, m.SimTruth)

    def hydrophone(
        self, stage_m: Sequence[float] | None = None, remove: bool = False
    ) -> m.HydrophoneReading:
        """Move the stage (stage coordinates, m) and read; ``remove`` takes the needle out."""
        params: dict[str, str] = {}
        if stage_m is not None:
            params.update({n: repr(float(v)) for n, v in zip("xyz", stage_m, strict=True)})
        if remove:
            params["remove"] = "1"
        return self._get(TOPIC_HYDROPHONE, params, m.HydrophoneReading)
