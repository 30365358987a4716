"""Model versions, activation/rollback, health, readiness and metrics."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from fastapi.testclient import TestClient

from storage import model_repository
from tests.conftest import coil20_triplet
from tests.service.conftest import ADMIN, READ, TEACH, b64, multipart, run_worker, service_of


def teach(client: TestClient, label: str, obj: int, coil20: Path, n: int = 6) -> None:
    body = {
        "label": label,
        "examples": [{"views": b64(coil20_triplet(coil20, obj, i))} for i in range(0, 2 * n, 2)],
    }
    assert client.post("/v1/teach", json=body, headers=TEACH).status_code == 202


def recognize(client: TestClient, obj: int, coil20: Path) -> dict:
    r = client.post("/v1/recognize", files=multipart(coil20_triplet(coil20, obj, 19)), headers=READ)
    assert r.status_code == 200, r.text
    return r.json()


def test_versions_rollback_and_roll_forward(client: TestClient, coil20: Path) -> None:
    teach(client, "duck", 1, coil20)
    teach(client, "car", 3, coil20)
    run_worker(client)
    teach(client, "cat", 6, coil20)
    run_worker(client)
    models = client.get("/v1/models", headers=READ).json()
    assert models["active_version"] == 2
    assert [v["version"] for v in models["versions"]] == [2, 1]
    v2 = client.get("/v1/models/2", headers=READ).json()
    assert v2["parent_version"] == 1 and v2["active"] is True
    assert v2["categories"] == ["car", "duck", "cat"]
    assert v2["report"]["kind"] == "new-categories"
    assert v2["report"]["phase_names"][:2] == ["output-layer", "selective-retraining"]
    assert v2["params"] > 0 and len(v2["hidden_sizes"]) == 2
    assert recognize(client, 6, coil20)["label"] == "cat"
    # Roll back: version 1 does not know "cat".
    r = client.post("/v1/models/1/activate", headers=ADMIN)
    assert r.status_code == 200 and r.json()["active"] is True
    after = recognize(client, 6, coil20)
    assert after["model_version"] == 1 and after["label"] in ("duck", "car")
    # The next learning job builds on the active version (1), not on 2.
    teach(client, "cat", 6, coil20, n=2)
    run_worker(client)
    v3 = client.get("/v1/models/3", headers=READ).json()
    assert v3["parent_version"] == 1
    assert client.get("/v1/models/99", headers=READ).status_code == 404


def test_corrupt_or_incompatible_head_is_never_activated(client: TestClient, coil20: Path) -> None:
    teach(client, "duck", 1, coil20)
    teach(client, "car", 3, coil20)
    run_worker(client)
    svc = service_of(client)
    with svc.sessions.begin() as s:
        bad = model_repository.add_version(
            s,
            b"not a head",
            backbone_identity=svc.backbone.identity,
            categories=["x", "y"],
            hidden_sizes=[1, 1],
            params=1,
        ).version
    r = client.post(f"/v1/models/{bad}/activate", headers=ADMIN)
    assert r.status_code == 409 and "cannot be activated" in r.json()["detail"]
    assert client.get("/v1/models", headers=READ).json()["active_version"] == 1
    # Even if the pointer is moved behind the service's back, the loaded head stays.
    with svc.sessions.begin() as s:
        model_repository.set_active(s, bad, "test")
    svc.registry.refresh()
    assert svc.registry.current is not None and svc.registry.current.version == 1
    assert "rejected" in (svc.registry.last_error or "")
    assert recognize(client, 1, coil20)["model_version"] == 1


def test_health_ready_and_metrics(client: TestClient, coil20: Path) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 503 and r.json()["active_version"] is None
    teach(client, "duck", 1, coil20)
    teach(client, "car", 3, coil20)
    run_worker(client)
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready"
    recognize(client, 1, coil20)
    text = client.get("/metrics").text
    assert 'den3d_http_requests_total{method="POST",route="/v1/recognize",status="200"} 1.0' in text
    assert "den3d_active_model_version 1.0" in text
    assert "den3d_categories 2.0" in text
    assert "den3d_rehearsal_examples 12.0" in text
    assert 'den3d_learning_jobs{status="succeeded"} 1.0' in text
    jobs = client.get("/v1/jobs", headers=READ).json()["jobs"]
    assert jobs[0]["status"] == "succeeded" and jobs[0]["report"]["n_train"] > 0


def test_open_mode_on_loopback_only(make_client: Callable[..., TestClient]) -> None:
    client = make_client(api_keys="")
    assert client.get("/v1/models").status_code == 200  # open on loopback, warned in the log
    import pytest
    from pydantic import ValidationError

    from service.settings import Settings

    with pytest.raises(ValidationError, match="refusing"):
        Settings(api_keys="", host="0.0.0.0")
    with pytest.raises(ValidationError, match="loopback"):
        Settings(auth_disabled=True, host="10.1.2.3", api_keys="read:abcdefgh-12345678")
    Settings(api_keys="read:abcdefgh-12345678", host="0.0.0.0")
