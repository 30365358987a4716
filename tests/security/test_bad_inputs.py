"""Issue 16's bad-input battery over HTTP: odd images and hostile JSON get only 2xx/4xx.

Images that Pillow can represent in many ways (16-bit, palette with transparency, grey+alpha,
CMYK JPEG, interlaced/progressive, animated APNG/GIF, EXIF orientation values that do not
exist and EXIF blocks of every size) are posted to recognize and teach; JSON bodies of any
shape (hypothesis) are posted to every JSON route. The contract: never a 5xx, always a reason,
and the app keeps answering.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from tests.faults.processes import synthetic_triplet
from tests.service.conftest import TEACH, b64, multipart


def _save(image: Image.Image, fmt: str = "PNG", **kw: Any) -> bytes:
    buf = io.BytesIO()
    image.save(buf, format=fmt, **kw)
    return buf.getvalue()


def _exif(orientation: int, padding: int = 0) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation  # Orientation
    if padding:
        exif[0x010E] = "x" * padding  # ImageDescription: a large EXIF block
    return exif.tobytes()


def _odd_images() -> dict[str, bytes]:
    base = Image.radial_gradient("L").resize((64, 64))
    palette = base.convert("P")
    apng_frames = [base, base.rotate(90), base.rotate(180)]
    return {
        "16-bit grey": _save(base.convert("I;16")),
        "palette + tRNS": _save(palette, transparency=0),
        "palette, every entry transparent": _save(palette, transparency=bytes(256)),
        "grey + alpha": _save(Image.merge("LA", (base, base))),
        "RGBA fully transparent": _save(Image.new("RGBA", (64, 64), (255, 0, 0, 0))),
        "1-bit": _save(base.convert("1")),
        "APNG, 3 frames": _save(apng_frames[0], save_all=True, append_images=apng_frames[1:]),
        "animated GIF": _save(base, "GIF", save_all=True, append_images=apng_frames[1:]),
        "CMYK JPEG": _save(base.convert("CMYK"), "JPEG"),
        "progressive JPEG": _save(base.convert("RGB"), "JPEG", progressive=True),
        **{
            f"JPEG EXIF orientation {o}": _save(base.convert("RGB"), "JPEG", exif=_exif(o))
            for o in (0, 1, 5, 8, 9, 255, 65535)
        },
        "JPEG with a 60 KB EXIF": _save(base.convert("RGB"), "JPEG", exif=_exif(6, 60_000)),
        "PNG with EXIF orientation 7": _save(base, exif=_exif(7)),
        "tall sliver 16x400": _save(Image.new("L", (16, 400), 255)),
        "1x1": _save(Image.new("L", (1, 1), 255)),
    }


ODD = _odd_images()


@pytest.mark.parametrize("name", sorted(ODD))
def test_odd_images_get_an_answer_never_a_5xx(
    make_client: Callable[..., TestClient], name: str
) -> None:
    client = make_client()
    good = synthetic_triplet(1)
    views = [good[0], ODD[name], good[2]]
    teach = client.post("/v1/teach", data={"label": "cup"}, files=multipart(views), headers=TEACH)
    assert teach.status_code in (202, 413, 415, 422), (name, teach.text)
    if teach.status_code != 202:
        assert teach.json()["detail"]
        assert "view_1" in teach.json()["detail"], teach.text
    recognize = client.post("/v1/recognize", json={"views": b64(views)}, headers=TEACH)
    assert recognize.status_code in (409, 413, 415, 422), (name, recognize.text)
    assert client.get("/healthz").status_code == 200


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=5)
        | st.dictionaries(
            st.sampled_from(
                ["views", "label", "examples", "points", "top_k", "recognition_id", "x"]
            ),
            children,
            max_size=4,
        )
    ),
    max_leaves=30,
)

JSON_ROUTES = [
    "/v1/recognize",
    "/v1/teach",
    "/v1/correct",
    "/v1/recognize/cloud",
    "/v1/teach/cloud",
]


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(value=JSON_VALUES, route=st.sampled_from(JSON_ROUTES), depth=st.integers(0, 3000))
def test_any_json_body_gets_a_4xx_with_a_reason(
    make_client: Callable[..., TestClient], value: Any, route: str, depth: int
) -> None:
    client = _client(make_client)
    body = b"[" * depth + json.dumps(value, allow_nan=True).encode() + b"]" * depth
    r = client.post(route, content=body, headers={**TEACH, "Content-Type": "application/json"})
    assert 400 <= r.status_code < 500 or r.status_code in (200, 202), (route, r.text)
    if r.status_code >= 400:
        assert r.json()["detail"]


_CLIENTS: dict[int, TestClient] = {}


def _client(make_client: Callable[..., TestClient]) -> TestClient:
    """One app per test (hypothesis calls the body many times with the same fixture)."""
    key = id(make_client)
    if key not in _CLIENTS:
        _CLIENTS.clear()
        _CLIENTS[key] = make_client()
    return _CLIENTS[key]


@pytest.mark.parametrize(
    "points",
    [
        [[i / 100, 2 * i / 100, 3 * i / 100] for i in range(100)],  # a line: a dot end-on
        [[0.0, 0.0, 0.0]] * 50 + [[1.0, 2.0, 0.5]] * 50,  # two spots
        [[1.0, 1.0, 1.0]] * 100,  # one spot
    ],
)
def test_clouds_that_project_to_a_dot_are_422(
    make_client: Callable[..., TestClient], points: list[list[float]]
) -> None:
    client = make_client()
    r = client.post("/v1/teach/cloud?label=rod", json={"points": points}, headers=TEACH)
    assert r.status_code == 422, r.text
    assert "degenerate" in r.json()["detail"] or "pixel" in r.json()["detail"]
