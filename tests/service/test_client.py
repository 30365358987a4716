"""The Python client: typed results against the real app, and its retry/idempotency rules."""

from __future__ import annotations

import asyncio
import io
import json
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from email.utils import format_datetime
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from models.evaluation.synthetic import instance_points
from service.api.schemas import ModelVersionDetail, Recognition, TeachAccepted
from service.cli.client import (
    AsyncDen3dClient,
    Den3dAPIError,
    Den3dClient,
    Den3dConnectionError,
    RetryPolicy,
    retry_after_s,
)
from tests.conftest import coil20_triplet
from tests.service.conftest import run_worker

TEACH_KEY, ADMIN_KEY, READ_KEY = "teach-key-0000-0001", "admin-key-0000-0001", "read-key-0000-0001"


def test_every_method_returns_the_server_models(
    client: TestClient, coil20: Path, tmp_path: Path
) -> None:
    den3d = Den3dClient(api_key=ADMIN_KEY, http=client)
    with pytest.raises(Den3dAPIError) as caught:
        den3d.recognize(coil20_triplet(coil20, 1, 0))
    assert caught.value.status == 409 and "teach at least two" in caught.value.problem.detail

    # views as bytes (multipart), several examples (JSON), file paths, and a point cloud
    first = den3d.teach("duck", coil20_triplet(coil20, 1, 0))
    assert isinstance(first, TeachAccepted) and first.examples_stored == 1
    several = den3d.teach("duck", examples=[coil20_triplet(coil20, 1, i) for i in (3, 6)])
    assert several.examples_stored == 2
    paths = [coil20 / f"obj3__{i}.png" for i in (0, 24, 48)]
    den3d.teach("car", paths)
    den3d.teach("car", examples=[coil20_triplet(coil20, 3, i) for i in (3, 6)])
    run_worker(client)
    job = den3d.wait_for_job(several.job_id, timeout_s=5)
    assert job.status == "succeeded"
    assert [j.id for j in den3d.jobs(limit=10)][-1] == first.job_id

    seen = den3d.recognize([coil20 / f"obj3__{i}.png" for i in (10, 34, 58)], top_k=2)
    assert isinstance(seen, Recognition) and seen.label == "car" and len(seen.top_k) == 2
    png = den3d.recognition_views(seen.recognition_id or "")
    assert Image.open(io.BytesIO(png)).size == (3 * 128, 128)
    fixed = den3d.correct(seen.recognition_id or "", "car")
    assert fixed.category == "car"

    np.save(tmp_path / "torus.npy", instance_points("torus", 0, 0))
    den3d.teach("torus", cloud=tmp_path / "torus.npy")
    den3d.teach("torus", cloud=instance_points("torus", 1, 0))  # an array
    raw = np.ascontiguousarray(instance_points("torus", 2, 0), "<f4").tobytes()
    den3d.teach("torus", cloud=raw)  # raw float32 bytes
    run_worker(client)
    assert den3d.recognize(cloud=instance_points("torus", 7, 0)).label == "torus"

    models = den3d.models()
    assert models.active_version == 2 and [v.version for v in models.versions] == [2, 1]
    detail = den3d.activate(1)
    assert isinstance(detail, ModelVersionDetail) and detail.active and detail.version == 1
    assert den3d.model(2).active is False
    counts = {c.name: c.example_count for c in den3d.categories()}
    assert counts == {"duck": 3, "car": 4, "torus": 3}  # 3 + 3 + the correction
    assert den3d.health().status == "ok" and den3d.ready().active_version == 1

    with pytest.raises(Den3dAPIError) as caught:
        Den3dClient(api_key=READ_KEY, http=client).activate(2)
    assert caught.value.status == 403 and "admin" in caught.value.detail
    with pytest.raises(Den3dAPIError) as caught:
        Den3dClient(api_key="no-such-key-at-all", http=client).models()
    assert caught.value.status == 401
    with pytest.raises(Den3dAPIError) as caught:
        den3d.model(99)
    assert caught.value.status == 404 and caught.value.problem.instance == "/v1/models/99"


def test_async_client_against_the_real_app(client: TestClient, coil20: Path) -> None:
    async def scenario() -> None:
        transport = httpx.ASGITransport(app=client.app)
        async with httpx.AsyncClient(transport=transport, base_url="http://den3d") as http:
            den3d = AsyncDen3dClient(api_key=TEACH_KEY, http=http)
            for label, obj in (("duck", 1), ("car", 3)):
                accepted = await den3d.teach(
                    label, examples=[coil20_triplet(coil20, obj, i) for i in range(0, 12, 2)]
                )
                assert accepted.examples_stored == 6
            await asyncio.to_thread(run_worker, client)
            seen = await den3d.recognize(coil20_triplet(coil20, 1, 4))  # a taught triplet
            assert seen.label == "duck" and seen.model_version == 1, seen
            assert sorted(c.name for c in await den3d.categories()) == ["car", "duck"]
            with pytest.raises(Den3dAPIError) as caught:
                await den3d.activate(1)  # teach < admin
            assert caught.value.status == 403

    asyncio.run(scenario())


