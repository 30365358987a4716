"""den3d_client.encoding: numpy and pillow are used only when the caller passes their objects."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from den3d_client import Den3dClient
from tests.faults.processes import synthetic_triplet

RECOGNITION = {
    "label": "mug",
    "confidence": 0.9,
    "known": True,
    "top_k": [{"label": "mug", "score": 0.9}],
    "model_version": 1,
    "timings_ms": {},
}

NO_NUMPY = """
import json, sys
import httpx
from den3d_client import Den3dClient

seen = []
def handler(request):
    seen.append((request.url.path, request.headers.get("content-type", "")))
    body = {"items": []} if request.url.path.endswith("batch") else json.loads(sys.argv[2])
    return httpx.Response(200, json=body)

http = httpx.Client(transport=httpx.MockTransport(handler), base_url="http://den3d")
with Den3dClient(http=http) as den3d:
    den3d.recognize(cloud=sys.argv[1])                         # a .npy path
    den3d.recognize(cloud=open(sys.argv[1], "rb").read())      # .npy bytes
    den3d.recognize(cloud=b"\\0" * 12 * 40)                     # raw float32
    den3d.recognize(cloud=[[0.0, 1.0, 2.0]] * 40)               # rows of numbers
    den3d.recognize_batch([[[0.0, 1.0, 2.0]] * 40])             # rows of numbers
print(json.dumps({"seen": seen, "loaded": [m for m in ("numpy", "PIL") if m in sys.modules]}))
"""


def scripted() -> tuple[Den3dClient, list[httpx.Request]]:
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=RECOGNITION)

    http = httpx.Client(transport=httpx.MockTransport(handler), base_url="http://den3d")
    return Den3dClient(http=http), seen


def test_clouds_as_npy_files_bytes_and_rows_never_import_numpy(tmp_path: Path) -> None:
    cloud = tmp_path / "cloud.npy"
    np.save(cloud, np.zeros((40, 3), dtype=np.float32))
    out = subprocess.run(
        [sys.executable, "-c", NO_NUMPY, str(cloud), json.dumps(RECOGNITION)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["loaded"] == [], "den3d_client imported numpy or pillow by itself"
    assert got["seen"] == [
        ["/v1/recognize/cloud", "application/x-npy"],
        ["/v1/recognize/cloud", "application/x-npy"],
        ["/v1/recognize/cloud", "application/octet-stream"],
        ["/v1/recognize/cloud", "application/json"],
        ["/v1/recognize/batch", "application/json"],
    ]


def test_a_cloud_as_rows_of_numbers_is_sent_as_json_points() -> None:
    """``recognize(cloud=[[x, y, z], ...])`` and ``teach(..., cloud=rows)``: the JSON body
    the cloud routes accept, no numpy needed; a bad row is refused before anything is sent."""
    den3d, seen = scripted()
    den3d.recognize(cloud=[[0, 1, 2.5], (3.0, 4.0, 5.0)], top_k=2)
    request = seen[-1]
    assert request.url.path == "/v1/recognize/cloud" and request.url.params["top_k"] == "2"
    assert request.headers["content-type"] == "application/json"
    assert json.loads(request.content) == {"points": [[0.0, 1.0, 2.5], [3.0, 4.0, 5.0]]}
    with pytest.raises(ValueError, match="point 1 must be 3 numbers"):
        den3d.recognize(cloud=[[0.0, 1.0, 2.0], [1.0, 2.0]])
    with pytest.raises(ValueError, match="finite"):
        den3d.recognize(cloud=[[0.0, float("nan"), 2.0]])
    assert len(seen) == 1


def test_an_array_is_sent_as_npy_keeping_its_dtype_and_shape() -> None:
    client, seen = scripted()
    points = np.arange(120, dtype=np.float32).reshape(40, 3)
    client.recognize(cloud=points)
    assert seen[0].headers["Content-Type"] == "application/x-npy"
    back = np.load(io.BytesIO(seen[0].content))
    assert back.dtype == np.float32 and np.array_equal(back, points)


def test_batch_items_are_views_arrays_or_rows_of_three_numbers(tmp_path: Path) -> None:
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json={"items": []})

    http = httpx.Client(transport=httpx.MockTransport(handler), base_url="http://den3d")
    client = Den3dClient(http=http)
    views = synthetic_triplet(0)
    client.recognize_batch([views, np.ones((4, 3)), [(1, 2, 3), [4.5, 5, 6]]])
    items = json.loads(seen[0].content)["items"]
    assert len(items[0]["views"]) == 3
    assert items[1] == {"points": [[1.0, 1.0, 1.0]] * 4}
    assert items[2] == {"points": [[1.0, 2.0, 3.0], [4.5, 5.0, 6.0]]}
    with pytest.raises(ValueError, match=r"point 1 must be 3 numbers"):
        client.recognize_batch([[[1, 2, 3], [1, 2]]])
    with pytest.raises(ValueError, match=r"must be 3 finite numbers"):
        client.recognize_batch([[[1, 2, float("nan")]]])
    with pytest.raises(ValueError, match=r"must be \(N, 3\)"):
        client.recognize_batch([np.ones((4, 2))])
    assert len(seen) == 1  # refused before anything was sent


def test_pil_images_are_views_encoded_as_png() -> None:
    client, seen = scripted()
    images = [Image.open(io.BytesIO(v)) for v in synthetic_triplet(1)]
    client.recognize(images)
    body = seen[0].content
    assert seen[0].url.path == "/v1/recognize" and body.count(b"\x89PNG\r\n\x1a\n") == 3
