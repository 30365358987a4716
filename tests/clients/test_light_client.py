"""The light client (``clients/python``) installed alone into a fresh venv, against a real server.

The venv has only ``den3d-client`` and httpx: none of the server's dependencies, not the
checkout. A script run there teaches two shapes, recognizes a view triplet and a ``.npy``
cloud file against a real ``den3d serve`` on 127.0.0.1, and reports the types it got.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from models.evaluation.synthetic import instance_points
from tests.clients.light_venv import HEAVY, light_python, run_light
from tests.faults.processes import synthetic_triplet
from tests.support.server import Server

TEACH_KEY = "e2e-teach-key-00001"

IMPORTS = """
import importlib.util, json, sys
import den3d_client
print(json.dumps({
    "client": den3d_client.__file__,
    "version": den3d_client.__version__,
    "importable": [m for m in sys.argv[1:] if importlib.util.find_spec(m) is not None],
}))
"""

ROUND_TRIP = """
import dataclasses, json, sys, time
from pathlib import Path
from den3d_client import Den3dClient, Recognition, TeachAccepted

url, key, folder = sys.argv[1], sys.argv[2], Path(sys.argv[3])
views = lambda name: [folder / f"{name}_{i}.png" for i in range(3)]
with Den3dClient(url, key, timeout_s=60) as den3d:
    assert den3d.health().status == "ok"
    first = den3d.teach("ellipse", views("ellipse"))
    assert isinstance(first, TeachAccepted) and first.job is None
    done = den3d.teach("rectangle", views("rectangle"), wait=True)
    assert done.job is not None and done.job.status == "succeeded", done
    deadline = time.monotonic() + 30  # the API process swaps to the new version by itself
    while den3d.ready().active_version is None and time.monotonic() < deadline:
        time.sleep(0.2)
    seen = den3d.recognize(views("query"), top_k=2)
    cloud = den3d.recognize(cloud=folder / "cone.npy")
    batch = den3d.recognize_batch([views("query"), [[0.0, 0.0, 0.0]] * 4])
    job = den3d.job(done.job_id)
print(json.dumps({
    "type": f"{type(seen).__module__}.{type(seen).__qualname__}",
    "dataclass": dataclasses.is_dataclass(seen),
    "label": seen.label,
    "top_k": [s.label for s in seen.top_k],
    "recognition_id": seen.recognition_id,
    "cloud": isinstance(cloud, Recognition) and cloud.model_version >= 1,
    "batch": [item.result is not None for item in batch],
    "batch_error": batch[1].error.status if batch[1].error else None,
    "job": type(job.created_at).__name__,
    "loaded": sorted(m for m in ("numpy", "pydantic", "PIL") if m in sys.modules),
}))
"""


@pytest.fixture(scope="module")
def python(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return light_python(tmp_path_factory)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("light-client-server")
    srv = Server(tmp / "den3d.db", tmp / "server.log")
    srv.start()
    yield srv
    srv.stop()


def test_the_fresh_venv_has_the_client_and_nothing_heavy(python: Path, tmp_path: Path) -> None:
    out = run_light(python, ["-c", IMPORTS, *HEAVY], cwd=tmp_path, timeout=60)
    assert out.returncode == 0, out.stderr
    found = json.loads(out.stdout)
    assert found["version"] == "0.1.0"
    assert Path(found["client"]).is_relative_to(python.parents[1]), found  # installed, not ours
    assert found["importable"] == [], f"the light venv can import {found['importable']}"


def test_a_round_trip_against_a_real_server_gives_typed_results(
    python: Path, server: Server, tmp_path: Path
) -> None:
    for name, category in (("ellipse", 0), ("rectangle", 1), ("query", 0)):
        variant = 3 if name == "query" else 0
        for i, data in enumerate(synthetic_triplet(category, variant)):
            (tmp_path / f"{name}_{i}.png").write_bytes(data)
    np.save(tmp_path / "cone.npy", instance_points("cone", 0, 0))  # made here; read there raw
    out = run_light(python, ["-c", ROUND_TRIP, server.url, TEACH_KEY, str(tmp_path)], cwd=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr + server.log.read_text()[-2000:]
    got = json.loads(out.stdout)
    assert got["type"] == "den3d_client.results.Recognition" and got["dataclass"]
    assert got["label"] in ("ellipse", "rectangle") and len(got["top_k"]) == 2
    assert got["recognition_id"] and got["cloud"]
    # A 4-point cloud is too few: that item fails on its own, the other is recognized.
    assert got["batch"] == [True, False] and got["batch_error"] == 422
    assert got["job"] == "datetime"
    assert got["loaded"] == []  # .npy files and PNG paths need neither numpy nor pillow
