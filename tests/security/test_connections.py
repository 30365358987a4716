"""Connection-level denial of service against a real ``den3d serve`` (issue 17), both parsers.

Raw sockets on 127.0.0.1 do what a hostile client would: headers far over the limit, headers
that never finish, a body trickled a byte at a time, idle connections, more connections than
the server admits, a forged ``X-Forwarded-For``. The server runs with short limits (seconds,
set through ``DEN3D_*``) so every case ends within a few seconds; each socket has a timeout.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
import uuid
from collections.abc import Iterator

import httpx
import pytest

from service.api.http_server import ConnectionLimits, build_config, fit_to_open_files
from service.settings import Settings
from tests.faults.processes import ApiProcess, multipart, synthetic_triplet
from tests.support.security import KEYS, READ_KEY

MAX_HEADER_BYTES = 16 * 1024
HEADER_TIMEOUT_S = 1.5
BODY_TIMEOUT_S = 2.0
BODY_IDLE_TIMEOUT_S = 0.5
MAX_IN_FLIGHT = 4
KEEP_ALIVE_S = 1
MAX_CONNECTIONS = 24
#: Slack for a loaded 2-core machine on top of a timeout before a test calls it missed.
SLACK_S = 2.0

LIMITS_ENV = {
    "DEN3D_API_KEYS": KEYS,
    "DEN3D_MAX_HEADER_BYTES": str(MAX_HEADER_BYTES),
    "DEN3D_HEADER_TIMEOUT_S": str(HEADER_TIMEOUT_S),
    "DEN3D_BODY_TIMEOUT_S": str(BODY_TIMEOUT_S),
    "DEN3D_BODY_IDLE_TIMEOUT_S": str(BODY_IDLE_TIMEOUT_S),
    "DEN3D_RECOGNIZE_MAX_IN_FLIGHT": str(MAX_IN_FLIGHT),
    "DEN3D_KEEP_ALIVE_TIMEOUT_S": str(KEEP_ALIVE_S),
    "DEN3D_MAX_CONNECTIONS": str(MAX_CONNECTIONS),
    "DEN3D_TORCH_THREADS": "1",
}


@pytest.fixture(scope="module", params=["httptools", "h11"])
def server(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ApiProcess]:
    """One ``den3d serve`` per parser (no worker, fresh SQLite) for all tests of the module."""
    impl = request.param
    tmp = tmp_path_factory.mktemp(f"connections-{impl}")
    api = ApiProcess(
        f"api-{impl}",
        database_url=f"sqlite:///{tmp / 'den3d.db'}",
        log_dir=tmp,
        env={**LIMITS_ENV, "DEN3D_HTTP_IMPL": impl},
    )
    try:
        yield api.start()
    finally:
        api.cleanup()


@contextlib.contextmanager
def raw(api: ApiProcess, timeout: float = 10.0) -> Iterator[socket.socket]:
    sock = socket.create_connection(("127.0.0.1", api.port), timeout=timeout)
    try:
        yield sock
    finally:
        sock.close()


def read_until_closed(sock: socket.socket, deadline_s: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes (or resets); and how long that took."""
    start = time.monotonic()
    sock.settimeout(deadline_s)
    data = b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
            sock.settimeout(max(0.01, deadline_s - (time.monotonic() - start)))
    except ConnectionResetError:
        pass
    except TimeoutError:
        raise AssertionError(
            f"the server kept the connection open for {deadline_s:.1f} s; got {data[:200]!r}"
        ) from None
    return data, time.monotonic() - start


