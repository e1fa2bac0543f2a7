"""When the lifting node lifts: coalesced requests, final maps at once, live maps at a bounded rate."""

from __future__ import annotations

import threading

from services.lifting.schedule import LiftSchedule


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_requests_of_a_map_coalesce_into_one_and_none_is_lost():
    s = LiftSchedule(live_interval_s=30.0, clock=Clock())
    for _ in range(5):
        s.request("a", final=False)
    s.request("b", final=False)
    assert s.pending() == {"a": False, "b": False} and s.coalesced == 4
    assert {s.next(timeout=0.1), s.next(timeout=0.1)} == {("a", "lift"), ("b", "lift")}
    assert s.next(timeout=0.05) is None and s.pending() == {}


def test_a_live_map_waits_for_its_interval_and_a_final_update_does_not():
    clock = Clock()
    s = LiftSchedule(live_interval_s=30.0, clock=clock)
    s.request("a", final=False)
    assert s.next(timeout=0.1) == ("a", "lift")  # the first live lift: at once
    s.lifted("a", final=False)
    s.request("a", final=False)
    assert s.next(timeout=0.05) is None and s.due_at("a") == 130.0
    clock.t = 129.0
    assert s.next(timeout=0.05) is None
    clock.t = 130.0
    assert s.next(timeout=0.1) == ("a", "lift")
    s.lifted("a", final=False)
    s.request("a", final=False)
    s.request("a", final=True)  # the map became final while a live request waited: one lift, now
    assert s.pending() == {"a": True} and s.next(timeout=0.1) == ("a", "lift")
    s.lifted("a", final=True)
    s.request("a", final=False)  # a final map forgets its interval (a new mapping run starts afresh)
    assert s.next(timeout=0.1) == ("a", "lift")


def test_with_live_lifting_off_a_live_map_is_only_encoded_and_the_final_one_lifted():
    s = LiftSchedule(live=False, clock=Clock())
    s.request("a", final=False)
    assert s.next(timeout=0.1) == ("a", "encode")
    s.request("a", final=True)
    assert s.next(timeout=0.1) == ("a", "lift")


def test_a_waiting_lifter_wakes_on_a_request_and_on_close():
    s = LiftSchedule()
    got = []
    t = threading.Thread(target=lambda: got.append(s.next(timeout=10)))
    t.start()
    s.request("a", final=True)
    t.join(5)
    assert got == [("a", "lift")]
    t = threading.Thread(target=lambda: got.append(s.next()))
    t.start()
    s.close()
    t.join(5)
    assert not t.is_alive() and got[-1] is None
