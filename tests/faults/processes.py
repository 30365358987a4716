"""Real den3d processes, a TCP proxy and a SQLite lock holder for the fault tests.

Everything here talks to 127.0.0.1 only and every wait has a deadline. The command lines and
the fleet environment are defined once here; ``tests/docker/test_compose.py`` checks that
``docker/compose.yaml`` runs the very same commands with the same settings.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import TypeVar

import httpx
from PIL import Image, ImageDraw

from tests.service.conftest import KEYS


#: ``den3d serve`` as a fleet API replica runs it (host/port differ: loopback here).
def serve_args(host: str, port: int) -> list[str]:
    return ["serve", "--host", host, "--port", str(port)]


#: ``den3d worker`` as a fleet worker runs it.
WORKER_ARGS = ["worker"]

#: Settings every process of a fleet shares (API replicas and workers alike).
FLEET_ENV = {"DEN3D_LOG_LEVEL": "info"}
#: Settings of an API replica in a fleet: workers are separate processes (services).
FLEET_API_ENV = {**FLEET_ENV, "DEN3D_START_WORKER": "false"}

#: Test-only tuning: short leases so a killed worker's job is re-claimed in seconds, one torch
#: thread per process because four engineers share two cores.
TEST_ENV = {
    "DEN3D_API_KEYS": KEYS,
    "DEN3D_TORCH_THREADS": "1",
    "DEN3D_JOB_LEASE_S": "3",
    "DEN3D_WORKER_POLL_S": "0.1",
}

#: How long a process may take to import torch and build the backbone on a loaded machine.
START_TIMEOUT_S = 120.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


T = TypeVar("T")


def wait_until(condition: Callable[[], T], timeout: float, what: str, every: float = 0.1) -> T:
    """Poll ``condition`` until it returns something truthy; AssertionError after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(every)


class Den3dProcess:
    """One ``python -m service.cli ...`` child with its own log file."""

    def __init__(
        self,
        name: str,
        args: list[str],
        *,
        database_url: str,
        log_dir: Path,
        env: Mapping[str, str] | None = None,
    ) -> None:
        self.name = name
        self.args = args
        self.log_path = log_dir / f"{name}.log"
        base = {k: v for k, v in os.environ.items() if not k.startswith("DEN3D_")}
        self.env = {**base, **TEST_ENV, "DEN3D_DATABASE_URL": database_url, **(env or {})}
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def start(self) -> Den3dProcess:
        with self.log_path.open("ab") as out:
            out.write(f"---- start {self.name}: {' '.join(self.args)}\n".encode())
            out.flush()
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "service.cli", *self.args],
                env=self.env,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        return self

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def tail(self, chars: int = 4000) -> str:
        return f"--- {self.name} log ---\n{self.log()[-chars:]}"

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def wait_log(self, text: str, timeout: float = START_TIMEOUT_S, *, after: int = 0) -> int:
        """Wait for ``text`` in the log (searching from offset ``after``); its offset."""

        def seen() -> int:
            found = self.log().find(text, after)
            if found < 0 and not self.alive():
                raise AssertionError(f"{self.name} exited before logging {text!r}\n{self.tail()}")
            return found + 1

        try:
            return wait_until(seen, timeout, f"{text!r} in {self.name}'s log") - 1
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{self.tail()}") from None

    def kill9(self) -> int:
        """SIGKILL (``kill -9``) and reap; returns the exit status (-9)."""
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        return self.proc.wait(timeout=30)

    def terminate(self, timeout: float = 60.0) -> int:
        """SIGTERM, then wait for a clean exit; returns the exit status."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout)

    def wait_exit(self, timeout: float) -> int:
        assert self.proc is not None
        return self.proc.wait(timeout=timeout)

    def cleanup(self) -> None:
        if self.alive():
            assert self.proc is not None
            self.proc.kill()
            self.proc.wait(timeout=30)


class ApiProcess(Den3dProcess):
    """``den3d serve`` on a free loopback port, as a fleet replica (no worker of its own)."""

    def __init__(self, name: str, *, database_url: str, log_dir: Path, **kw: object) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {**FLEET_API_ENV, **dict(kw.pop("env", {}) or {})}  # type: ignore[call-overload]
        super().__init__(
            name,
            serve_args("127.0.0.1", self.port),
            database_url=database_url,
            log_dir=log_dir,
            env=env,
        )

    def start(self) -> ApiProcess:
        super().start()
        self.wait_healthy()
        return self

    def wait_healthy(self, timeout: float = START_TIMEOUT_S) -> None:
        def up() -> bool:
            if not self.alive():
                raise AssertionError(f"{self.name} exited during start-up\n{self.tail()}")
            try:
                return httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        try:
            wait_until(up, timeout, f"{self.name} /healthz", every=0.2)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{self.tail()}") from None

    def client(self, **kw: object) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=60, **kw)  # type: ignore[arg-type]


@contextlib.contextmanager
def serving(api: ApiProcess) -> Iterator[ApiProcess]:
    """``api`` started (healthy) for the ``with`` block; SIGTERM'd, and killed if need be, after."""
    try:
        yield api.start()
    finally:
        if api.alive():
            api.terminate()
        api.cleanup()


