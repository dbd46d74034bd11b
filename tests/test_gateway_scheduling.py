"""The gateway's hand-over between the receiving thread and the CAN thread (services/gateway):
a transfer a receiving thread started is always finished, the newest waiting hologram wins,
and only one thread drives the sender at a time."""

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
