"""Load shedding: past DEN3D_RECOGNIZE_MAX_IN_FLIGHT recognitions in flight, 503 + Retry-After
at once (service/admission.py)."""

from __future__ import annotations

from typing import Any

import pytest

from service.admission import Admission
from service.errors import Unavailable
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import READ, b64, multipart, service_of
from tests.service.test_recognize_batch import learned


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