def read_response(sock: socket.socket) -> bytes:
    """One whole response (head + Content-Length body) from a kept-alive connection."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        assert chunk, f"closed mid-response: {data!r}"
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = next(
        int(line.split(b":", 1)[1])
        for line in head.lower().split(b"\r\n")
        if line.startswith(b"content-length:")
    )
    while len(body) < length:
        chunk = sock.recv(65536)
        assert chunk, f"closed mid-body: {data!r}"
        body += chunk
    return head + b"\r\n\r\n" + body


def healthz_ok(api: ApiProcess, timeout: float = 2.0) -> float:
    """GET /healthz on a fresh connection; its latency in seconds (assert 200)."""
    start = time.monotonic()
    response = httpx.get(f"{api.url}/healthz", timeout=timeout)
    assert response.status_code == 200
    return time.monotonic() - start


# ------------------------------------------------------------------ header size
def test_oversized_headers_get_431_fast_while_healthz_answers(server: ApiProcess) -> None:
    """4 MB of one header, streamed: 431 within a second, closed, and /healthz unaffected."""
    answer: list[tuple[bytes, float]] = []

    def attacker() -> None:
        with raw(server) as sock:
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: ")
            start = time.monotonic()
            try:
                for _ in range(64):  # 64 x 64 KiB, stops at the first refusal
                    sock.sendall(b"a" * 65536)
            except (BrokenPipeError, ConnectionResetError):
                pass
            data, _ = read_until_closed(sock, 5.0)
            answer.append((data, time.monotonic() - start))

    thread = threading.Thread(target=attacker)
    thread.start()
    latencies = [healthz_ok(server) for _ in range(5)]
    thread.join(timeout=30)
    assert not thread.is_alive()
    ((data, seconds),) = answer
    assert data.startswith(b"HTTP/1.1 431 "), data[:200]
    assert b"connection: close" in data.lower()
    assert seconds < 1.0 + SLACK_S
    assert max(latencies) < 1.0, latencies
    healthz_ok(server)


def test_headers_just_under_the_limit_are_served(server: ApiProcess) -> None:
    """The limit counts the request line and headers only: a large legal block passes."""
    filler = "b" * (MAX_HEADER_BYTES - 200)
    response = httpx.get(f"{server.url}/healthz", headers={"X-Filler": filler}, timeout=10)
    assert response.status_code == 200


@pytest.mark.parametrize("split", [64, 4096])
def test_many_small_headers_over_the_limit_get_431(server: ApiProcess, split: int) -> None:
    """Many headers, sent in pieces of ``split`` bytes, add up: still 431 past the limit."""
    block = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n" + b"".join(
        b"X-H%d: %s\r\n" % (i, b"v" * 40) for i in range(MAX_HEADER_BYTES // 40 + 10)
    )
    with raw(server) as sock:
        try:
            for i in range(0, len(block), split):
                sock.sendall(block[i : i + split])
        except (BrokenPipeError, ConnectionResetError):
            pass
        data, _ = read_until_closed(sock, 5.0)
    assert data.startswith(b"HTTP/1.1 431 "), data[:200]


# ------------------------------------------------------------------ read timeouts
def test_half_sent_headers_are_closed_after_the_header_timeout(server: ApiProcess) -> None:
    with raw(server) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
        data, took = read_until_closed(sock, HEADER_TIMEOUT_S + SLACK_S)
    assert data.startswith(b"HTTP/1.1 408 "), data[:200]
    assert took > HEADER_TIMEOUT_S - 0.5


def test_a_slowloris_trickle_of_headers_is_bounded_by_the_header_timeout(
    server: ApiProcess,
) -> None:
    """One header byte every 0.2 s keeps sending, but the deadline is for the whole block."""
    with raw(server) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        start = time.monotonic()
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            while time.monotonic() - start < HEADER_TIMEOUT_S + SLACK_S:
                sock.sendall(b"x")
                time.sleep(0.2)
        data, _ = read_until_closed(sock, 1.0)
    assert data.startswith(b"HTTP/1.1 408 "), data[:200]


def test_a_connection_that_sends_nothing_is_closed(server: ApiProcess) -> None:
    with raw(server) as sock:
        data, took = read_until_closed(sock, HEADER_TIMEOUT_S + SLACK_S)
    assert data == b""
    assert took > HEADER_TIMEOUT_S - 0.5


def test_a_trickled_body_is_closed_after_the_body_timeout(server: ApiProcess) -> None:
    """A recognize whose 1000-byte body comes a byte every 0.2 s: 408 at the body deadline."""
    head = (
        b"POST /v1/recognize HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        b"Authorization: Bearer " + READ_KEY.encode() + b"\r\n"
        b"Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n"
    )
    with raw(server) as sock:
        sock.sendall(head + b"{")
        start = time.monotonic()
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            while time.monotonic() - start < BODY_TIMEOUT_S + SLACK_S:
                sock.sendall(b" ")
                time.sleep(0.2)
        took = time.monotonic() - start
        data, _ = read_until_closed(sock, 1.0)
    assert data.startswith(b"HTTP/1.1 408 "), data[:200]
    assert took > BODY_TIMEOUT_S - 0.5
    healthz_ok(server)


def _recognize_head(media: bytes = b"application/json", path: bytes = b"/v1/recognize") -> bytes:
    return (
        b"POST " + path + b" HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        b"Authorization: Bearer " + READ_KEY.encode() + b"\r\n"
        b"Content-Type: " + media + b"\r\nContent-Length: 1000\r\n\r\n"
    )


def test_a_stalled_body_is_closed_after_the_idle_timeout(server: ApiProcess) -> None:
    """One byte of a 1000-byte body, then nothing: 408 at the idle bound, long before the
    whole-body deadline."""
    with raw(server) as sock:
        sock.sendall(_recognize_head() + b"{")
        data, took = read_until_closed(sock, BODY_TIMEOUT_S + SLACK_S)
    assert data.startswith(b"HTTP/1.1 408 "), data[:200]
    assert BODY_IDLE_TIMEOUT_S - 0.2 < took < BODY_TIMEOUT_S - 0.3


def test_bodies_on_their_way_hold_no_recognition_slot(server: ApiProcess) -> None:
    """MAX_IN_FLIGHT + 2 recognize bodies (views and clouds) announced and not sent: a whole
    recognize sent then is not refused as overloaded (no head is learned here, so it is
    answered 409 'no model')."""
    socks = []
    auth = {"Authorization": f"Bearer {READ_KEY}"}
    try:
        for i in range(MAX_IN_FLIGHT + 2):
            sock = socket.create_connection(("127.0.0.1", server.port), timeout=5)
            if i % 2:
                head = _recognize_head(b"application/octet-stream", b"/v1/recognize/cloud")
            else:
                head = _recognize_head(b"multipart/form-data; boundary=x")
            sock.sendall(head + b"-")
            socks.append(sock)
        time.sleep(0.2)  # every one of them routed and waiting for its body
        answers = [
            httpx.post(
                f"{server.url}/v1/recognize",
                files=multipart(synthetic_triplet(1)),
                headers=auth,
                timeout=10,
            ),
            httpx.post(
                f"{server.url}/v1/recognize/cloud",
                json={"points": [[i * 0.01, (i % 7) * 0.02, (i % 5) * 0.03] for i in range(64)]},
                headers=auth,
                timeout=10,
            ),
        ]
    finally:
        for sock in socks:
            sock.close()
    for r in answers:
        assert "overloaded" not in r.text, r.text
        assert r.status_code == 409 and "no categories learned yet" in r.json()["detail"], r.text


def test_a_body_left_unread_by_a_401_is_not_drained(server: ApiProcess) -> None:
    """A chunked teach with no key: after the 401 the server closes instead of reading (and
    dropping) whatever the client goes on sending."""
    chunk = b"%x\r\n%s\r\n" % (256 * 1024, b"x" * 256 * 1024)
    sent = 0
    with raw(server) as sock:
        sock.sendall(
            b"POST /v1/teach HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b"Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n" + chunk
        )
        answer = read_response(sock)
        assert answer.startswith(b"HTTP/1.1 401 "), answer[:200]
        with contextlib.suppress(BrokenPipeError, ConnectionResetError, TimeoutError):
            while sent < 256 * 1024 * 1024:
                sock.sendall(chunk)
                sent += len(chunk)
    assert sent < 64 * 1024 * 1024, f"the server read {sent} bytes after its 401"
    healthz_ok(server)


def test_an_idle_keep_alive_connection_is_closed(server: ApiProcess) -> None:
    with raw(server) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        first = read_response(sock)
        assert first.startswith(b"HTTP/1.1 200 "), first[:200]
        # Then nothing: closed after the keep-alive timeout, well before the header timeout
        # would matter for a busy connection.
        data, took = read_until_closed(sock, KEEP_ALIVE_S + SLACK_S)
    assert data == b""
    assert took < KEEP_ALIVE_S + SLACK_S


def test_keep_alive_requests_each_get_a_fresh_header_deadline(server: ApiProcess) -> None:
    """Several requests on one connection over more than a header timeout are all served."""
    with raw(server) as sock:
        for _ in range(3):
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            answer = read_response(sock)
            assert answer.startswith(b"HTTP/1.1 200 "), answer[:200]
            time.sleep(HEADER_TIMEOUT_S * 0.6)


# ------------------------------------------------------------------ connection bound
def test_connections_past_the_bound_get_503_and_the_server_recovers(server: ApiProcess) -> None:
    socks: list[socket.socket] = []
    try:
        for _ in range(MAX_CONNECTIONS):
            socks.append(socket.create_connection(("127.0.0.1", server.port), timeout=5))
        with raw(server) as extra:
            data, took = read_until_closed(extra, 3.0)
        assert data.startswith(b"HTTP/1.1 503 "), data[:200]
        assert b"retry-after: 1" in data.lower()
        assert took < 1.0 + SLACK_S
    finally:
        for s in socks:
            s.close()
    # The idle ones were closed by the client; the next client is served again.
    deadline = time.monotonic() + 10
    while True:
        try:
            healthz_ok(server)
            break
        except (AssertionError, httpx.HTTPError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def test_the_bound_holds_for_a_burst_of_connections(server: ApiProcess) -> None:
    """4x the bound at once: at most the bound stay open; the refused get 503, none hang."""
    socks = [
        socket.create_connection(("127.0.0.1", server.port), timeout=5)
        for _ in range(4 * MAX_CONNECTIONS)
    ]
    try:
        time.sleep(0.5)
        refused = 0
        for s in socks:
            s.setblocking(False)
            try:
                if s.recv(64).startswith(b"HTTP/1.1 503 "):
                    refused += 1
            except (BlockingIOError, ConnectionResetError):
                pass
        assert refused >= 3 * MAX_CONNECTIONS
    finally:
        for s in socks:
            s.close()


# ------------------------------------------------------------------ proxies
def test_a_forged_x_forwarded_for_is_not_believed_by_default(server: ApiProcess) -> None:
    probe = uuid.uuid4().hex
    response = httpx.get(
        f"{server.url}/healthz?probe={probe}",
        headers={"X-Forwarded-For": "203.0.113.66", "X-Forwarded-Proto": "https"},
        timeout=10,
    )
    assert response.status_code == 200

    def logged() -> str:
        return next((ln for ln in server.log().splitlines() if probe in ln), "")

    deadline = time.monotonic() + 5
    while not logged() and time.monotonic() < deadline:
        time.sleep(0.05)
    line = logged()
    assert "127.0.0.1" in line, server.tail()
    assert "203.0.113.66" not in line


# ------------------------------------------------------------------ configuration (no server)
def test_proxy_headers_are_off_unless_trusted_proxies_are_set() -> None:
    app = object()
    assert build_config(app, Settings()).proxy_headers is False
    config = build_config(app, Settings(trusted_proxies="10.0.0.5, 10.1.0.0/16"))
    assert config.proxy_headers is True
    assert config.forwarded_allow_ips == ["10.0.0.5", "10.1.0.0/16"]
    with pytest.raises(ValueError, match="trusted_proxies"):
        Settings(trusted_proxies="proxy.example")


def test_max_connections_is_fitted_to_the_open_files_limit() -> None:
    limits = ConnectionLimits(
        max_header_bytes=1024, header_timeout_s=1, body_timeout_s=1, max_connections=5000
    )
    assert fit_to_open_files(limits, 1024).max_connections == 1024 - 128
    assert fit_to_open_files(limits, 1 << 20) == limits


def test_serve_raises_the_open_files_soft_limit() -> None:
    """``build_config`` (what ``den3d serve`` runs) lifts the soft limit to the hard one."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard <= 512:
        pytest.skip(f"the hard RLIMIT_NOFILE is only {hard} here")
    try:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(soft, 512), hard))
        build_config(object(), Settings())
        assert resource.getrlimit(resource.RLIMIT_NOFILE)[0] == hard
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
