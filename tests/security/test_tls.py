"""``den3d serve`` terminating TLS itself (DEN3D_TLS_CERTFILE / DEN3D_TLS_KEYFILE), issue 17.

A self-signed certificate for 127.0.0.1 is made per module with the ``openssl`` command line
(``cryptography`` is not a den3d dependency); the server runs on loopback and is killed at the
end. The same server also trusts 127.0.0.1 as a proxy, to show ``DEN3D_TRUSTED_PROXIES`` is
what turns ``X-Forwarded-For`` on.
"""

from __future__ import annotations

import os
import shutil
import socket
import ssl
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from pydantic import ValidationError

from service.settings import Settings
from tests.faults.processes import START_TIMEOUT_S, Den3dProcess, free_port, serve_args, wait_until
from tests.support.security import KEYS, READ_KEY

#: Set to 1 (``.ci/run`` does, after installing openssl) to fail instead of skipping when the
#: openssl command line is missing.
REQUIRE_OPENSSL_ENV = "DEN3D_TEST_REQUIRE_OPENSSL"


@pytest.fixture(autouse=True, scope="module")
def openssl() -> None:
    if shutil.which("openssl") is not None:
        return
    reason = (
        "OPENSSL MISSING: the TLS tests need the openssl command line (apt-get install "
        f"openssl; .ci/run does this); set {REQUIRE_OPENSSL_ENV}=1 to make this a failure"
    )
    if os.environ.get(REQUIRE_OPENSSL_ENV) == "1":
        pytest.fail(reason, pytrace=False)
    pytest.skip(reason)


@pytest.fixture(scope="module")
def certificate(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("tls")
    cert, key = tmp / "cert.pem", tmp / "key.pem"
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "1",
            "-subj",
            "/CN=127.0.0.1",
            "-addext",
            "subjectAltName=IP:127.0.0.1",
            "-keyout",
            str(key),
            "-out",
            str(cert),
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return cert, key


class TlsApi:
    def __init__(self, proc: Den3dProcess, port: int, cert: Path) -> None:
        self.proc = proc
        self.port = port
        self.url = f"https://127.0.0.1:{port}"
        self.verify = ssl.create_default_context(cafile=str(cert))


@pytest.fixture(scope="module")
def tls_api(
    certificate: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[TlsApi]:
    cert, key = certificate
    tmp = tmp_path_factory.mktemp("tls-api")
    port = free_port()
    proc = Den3dProcess(
        "api-tls",
        serve_args("127.0.0.1", port),
        database_url=f"sqlite:///{tmp / 'den3d.db'}",
        log_dir=tmp,
        env={
            "DEN3D_API_KEYS": KEYS,
            "DEN3D_START_WORKER": "false",
            "DEN3D_TLS_CERTFILE": str(cert),
            "DEN3D_TLS_KEYFILE": str(key),
            "DEN3D_TRUSTED_PROXIES": "127.0.0.1",
            "DEN3D_TORCH_THREADS": "1",
        },
    )
    api = TlsApi(proc, port, cert)

    def up() -> bool:
        if not proc.alive():
            raise AssertionError(f"TLS server exited during start-up\n{proc.tail()}")
        try:
            return httpx.get(f"{api.url}/healthz", verify=api.verify, timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    proc.start()
    try:
        wait_until(up, START_TIMEOUT_S, "the TLS server's /healthz", every=0.2)
        yield api
    finally:
        proc.cleanup()


def test_serves_https_with_the_configured_certificate(tls_api: TlsApi) -> None:
    with httpx.Client(base_url=tls_api.url, verify=tls_api.verify, timeout=10) as client:
        assert client.get("/healthz").status_code == 200
        assert client.get("/v1/models").status_code == 401
        models = client.get("/v1/models", headers={"Authorization": f"Bearer {READ_KEY}"})
        assert models.status_code == 200
    assert "Uvicorn running on https://127.0.0.1" in tls_api.proc.log()


def test_plain_http_on_the_tls_port_gets_no_answer(tls_api: TlsApi) -> None:
    with socket.create_connection(("127.0.0.1", tls_api.port), timeout=10) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        data = b""
        try:
            while chunk := sock.recv(4096):
                data += chunk
        except (ConnectionResetError, TimeoutError):
            pass
    assert b'"status"' not in data  # the TLS layer refused it; no app answer in clear text


def test_an_untrusted_certificate_is_refused_by_a_verifying_client(tls_api: TlsApi) -> None:
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{tls_api.url}/healthz", verify=True, timeout=10)


def test_x_forwarded_for_is_believed_from_a_configured_proxy(tls_api: TlsApi) -> None:
    probe = uuid.uuid4().hex
    response = httpx.get(
        f"{tls_api.url}/healthz?probe={probe}",
        headers={"X-Forwarded-For": "203.0.113.7"},
        verify=tls_api.verify,
        timeout=10,
    )
    assert response.status_code == 200

    def logged() -> str:
        return next((ln for ln in tls_api.proc.log().splitlines() if probe in ln), "")

    line = wait_until(logged, 5, "the access log line")
    assert "203.0.113.7" in line


@pytest.mark.parametrize(
    "env",
    [{"DEN3D_TLS_CERTFILE": "/etc/den3d/cert.pem"}, {"DEN3D_TLS_KEYFILE": "/etc/den3d/key.pem"}],
)
def test_a_half_configured_pair_is_refused_at_start(
    env: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError, match="DEN3D_TLS_KEYFILE go together"):
        Settings()
    started = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(free_port())],
        env={"PATH": "/usr/bin:/bin", **env},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode != 0
    assert "go together" in out.stderr
    assert time.monotonic() - started < 60


def test_unreadable_tls_files_stop_serve_with_a_clear_message(tmp_path: Path) -> None:
    missing = tmp_path / "nope.pem"
    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(free_port())],
        env={
            "PATH": "/usr/bin:/bin",
            "DEN3D_TLS_CERTFILE": str(missing),
            "DEN3D_TLS_KEYFILE": str(missing),
            "DEN3D_START_WORKER": "false",
            "DEN3D_DATABASE_URL": f"sqlite:///{tmp_path / 'den3d.db'}",
        },
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode != 0
    assert "does not exist or is not readable" in out.stderr