# --------------------------------------------------------------------- retry rules (no server)
PROBLEM = {
    "type": "about:blank",
    "title": "Service unavailable",
    "status": 503,
    "detail": "database unavailable",
    "instance": "/v1/teach",
}
ACCEPTED = {"job_id": "j1", "category": "mug", "examples_stored": 1}


def scripted(
    answers: list[httpx.Response | Exception],
) -> tuple[httpx.MockTransport, list[httpx.Request]]:
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        answer = answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer

    return httpx.MockTransport(handler), seen


def make(
    answers: list[httpx.Response | Exception], **kw: object
) -> tuple[Den3dClient, list[httpx.Request], list[float]]:
    transport, seen = scripted(answers)
    waits: list[float] = []
    http = httpx.Client(transport=transport, base_url="http://den3d")
    client = Den3dClient(api_key="k" * 10, http=http, sleep=waits.append, **kw)  # type: ignore[arg-type]
    return client, seen, waits


def problem(status: int, retry_after: str | None = None) -> httpx.Response:
    headers = {"Retry-After": retry_after} if retry_after is not None else {}
    return httpx.Response(status, json={**PROBLEM, "status": status}, headers=headers)


def test_teach_retries_503_honouring_retry_after_with_one_idempotency_key() -> None:
    client, seen, waits = make(
        [problem(503, "2"), problem(429, "1"), httpx.Response(202, json=ACCEPTED)]
    )
    result = client.teach("mug", cloud=np.random.rand(50, 3))
    assert result.job_id == "j1" and waits == [2.0, 1.0]
    keys = {r.headers["Idempotency-Key"] for r in seen}
    assert len(seen) == 3 and len(keys) == 1 and keys.pop().startswith("den3d-client-")
    assert all(r.headers["Authorization"] == "Bearer " + "k" * 10 for r in seen)
    assert seen[0].headers["Content-Type"] == "application/x-npy"
    # The next call is a new request: a new key.
    client2, seen2, _ = make([httpx.Response(202, json=ACCEPTED)])
    client2.teach("mug", cloud=np.random.rand(50, 3))
    assert seen2[0].headers["Idempotency-Key"] not in {r.headers["Idempotency-Key"] for r in seen}


def test_backoff_without_retry_after_grows_and_gives_up_with_the_problem() -> None:
    policy = RetryPolicy(attempts=4, backoff_s=0.5, max_backoff_s=1.5)
    client, seen, waits = make([problem(503)] * 4, retry=policy)
    with pytest.raises(Den3dAPIError) as caught:
        client.models()
    assert caught.value.status == 503 and caught.value.detail == "database unavailable"
    assert len(seen) == 4 and len(waits) == 3
    for wait, base in zip(waits, (0.5, 1.0, 1.5), strict=True):
        assert base * 0.5 <= wait <= base


def test_no_retry_on_client_errors_or_on_a_retry_after_beyond_the_cap() -> None:
    client, seen, waits = make([problem(422)])
    with pytest.raises(Den3dAPIError) as caught:
        client.teach("mug", [b"a", b"b", b"c"])
    assert caught.value.status == 422 and len(seen) == 1 and waits == []
    client, seen, waits = make([problem(503, "3600")])
    with pytest.raises(Den3dAPIError):
        client.recognize(cloud=np.random.rand(50, 3))
    assert len(seen) == 1 and waits == []


def test_connection_failures_are_retried_then_raised_as_a_typed_error() -> None:
    down = httpx.ConnectError("connection refused")
    client, seen, waits = make([down, httpx.Response(200, json={"status": "ok"})])
    assert client.health().status == "ok" and len(waits) == 1
    client, seen, _ = make([down] * 4)
    with pytest.raises(Den3dConnectionError, match="connection refused"):
        client.health()
    assert len(seen) == 4


def test_non_problem_error_bodies_still_raise_a_problem() -> None:
    client, _, _ = make([httpx.Response(502, text="<html>bad gateway</html>")])
    with pytest.raises(Den3dAPIError) as caught:
        client.models()
    assert caught.value.status == 502 and "bad gateway" in caught.value.detail


def test_retry_after_accepts_seconds_and_http_dates() -> None:
    now = datetime(2026, 1, 1, tzinfo=UTC)
    assert retry_after_s("7") == 7.0
    assert retry_after_s(format_datetime(now + timedelta(seconds=30), usegmt=True), now) == 30.0
    assert retry_after_s(format_datetime(now - timedelta(seconds=30), usegmt=True), now) == 0.0
    assert retry_after_s("soon") is None and retry_after_s(None) is None