class WorkerProcess(Den3dProcess):
    """``den3d worker``; :meth:`start` returns once it polls for jobs."""

    def __init__(self, name: str, *, database_url: str, log_dir: Path, **kw: object) -> None:
        env = {**FLEET_ENV, **dict(kw.pop("env", {}) or {})}  # type: ignore[call-overload]
        super().__init__(
            name, list(WORKER_ARGS), database_url=database_url, log_dir=log_dir, env=env
        )

    def start(self) -> WorkerProcess:
        offset = len(self.log())
        super().start()
        self.wait_log(" started", after=offset)
        return self


# ------------------------------------------------------------------ synthetic objects
SHAPES = ("ellipse", "rectangle", "triangle", "cross", "ring", "bar")


def synthetic_triplet(category: int, variant: int = 0, size: int = 96) -> list[bytes]:
    """Three PNG views of a synthetic object: shape ``category`` seen from 3 sides.

    Distinct categories are distinct shapes (and grey levels), variants shift and scale them a
    little, so a head separates them easily without any dataset on disk.
    """
    shape = SHAPES[category % len(SHAPES)]
    out = []
    for view in range(3):
        image = Image.new("L", (size, size), 0)
        draw = ImageDraw.Draw(image)
        m = 14 + 3 * ((variant + view) % 4)
        shift = 2 * (variant % 3) + 4 * view
        box = (m + shift // 2, m, size - m + shift // 2, size - m - shift // 3)
        fill = 90 + 25 * (category % 6) + 10 * view
        if shape == "ellipse":
            draw.ellipse(box, fill=fill)
        elif shape == "rectangle":
            draw.rectangle(box, fill=fill)
        elif shape == "triangle":
            draw.polygon(
                [(box[0], box[3]), (box[2], box[3]), ((box[0] + box[2]) // 2, box[1])], fill=fill
            )
        elif shape == "cross":
            cx, cy = (box[0] + box[2]) // 2, (box[1] + box[3]) // 2
            draw.rectangle((box[0], cy - 6, box[2], cy + 6), fill=fill)
            draw.rectangle((cx - 6, box[1], cx + 6, box[3]), fill=fill)
        elif shape == "ring":
            draw.ellipse(box, outline=fill, width=8)
        else:
            draw.rectangle((box[0], box[1] + 20, box[2], box[1] + 34), fill=fill)
        buf = io.BytesIO()
        image.save(buf, format="PNG")
        out.append(buf.getvalue())
    return out


def multipart(views: Iterable[bytes]) -> dict[str, tuple[str, bytes, str]]:
    """The client's one triplet encoder (service/cli/client.py)."""
    from service.cli.client import multipart_views

    return multipart_views(list(views))


# ------------------------------------------------------------------ database outages
class TcpProxy:
    """127.0.0.1:``port`` -> ``target``; :meth:`stop` cuts every connection and refuses new ones.

    Pointing a den3d process at the proxy instead of PostgreSQL lets a test take "the database"
    away and bring it back without touching the shared PostgreSQL server.
    """

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.port = free_port()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._thread.start()
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()

    def _call(self, coro: object) -> None:
        asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout=10)  # type: ignore[arg-type]

    def start(self) -> TcpProxy:
        self._call(self._start())
        return self

    def stop(self) -> None:
        self._call(self._stop())

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._call(self._shutdown())
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)
        self._loop.close()

    async def _shutdown(self) -> None:
        await self._stop()
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    async def _start(self) -> None:
        self._server = await asyncio.start_server(
            self._handle, "127.0.0.1", self.port, reuse_address=True
        )

    async def _stop(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
        for writer in list(self._writers):
            writer.transport.abort()  # RST: the peer sees a dead connection at once
        self._writers.clear()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.target)
        except OSError:
            writer.transport.abort()
            return
        self._writers.update((writer, up_writer))

        async def pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            try:
                while data := await src.read(65536):
                    dst.write(data)
                    await dst.drain()
            except (ConnectionError, OSError):
                pass
            finally:
                dst.transport.abort()

        await asyncio.gather(pipe(reader, up_writer), pipe(up_reader, writer))
        self._writers.difference_update((writer, up_writer))


#: A child that takes SQLite's write lock and never lets go: an open ``BEGIN IMMEDIATE``
#: transaction. Every den3d unit of work (and ``/readyz``) begins with ``BEGIN IMMEDIATE`` too,
#: so to den3d the database is unusable (``database is locked`` after the busy timeout) until
#: the child dies. What a stuck process or a long backup on the same file would do.
_LOCK_HOLDER = """
import sqlite3, sys, time
c = sqlite3.connect(sys.argv[1], isolation_level=None, timeout=30)
c.execute("BEGIN IMMEDIATE")
print("locked", flush=True)
time.sleep(600)
"""


class SqliteLockHolder:
    """Makes a SQLite database unusable for den3d until :meth:`release` (``kill -9``)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.proc: subprocess.Popen[str] | None = None

    def hold(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _LOCK_HOLDER, str(self.path)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        assert self.proc.stdout.readline().strip() == "locked"

    def release(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)
        self.proc = None
