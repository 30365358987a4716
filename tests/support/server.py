"""A real ``den3d serve`` (uvicorn and its supervised worker) on 127.0.0.1 over a temp SQLite.

:class:`Server` starts it with :data:`KEYS` (a read, a teach and an admin key), waits for
``/healthz`` and stops it with SIGTERM; :data:`READ`, :data:`TEACH` and :data:`ADMIN` are the
matching request headers, :data:`READ_KEY`, :data:`TEACH_KEY` and :data:`ADMIN_KEY` the bare keys.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

KEYS = "read:e2e-read-key-00001,teach:e2e-teach-key-00001,admin:e2e-admin-key-00001"
READ_KEY, TEACH_KEY, ADMIN_KEY = "e2e-read-key-00001", "e2e-teach-key-00001", "e2e-admin-key-00001"
TEACH = {"Authorization": f"Bearer {TEACH_KEY}"}
READ = {"Authorization": f"Bearer {READ_KEY}"}
ADMIN = {"Authorization": f"Bearer {ADMIN_KEY}"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    def __init__(self, db: Path, log: Path, env: dict[str, str] | None = None) -> None:
        self.port = free_port()
        self.env = env or {}
        self.url = f"http://127.0.0.1:{self.port}"
        self.db = db
        self.log = log
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        env = dict(
            os.environ,
            DEN3D_DATABASE_URL=f"sqlite:///{self.db}",
            DEN3D_API_KEYS=KEYS,
            DEN3D_TORCH_THREADS="1",
        )
        env.update(self.env)
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "service.cli",
                    "serve",
                    "--host",
                    "127.0.0.1",
                    "--port",
                    str(self.port),
                ],
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.log.read_text()[-3000:]
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise AssertionError("server did not start:\n" + self.log.read_text()[-3000:])

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None