def test_argument_errors_are_raised_before_any_request() -> None:
    client, seen, _ = make([])
    with pytest.raises(ValueError, match="exactly one of"):
        client.recognize()
    with pytest.raises(ValueError, match="exactly one of"):
        client.teach("mug", [b"a", b"b", b"c"], cloud=np.zeros((40, 3)))
    with pytest.raises(ValueError, match="exactly 3 images"):
        client.recognize([b"a", b"b"])
    assert seen == []


def test_explicit_idempotency_key_and_wait_use_the_long_timeout() -> None:
    client, seen, _ = make([httpx.Response(200, json=ACCEPTED)], timeout_s=3, wait_timeout_s=99)
    client.correct("rec-1", "mug", wait=True, idempotency_key="robot-1-correct-7")
    assert seen[0].headers["Idempotency-Key"] == "robot-1-correct-7"
    assert seen[0].url.params["wait"] == "true"
    assert json.loads(seen[0].content) == {"recognition_id": "rec-1", "label": "mug"}
    assert seen[0].extensions["timeout"]["read"] == 99


def test_url_and_key_default_to_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DEN3D_URL", "http://robot-hub:9000/")
    monkeypatch.setenv("DEN3D_API_KEY", "env-key-123")
    with Den3dClient() as client:
        assert client.url == "http://robot-hub:9000" and client.api_key == "env-key-123"
    monkeypatch.delenv("DEN3D_URL")
    with Den3dClient(api_key="") as client:
        assert client.url == "http://127.0.0.1:8000" and client.api_key is None


def test_async_retries_share_the_rules() -> None:
    answers: list[httpx.Response | Exception] = [
        problem(503, "1"),
        httpx.Response(202, json=ACCEPTED),
    ]
    transport, seen = scripted(answers)
    waits: list[float] = []

    async def fake_sleep(s: float) -> None:
        waits.append(s)

    async def scenario() -> TeachAccepted:
        async with httpx.AsyncClient(transport=transport, base_url="http://den3d") as http:
            client = AsyncDen3dClient(http=http, sleep=fake_sleep)
            return await client.teach("mug", examples=[[b"a", b"b", b"c"]])

    assert asyncio.run(scenario()).job_id == "j1"
    assert waits == [1.0] and len({r.headers["Idempotency-Key"] for r in seen}) == 1


def test_changes_of_what_den3d_knows_through_the_client(client: TestClient, coil20: Path) -> None:
    """Issue 12's routes through the typed client, against the real app (in-process worker)."""
    den3d = Den3dClient(api_key=ADMIN_KEY, http=client)
    taught = {"duck": 1, "coffee mug": 3, "toy car": 4, "cat": 5}
    for label, obj in taught.items():
        den3d.teach(label, examples=[coil20_triplet(coil20, obj, i) for i in range(0, 10, 2)])
    run_worker(client)
    assert sorted(den3d.models().versions[0].categories) == sorted(taught)

    # Recent recognitions, a correction, and undoing it.
    seen = den3d.recognize(coil20_triplet(coil20, 3, 11))
    assert seen.recognition_id is not None
    recent = den3d.recognitions(limit=5)
    assert recent[0].id == seen.recognition_id and recent[0].known == seen.known
    assert recent[0].views_url == f"/v1/recognitions/{seen.recognition_id}/views.png"
    den3d.correct(seen.recognition_id, "toy car")
    stored = [e for e in den3d.category_examples("toy car").examples if e.recognition_id]
    assert [e.recognition_id for e in stored] == [seen.recognition_id]
    undone = den3d.forget_correction(seen.recognition_id)
    assert undone.change.kind == "forget_examples" and undone.change.example_ids == [stored[0].id]
    assert not undone.replayed

    # A category's examples and their views (a name with a space, percent-encoded).
    listed = den3d.category_examples("coffee mug", limit=3, offset=1)
    assert listed.category == "coffee mug" and listed.total == 5 and len(listed.examples) == 3
    views = listed.examples[0].views_url
    assert views == f"/v1/examples/{listed.examples[0].id}/views.png"
    png = den3d.example_views(listed.examples[0].id)
    assert Image.open(io.BytesIO(png)).size == (3 * 128, 128)

    # Forget one example, rename, merge, forget a category; idempotent when asked again.
    one = den3d.forget_example(listed.examples[0].id)
    assert one.change.kind == "forget_examples" and one.change.category == "coffee mug"
    renamed = den3d.rename_category("coffee mug", "mug")
    assert (renamed.change.kind, renamed.change.target) == ("rename", "mug")
    with pytest.raises(Den3dAPIError) as caught:
        den3d.rename_category("duck", "mug")
    assert caught.value.status == 409
    merged = den3d.merge_category("toy car", "mug")
    assert (merged.change.kind, merged.change.target) == ("merge", "mug")
    forgot = den3d.forget_category("cat", purge=True)
    assert forgot.change.purge and forgot.change.examples_affected == 5
    again = den3d.forget_category("cat", purge=True)
    assert again.replayed and again.change.id == forgot.change.id
    with pytest.raises(Den3dAPIError) as caught:
        den3d.forget_category("no such thing")
    assert caught.value.status == 404
    changes = den3d.changes(limit=10)
    assert [c.kind for c in changes] == [
        "forget_category",
        "merge",
        "rename",
        "forget_examples",
        "forget_examples",
    ]
    run_worker(client)
    active = den3d.model(den3d.models().active_version or 0)
    assert sorted(active.categories) == ["duck", "mug"]
    assert {c.id for c in active.changes} >= {forgot.change.id, merged.change.id}
    assert all(c.applied_version is not None for c in den3d.changes(limit=10))

    # A read key may look but not change; discard refuses the active version.
    reader = Den3dClient(api_key=READ_KEY, http=client)
    assert reader.changes(limit=1)[0].id == forgot.change.id
    with pytest.raises(Den3dAPIError) as caught:
        reader.forget_category("duck")
    assert caught.value.status == 403
    with pytest.raises(Den3dAPIError) as caught:
        den3d.discard(active.version)
    assert caught.value.status == 409 and "is active" in caught.value.detail
    old = den3d.discard(1)
    assert old.decision == "discarded" and not old.active


