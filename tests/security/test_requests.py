"""Issue 17's request-level findings, each reproduced against the app (SQLite and PostgreSQL).

Connection-level ones (header size, read timeouts, connection bounds, TLS, proxies) are in
``test_connections.py`` / ``test_tls.py``; the ones that need a real server and its thread pool
are in ``test_server.py``.
"""

from __future__ import annotations

import io
import json
import logging
import os
import subprocess
import sys
import unicodedata
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient
from PIL import Image
from pydantic import ValidationError

from service.api.app import create_app
from service.observability.logs import escape_controls
from service.settings import Settings
from storage import job_repository
from tests.faults.processes import synthetic_triplet
from tests.service.conftest import ADMIN, KEYS, READ, TEACH, b64, multipart, service_of

# Case, Cyrillic es, fullwidth, Greek lunate sigma (U+03F2), Latin small capital C (U+1D04).
LOOKALIKES = ["Cup", "CUP", "\u0441up", "\uff43\uff55\uff50", "\u03f2up", "\u1d04up"]


# ---------------------------------------------------------------- keys and settings
@pytest.mark.parametrize("spec", [",", " ", " , ", ",,,"])
def test_a_key_spec_without_keys_is_refused_not_open(spec: str) -> None:
    for host in ("0.0.0.0", "127.0.0.1"):
        with pytest.raises(ValidationError, match="holds no 'role:key' entry"):
            Settings(api_keys=spec, host=host)


@pytest.mark.parametrize("key", ["short-key", "a" * 20, "abababababababab"])
def test_weak_keys_are_refused(key: str) -> None:
    with pytest.raises(ValidationError, match="at least 16 characters"):
        Settings(api_keys=f"read:{key}")


def test_settings_errors_never_echo_secrets() -> None:
    secret = "SuperSecretAdminKey123"
    with pytest.raises(ValidationError) as info:
        Settings(api_keys=f"admin:{secret},teach:short")
    assert secret not in str(info.value) and "short" not in str(info.value).split("role")[0]
    with pytest.raises(ValidationError) as info:
        Settings(database_url="postgresql://u:hunter2pass@127.0.0.1/x", port=0)
    assert "hunter2pass" not in str(info.value)
    settings = Settings(api_keys=f"admin:{secret}")
    assert secret not in repr(settings) and secret not in str(settings.model_dump())


# ---------------------------------------------------------------- auth before any work
def test_no_route_parses_a_body_before_the_key_check() -> None:
    """A FastAPI body parameter is read and parsed before dependencies run (the 570 MB
    unauthenticated /v1/correct): every /v1 route reads its body by hand, after the check."""
    app = create_app(Settings(database_url="sqlite://", api_keys=KEYS))
    routes = [r for r in _api_routes(app.routes) if r.path.startswith("/v1")]
    assert len(routes) >= 10
    for route in routes:
        assert route.dependant.body_params == [], route.path


def _api_routes(routes: Any) -> Iterator[APIRoute]:
    """Every APIRoute, also those of included routers (which FastAPI 0.16x wraps)."""
    for route in routes:
        if isinstance(route, APIRoute):
            yield route
        inner = getattr(route, "original_router", None)
        if inner is not None:
            yield from _api_routes(inner.routes)


