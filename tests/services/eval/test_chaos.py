"""The chaos benchmark's verdict on one HTTP answer (the benchmark itself is run by hand: docs/chaos.md)."""

import httpx

from services.eval.chaos import Tally, classify, request


def _ok(body):
    return None if body.get("n") == 3 else f"n {body.get('n')} != 3"


def test_a_200_is_correct_only_with_the_reference_answer():
    assert classify(httpx.Response(200, json={"n": 3}), _ok) == ("correct", "")
    assert classify(httpx.Response(200, json={"n": 4}), _ok) == ("wrong", "200 n 4 != 3")


def test_a_503_counts_as_such_only_with_a_code_and_a_reason():
    out, note = classify(httpx.Response(503, json={"error": {"code": "unavailable", "reason": "mapping is down"}}), _ok)
    assert out == "503" and "mapping is down" in note
    assert classify(httpx.Response(503, json={"error": {"code": "unavailable"}}), _ok)[0] == "wrong"
    assert classify(httpx.Response(500, json={"error": {"code": "internal", "reason": "boom"}}), _ok)[0] == "wrong"
    assert classify(httpx.Response(502, text="bad gateway"), _ok)[0] == "wrong"


def test_no_connection_is_refused_and_a_dropped_one_lost():
    t = Tally()

    def refused():
        raise httpx.ConnectError("connection refused")

    def dropped():
        raise httpx.RemoteProtocolError("Server disconnected without sending a response.")

    request(t, refused, _ok)
    request(t, dropped, _ok)
    request(t, lambda: httpx.Response(200, json={"n": 3}), _ok)
    assert t.counts == {"correct": 1, "503": 0, "wrong": 0, "refused": 1, "lost": 1}