def test_a_category_name_with_a_slash_reaches_its_route(client: TestClient, coil20: Path) -> None:
    den3d = Den3dClient(api_key=ADMIN_KEY, http=client)
    for label, obj in (("cup/large", 1), ("cup/small", 3), ("bowl", 4)):
        den3d.teach(label, examples=[coil20_triplet(coil20, obj, i) for i in range(0, 6, 2)])
    run_worker(client)
    assert den3d.category_examples("cup/large").total == 3
    assert den3d.rename_category("cup/small", "cup (small)").change.target == "cup (small)"
    assert den3d.forget_category("cup/large").change.category == "cup/large"


def test_undoing_a_correction_keeps_every_other_category(
    make_client: Callable[..., TestClient], coil20: Path
) -> None:
    """The page's review loop: a wrong-looking recognition corrected into a new category, the
    candidate it made discarded, the correction undone; the categories taught before stay."""
    client = make_client(promotion_policy="manual")
    den3d = Den3dClient(api_key=ADMIN_KEY, http=client)
    for label, obj in (("duck", 1), ("block", 2)):
        den3d.teach(label, examples=[coil20_triplet(coil20, obj, s) for s in range(0, 20, 2)])
        run_worker(client)
    den3d.teach("car", coil20_triplet(coil20, 3, 0))
    run_worker(client)
    assert den3d.model(2).decision == "candidate"
    den3d.activate(2)
    seen = den3d.recognize(coil20_triplet(coil20, 4, 5))
    den3d.correct(seen.recognition_id or "", "cat")
    run_worker(client)
    assert den3d.model(3).categories == ["block", "duck", "car", "cat"]
    den3d.discard(3)
    den3d.forget_correction(seen.recognition_id or "")
    run_worker(client)
    active = den3d.model(den3d.models().active_version or 0)
    assert active.version == 4 and sorted(active.categories) == ["block", "car", "duck"]


def test_a_rename_asked_for_while_a_change_is_being_learned_loses_nothing(
    client: TestClient, coil20: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """As an operator clicking quickly in the page: undo an example, then rename another
    category while the worker is still learning the first change."""
    import service.learning.worker

    den3d = Den3dClient(api_key=ADMIN_KEY, http=client)
    for label, obj in (("duck", 1), ("block", 2), ("car", 3)):
        den3d.teach(label, examples=[coil20_triplet(coil20, obj, s) for s in range(0, 8, 2)])
    run_worker(client)
    example = den3d.category_examples("car").examples[0].id
    den3d.forget_example(example)
    fired: list[str] = []

    class RenameMeanwhile(service.learning.worker.DatabaseRehearsal):
        """The worker's store: the rename lands just as the job reads what is stored."""

        def sample(self, quota: dict[str, int], seed: int) -> dict[str, np.ndarray]:
            if not fired:
                fired.append(den3d.rename_category("block", "wooden block").change.kind)
            return super().sample(quota, seed)

    monkeypatch.setattr(service.learning.worker, "DatabaseRehearsal", RenameMeanwhile)
    run_worker(client)
    assert fired == ["rename"]
    assert all(c.applied_version is not None for c in den3d.changes())
    active = den3d.model(den3d.models().active_version or 0)
    assert sorted(active.categories) == ["car", "duck", "wooden block"], active.categories
