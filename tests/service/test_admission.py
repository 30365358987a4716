"""Load shedding: past DEN3D_RECOGNIZE_MAX_IN_FLIGHT recognitions in flight, 503 + Retry-After
at once (service/security/admission.py)."""

from __future__ import annotations

from typing import Any

import pytest

from service.errors import Unavailable
from service.security.admission import Admission
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import READ, b64, multipart, service_of
from tests.support.teaching import learned


def test_slots_are_counted_weighed_and_given_back() -> None:
    gate = Admission(limit=3)
    with gate.slot(2):
        with gate.slot():
            assert gate.in_flight == 3
            with pytest.raises(Unavailable) as refused, gate.slot():
                pass
            assert refused.value.headers == {"Retry-After": "1"}
            assert "DEN3D_RECOGNIZE_MAX_IN_FLIGHT" in str(refused.value)
        with pytest.raises(Unavailable), gate.slot(2):
            pass
    assert gate.in_flight == 0 and gate.refused == 2
    with gate.slot(5):  # one request bigger than the limit is still served, alone
        assert gate.in_flight == 5
    with pytest.raises(RuntimeError), gate.slot():
        raise RuntimeError("the work failed")
    assert gate.in_flight == 0
    unlimited = Admission(limit=0)
    with unlimited.slot(1000):
        pass


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_a_latency_budget_refuses_what_would_wait_too_long() -> None:
    clock = Clock()
    gate = Admission(limit=32, latency_budget_ms=100, clock=clock)
    assert gate.expected_s() is None
    with gate.slot():  # alone: 40 ms
        clock.now += 0.040
    assert gate.cost_s == pytest.approx(0.040)
    clock.now += 5.0  # idle time is not cost
    with gate.slot(), gate.slot():  # the second expects 2 x 40 = 80 ms <= 100: admitted
        assert gate.expected_s() == pytest.approx(0.120)
        with pytest.raises(Unavailable) as refused, gate.slot():
            pass
        assert "DEN3D_RECOGNIZE_LATENCY_BUDGET_MS" in str(refused.value)
        assert "about 120 ms" in str(refused.value)
        assert refused.value.headers == {"Retry-After": "1"}
        clock.now += 0.040  # both answered after 40 ms of busy time (one batch of two)
    # Completions: 40 ms busy for the first; 40 ms for the next, 0 for the one after it.
    assert gate.cost_s == pytest.approx((0.040 + 0.040 + 0.0) / 3)
    assert gate.refused == 1 and gate.in_flight == 0


def test_a_lone_request_is_always_served_and_keeps_the_estimate_learning() -> None:
    clock = Clock()
    gate = Admission(limit=0, latency_budget_ms=10, clock=clock)
    with gate.slot():
        clock.now += 1.0  # one very slow recognition: 1 s, far over the budget
    with gate.slot(4):  # nothing in flight: a batch over the budget is served too
        clock.now += 0.004
    assert gate.cost_s == pytest.approx((1.0 + 4 * 0.001) / 5)
    off = Admission(limit=0, clock=clock)  # no budget: the estimate is kept, never used
    with off.slot(), off.slot(), off.slot():
        clock.now += 10.0
    assert off.refused == 0


def test_recognize_is_refused_at_once_when_full(make_client: Any) -> None:
    client = make_client(recognize_max_in_flight=2)
    learned(client)
    service = service_of(client)
    with service.admission.slot(2):  # two recognitions already in flight
        r = client.post("/v1/recognize", files=multipart(synthetic_triplet(0)), headers=READ)
        assert r.status_code == 503 and r.headers["Retry-After"] == "1"
        assert "overloaded" in r.json()["detail"]
        batch = {"items": [{"views": b64(synthetic_triplet(0))}]}
        assert client.post("/v1/recognize/batch", json=batch, headers=READ).status_code == 503
    ok = client.post("/v1/recognize", files=multipart(synthetic_triplet(0)), headers=READ)
    assert ok.status_code == 200 and service.admission.in_flight == 0
    metrics = client.get("/metrics", headers=READ).text
    assert "den3d_recognize_refused_total 2.0" in metrics
