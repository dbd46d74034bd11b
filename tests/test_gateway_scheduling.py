"""The gateway's hand-over between the receiving thread and the CAN thread (services/gateway):
a transfer a receiving thread started is always finished, the newest waiting hologram wins,
and only one thread drives the sender at a time; and a restart's sync query does not hold up
the watchdog."""

from __future__ import annotations

import threading

from services.gateway.__main__ import _OFF, _Work


def make() -> tuple[_Work, list[int]]:
    drops: list[int] = []
    return _Work(on_drop=lambda: drops.append(1)), drops


def test_newest_pending_wins_and_the_replaced_one_is_counted() -> None:
    work, drops = make()
    work.put("a")
    work.put("b")
    assert work.take(0.0) == "b" and len(drops) == 1
    assert work.busy  # the CAN thread holds the sender until it releases it
    assert work.take(0.0) is None
    work.release()
    assert not work.busy


def test_a_receiving_thread_claims_only_an_idle_sender() -> None:
    work, drops = make()
    work.put(_OFF)
    assert work.claim_idle()  # idle: a newer hologram makes the pending switch-off obsolete
    assert work.busy and work.pending is None and len(drops) == 1
    assert not work.claim_idle()  # nobody else gets it meanwhile
    work.put("newer")  # arrives while the first burst goes out: waits
    work.hand_over(("transfer", "holo", 1))  # type: ignore[arg-type]
    # the started transfer comes first, even though a newer hologram waits
    assert work.take(0.0) == ("started", ("transfer", "holo", 1))
    assert work.take(0.0) is None  # the sender is still busy with it
    work.release()
    assert work.take(0.0) == "newer"


def test_a_started_transfer_is_never_replaced_and_wakes_the_can_thread() -> None:
    work, drops = make()
    assert work.claim_idle()
    got: list[object] = []
    t = threading.Thread(target=lambda: got.append(work.take(5.0)))
    t.start()
    work.hand_over(("transfer", "holo", 2))  # type: ignore[arg-type]
    t.join(5.0)
    assert got == [("started", ("transfer", "holo", 2))] and not drops


def test_on_the_link_clock_the_newest_hologram_that_had_arrived_is_taken() -> None:
    """The emulated bus tells the gateway late that a transfer ended: it then takes the
    newest hologram that had arrived by the link's clock (as a real gateway would have, when
    the bus freed), drops the older ones and keeps the newer ones waiting; none had: the
    oldest."""
    import time

    work, drops = make()
    wall0 = time.time_ns()
    mono0 = time.monotonic_ns()
    for i, ms in enumerate((0, 10, 20, 30)):  # arrivals 0, 10, 20, 30 ms after mono0
        work.put((f"h{i}", wall0 + ms * 1_000_000))
    bus_now = mono0 + 15_000_000  # the link's clock: 15 ms
    assert work.take(0.0, bus_now_ns=lambda: bus_now) == ("h1", wall0 + 10_000_000)
    assert len(drops) == 1  # h0: superseded by h1 before the bus freed
    work.release()
    early = mono0 - 5_000_000  # before every arrival: the oldest waiting one
    assert work.take(0.0, bus_now_ns=lambda: early) == ("h2", wall0 + 20_000_000)
    work.release()
    assert work.take(0.0) == ("h3", wall0 + 30_000_000) and len(drops) == 1
    assert work.pending is None and not work.earlier


def test_a_restarted_gateways_sync_query_does_not_hold_up_the_watchdog(monkeypatch) -> None:
    """A restarted gateway asks the controller what the boards drive; a controller that is
    gone answers nothing for the query's timeout. The watchdog on the same tick must trip at
    once (it once waited the 2 s with the query)."""
    import time

    from services.gateway import __main__ as gwmod

    gw = gwmod.Gateway([])
    for name in ("publisher", "subscribe", "spawn_thread"):
        monkeypatch.setattr(gw, name, lambda *a, **k: None)
    monkeypatch.setattr(gw, "_connect", lambda: False)
    gw.setup()
    asked: list[str] = []

    def silent_controller(session, key, timeout_s):
        time.sleep(timeout_s)
        asked.append(str(key))
        return []

    monkeypatch.setattr(gwmod, "get_replies", silent_controller)
    gw.controller_last = {"state": "holding", "trap_id": 5}  # it said so before it died
    gw.watchdog_armed = True
    gw.last_activity = time.monotonic() - gw.cfg.watchdog.timeout_s - 1.0
    t0 = time.monotonic()
    gw.tick()
    assert time.monotonic() - t0 < 0.5 * gw.cfg.watchdog.sync_query_timeout_s
    assert gw.watchdog_tripped and gw.wd_mode == "holding" and gw.wd_tripped_ns > 0
    assert gw._sync_thread is not None
    gw.tick()  # the query still runs: no second one
    gw._sync_thread.join(gw.cfg.watchdog.sync_query_timeout_s + 2.0)
    assert asked == [str(gw.keys.status("controller"))] and gw.committed is None