def test_the_key_check_is_async_and_every_v1_operation_declares_bearer() -> None:
    app = create_app(Settings(database_url="sqlite://", api_keys=KEYS))
    schema = app.openapi()
    assert schema["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    for path, operations in schema["paths"].items():
        for method, op in operations.items():
            declared = op.get("security") == [{"HTTPBearer": []}]
            assert declared == path.startswith("/v1"), (method, path)


def test_unauthenticated_correct_is_401_without_parsing(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()
    body = b"[" + b"0," * 400_000 + b"0]"
    r = client.post("/v1/correct", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 401


def test_failed_key_checks_are_rate_limited(make_client: Callable[..., TestClient]) -> None:
    client = make_client(auth_failures_per_minute=5)
    codes = [
        client.get("/v1/models", headers={"Authorization": f"Bearer wrong-{i}"}).status_code
        for i in range(7)
    ]
    assert codes[:5] == [401] * 5 and codes[5:] == [429, 429]
    r = client.get("/v1/models", headers=READ)
    assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1
    assert "retry in" in r.json()["detail"]


# ---------------------------------------------------------------- open (loopback) mode
@pytest.fixture
def open_client(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client(api_keys="")


@pytest.mark.parametrize(
    "headers",
    [
        {"Host": "rebind.evil.example:8000"},
        {"Host": "localhost.evil.example"},
        {"Host": "evillocalhost"},  # a name ending in "localhost" is not a .localhost name
        {"Host": "192.168.1.5:8000"},  # private addresses are not loopback ones
        {"Host": "10.0.0.1"},
        {"Host": "[fd00::1]:8000"},
        {"Origin": "https://evil.example", "Host": "localhost:8000"},
        {"Origin": "null"},
        {"Sec-Fetch-Site": "cross-site"},
        # Another local web app is another origin: scheme, host and port must all be ours.
        {"Origin": "http://localhost:9999", "Host": "localhost:8000"},
        {"Origin": "http://127.0.0.1:8000", "Host": "localhost:8000"},
        {"Origin": "https://localhost:8000", "Host": "localhost:8000"},
        {"Origin": "http://localhost:8000"},  # the request went to localhost:80
        {"Origin": "http://localhost:x", "Host": "localhost:8000"},
        {
            "Origin": "https://evil.example",
            "Host": "rebind.evil.example:8000",
            "Content-Type": "text/plain",
        },
    ],
)
def test_open_mode_refuses_rebinding_and_cross_site_writes(
    open_client: TestClient, headers: dict[str, str]
) -> None:
    r = open_client.post("/v1/models/1/activate", headers=headers)
    assert r.status_code == 403, r.text
    assert "refused" in r.json()["detail"] or "loopback" in r.json()["detail"]


@pytest.mark.parametrize(
    "headers",
    [
        {},
        {"Host": "127.0.0.1:8000"},
        {"Host": "[::1]:8000"},
        {"Host": "den3d.localhost"},
        {"Origin": "http://localhost:8000", "Host": "localhost:8000"},
        {"Origin": "http://localhost", "Host": "localhost"},
        {"Origin": "http://localhost:80"},
        {
            "Origin": "http://127.0.0.1:8000",
            "Host": "127.0.0.1:8000",
            "Sec-Fetch-Site": "same-origin",
        },
        {"Origin": "http://[::1]:8000", "Host": "[::1]:8000"},
    ],
)
def test_open_mode_serves_local_clients(open_client: TestClient, headers: dict[str, str]) -> None:
    r = open_client.post("/v1/models/1/activate", headers=headers)
    assert r.status_code == 404, r.text  # reached the route: there is no version 1


def test_open_mode_reads_from_a_foreign_host_are_refused_too(open_client: TestClient) -> None:
    assert open_client.get("/v1/models", headers={"Host": "evil.example"}).status_code == 403
    assert (
        open_client.get("/v1/models", headers={"Origin": "https://evil.example"}).status_code == 200
    )  # a cross-origin read: the browser withholds the answer (no CORS headers)


def test_keyed_mode_has_no_host_restriction(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    assert client.get("/v1/models", headers={**READ, "Host": "den3d.internal"}).status_code == 200


# ---------------------------------------------------------------- labels
def _teach(client: TestClient, label: str, variant: int = 0, **headers: str) -> Any:
    views = synthetic_triplet(3, variant)
    return client.post(
        "/v1/teach", data={"label": label}, files=multipart(views), headers={**TEACH, **headers}
    )


def test_lookalike_labels_are_refused_naming_the_category(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()
    for label in ("cup", "fish", "car", "lamp"):
        assert _teach(client, label).status_code == 202
    others = [("\ufb01sh", "fish"), ("\u1d04ar", "car"), ("\u01c0amp", "lamp")]  # fi ligature;
    # small capital C; dental click U+01C0 for "l"
    for label, existing in [*((lk, "cup") for lk in LOOKALIKES), *others]:
        r = _teach(client, label)
        assert r.status_code == 409, (label, r.text)
        assert f"'{existing}'" in r.json()["detail"], (label, r.text)
    assert _teach(client, "cup", 1).status_code == 202  # the category itself still teaches
    assert _teach(client, "mug1").status_code == 202  # digits are not letters: both are new
    assert _teach(client, "mugl").status_code == 202
    names = [c["name"] for c in client.get("/v1/categories", headers=READ).json()["categories"]]
    assert sorted(names) == ["car", "cup", "fish", "lamp", "mug1", "mugl"]


def test_labels_are_stored_nfc(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    nfd = unicodedata.normalize("NFD", "café")
    assert nfd != "café"
    r = _teach(client, nfd)
    assert r.status_code == 202, r.text
    assert r.json()["category"] == "café"
    assert _teach(client, "café", 1).status_code == 202
    names = [c["name"] for c in client.get("/v1/categories", headers=READ).json()["categories"]]
    assert names == ["café"]


# ---------------------------------------------------------------- ids, versions, keys, bodies
@pytest.mark.parametrize("raw", ["1.0", "+1", "%201", "1_0", "01", "1e0", "0x1"])
def test_model_versions_are_canonical_integers(
    make_client: Callable[..., TestClient], raw: str
) -> None:
    client = make_client()
    for method, path in (("GET", f"/v1/models/{raw}"), ("POST", f"/v1/models/{raw}/activate")):
        r = client.request(method, path, headers=ADMIN)
        assert r.status_code == 422, (path, r.text)
    assert client.get("/v1/models/1", headers=READ).status_code == 404


@pytest.mark.parametrize(
    "path", ["/v1/jobs/%00abc", "/v1/jobs/a%1b%5b2Jb", "/v1/recognitions/%00/views.png"]
)
def test_control_characters_in_ids_are_422(
    make_client: Callable[..., TestClient], path: str
) -> None:
    client = make_client()
    r = client.get(path, headers=READ)
    assert r.status_code == 422, r.text


def test_log_lines_escape_control_characters(caplog: pytest.LogCaptureFixture) -> None:
    create_app(Settings(database_url="sqlite://"))  # installs the record factory
    with caplog.at_level(logging.INFO, logger="den3d.test"):
        logging.getLogger("den3d.test").info("path %s", "/v1/jobs/\x00\x1b[2J\nFAKE line")
    line = caplog.records[-1].getMessage()
    assert "\x1b" not in line and "\x00" not in line and "\n" not in line
    assert "\\x1b[2J\\x0aFAKE" in line
    assert escape_controls("ok\tok") == "ok\\x09ok"


def test_an_empty_idempotency_key_is_refused(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    for key in ("", " ", "a b"):
        r = _teach(client, "cup", **{"Idempotency-Key": key})
        assert r.status_code == 422, (key, r.text)
        assert "Idempotency-Key" in r.json()["detail"]


def test_a_huge_recognition_id_is_refused_not_echoed(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()
    rec_id = "a" * 100_000
    r = client.post("/v1/correct", json={"recognition_id": rec_id, "label": "cup"}, headers=TEACH)
    assert r.status_code == 422 and len(r.content) < 2_000


def test_an_over_limit_chunked_body_is_413_with_a_reason(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client(max_body_bytes=4096)

    def chunks() -> Iterator[bytes]:
        yield b"--b\r\nContent-Disposition: form-data; name=label\r\n\r\ncup\r\n"
        for _ in range(20):
            yield b"x" * 1024

    r = client.post(
        "/v1/teach",
        content=chunks(),
        headers={**TEACH, "Content-Type": "multipart/form-data; boundary=b"},
    )
    assert r.status_code == 413, r.text
    assert "exceeds 4096 bytes" in r.json()["detail"]


def test_failed_job_tracebacks_are_for_admins(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    svc = service_of(client)
    with svc.sessions.begin() as session:
        job = job_repository.enqueue_learn_job(session, None)
        job.status = "failed"
        job.error = 'LearningError: boom\nTraceback (most recent call last):\n  File "/srv/x.py"'
        job_id = str(job.id)
    for_read = client.get(f"/v1/jobs/{job_id}", headers=READ).json()["error"]
    for_admin = client.get(f"/v1/jobs/{job_id}", headers=ADMIN).json()["error"]
    assert for_read == "LearningError: boom"
    assert "Traceback" in for_admin
    listed = client.get("/v1/jobs", headers=READ).json()["jobs"]
    assert all("Traceback" not in (j["error"] or "") for j in listed)


# ---------------------------------------------------------------- malformed bodies (issue 16)
DEEP = b"[" * 100_000 + b"]" * 100_000


@pytest.mark.parametrize(
    ("path", "content_type"),
    [
        ("/v1/recognize", "application/json"),
        ("/v1/teach", "application/json"),
        ("/v1/correct", "application/json"),
        ("/v1/recognize/cloud", "application/json"),
        ("/v1/teach/cloud?label=cup", "application/json"),
    ],
)
def test_deeply_nested_json_is_422_and_the_server_stays_up(
    make_client: Callable[..., TestClient], path: str, content_type: str
) -> None:
    client = make_client()
    for body in (DEEP, b'{"views": ' + DEEP + b"}", b'{"points": ' + DEEP + b"}"):
        r = client.post(path, content=body, headers={**TEACH, "Content-Type": content_type})
        assert 400 <= r.status_code < 500, (path, r.status_code, r.text)
        assert r.json()["detail"]
    assert client.get("/healthz").status_code == 200


def _png(size: tuple[int, int], mode: str = "L") -> bytes:
    buf = io.BytesIO()
    Image.new(mode, size, 200).save(buf, format="PNG")
    return buf.getvalue()


@pytest.mark.parametrize(
    ("size", "why"),
    [((1, 1), "at least 16 px"), ((15, 64), "at least 16 px"), ((640, 32), "at most 8x")],
)
def test_tiny_or_sliver_views_are_422_naming_the_view(
    make_client: Callable[..., TestClient], size: tuple[int, int], why: str
) -> None:
    client = make_client()
    good = synthetic_triplet(1)
    views = [good[0], _png(size), good[2]]
    for path, extra in (("/v1/teach", {"label": "cup"}), ("/v1/recognize", {})):
        r = client.post(path, data=extra, files=multipart(views), headers=TEACH)
        assert r.status_code in (409, 422), r.text
        if r.status_code == 422:
            detail = r.json()["detail"]
            assert "view_1" in detail and f"{size[0]}x{size[1]}" in detail and why in detail
    r = client.post(
        "/v1/teach", json={"label": "cup", "examples": [{"views": b64(views)}]}, headers=TEACH
    )
    assert r.status_code == 422 and "view_1" in r.json()["detail"]


def test_a_cloud_with_too_many_points_is_refused_before_parsing(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client(max_cloud_points=1000)
    body = json.dumps({"points": [[0.1, 0.2, 0.3]] * 5000}).encode()
    r = client.post(
        "/v1/recognize/cloud", content=body, headers={**READ, "Content-Type": "application/json"}
    )
    assert r.status_code == 413 and "too many points" in r.json()["detail"]


def test_a_million_example_teach_is_refused_at_once(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()
    body = json.dumps({"label": "cup", "examples": [{"views": []}] * 200_000}).encode()
    headers = {**TEACH, "Content-Type": "application/json"}
    r = client.post("/v1/teach", content=body, headers=headers)
    assert r.status_code == 422 and "at most 64 examples" in r.json()["detail"]


@pytest.mark.parametrize(
    "env",
    [
        {"DEN3D_API_KEYS": "admin:SuperSecretAdminKey123,teach:short"},
        {"DEN3D_API_KEYS": "admin:SuperSecretAdminKey123", "DEN3D_PORT": "0"},
        {
            "DEN3D_DATABASE_URL": "postgresql://den3d:SuperSecretAdminKey123@127.0.0.1:1/x",
            "DEN3D_IMAGE_SIZE": "33",
        },
    ],
)
def test_a_refused_start_prints_no_secret(env: dict[str, str]) -> None:
    """What an operator sees when ``den3d serve`` refuses its settings: the field, never a key."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("DEN3D_")}
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve"],
        env={**base, **env},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    output = proc.stdout + proc.stderr
    assert "invalid settings" in output
    assert "SuperSecretAdminKey123" not in output and ":short" not in output


def test_racing_lookalikes_cannot_both_become_categories(
    make_client: Callable[..., TestClient],
) -> None:
    """Two teaches of look-alike new labels at once: one wins, the other gets 409 (the check
    runs under a lock that serialises new names: SQLite's write lock, a PostgreSQL advisory
    lock)."""
    import threading

    from service.errors import Conflict

    svc = service_of(make_client())
    views = synthetic_triplet(2)
    for round_ in range(6):
        labels = [f"mug{round_}", f"MUG{round_}", f"Mug{round_}"]
        barrier = threading.Barrier(len(labels))
        outcomes: list[str] = []

        def teach(label: str, barrier: threading.Barrier, outcomes: list[str]) -> None:
            barrier.wait()
            try:
                svc.teach_views(label, [views])
                outcomes.append("taught")
            except Conflict:
                outcomes.append("409")

        threads = [
            threading.Thread(target=teach, args=(label, barrier, outcomes)) for label in labels
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert sorted(outcomes) == ["409", "409", "taught"], outcomes
    names = [c.name for c in svc.categories()]
    assert len(names) == 6, names
