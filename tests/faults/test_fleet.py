"""Two API replicas on one database: they follow the active version, and refuse broken heads."""

from __future__ import annotations

import functools
import subprocess
import sys
import time

import httpx
import pytest
from sqlalchemy import update

from models.backbone import Backbone
from models.den import DenHead
from storage import model_repository
from storage.db import make_engine, make_session_factory
from storage.tables import ModelVersion
from tests.faults.conftest import Fleet, Seeder, head_blob
from tests.faults.processes import TEST_ENV, multipart, synthetic_triplet, wait_until
from tests.service.conftest import ADMIN, READ

pytestmark = [pytest.mark.faults, pytest.mark.timeout(300)]

#: What the issue asks of a fleet: every replica serves a new active version within this.
FOLLOW_S = 2.0


def served(client: httpx.Client) -> int:
    r = client.post("/v1/recognize", files=multipart(synthetic_triplet(0, 4)), headers=READ)
    assert r.status_code == 200, r.text
    return int(r.json()["model_version"])


def follow_time(clients: list[httpx.Client], version: int, since: float) -> float:
    """Seconds from ``since`` until every replica answers with ``version``."""
    for client in clients:
        wait_until(
            functools.partial(serves, client, version),
            10,
            f"a replica to serve v{version}",
            every=0.05,
        )
    return time.monotonic() - since


def serves(client: httpx.Client, version: int) -> bool:
    return served(client) == version


def store_version(seeder: Seeder, blob: bytes, like: int, identity: str) -> int:
    """A version row written behind the API's back (a buggy tool, a bad restore...)."""
    engine = make_engine(seeder.database_url)
    try:
        with make_session_factory(engine).begin() as s:
            base = model_repository.get_version(s, like)
            row = model_repository.add_version(
                s,
                blob,
                backbone_identity=identity,
                categories=list(base.categories),
                hidden_sizes=list(base.hidden_sizes),
                params=base.params,
                parent_version=like,
            )
            return int(row.version)
    finally:
        engine.dispose()


def damage_in_storage(seeder: Seeder, version: int) -> int:
    """Flip the last 40 bytes of a stored head in place (bit rot, a bad restore): the blob is
    still well-formed safetensors, only its numbers changed, and its recorded SHA-256 is stale.
    The one UPDATE in the tests: it plays the disk, not a den3d component."""
    engine = make_engine(seeder.database_url)
    try:
        with make_session_factory(engine).begin() as s:
            head = bytes(model_repository.get_version(s, version).head)
            flipped = head[:-40] + bytes(b ^ 0xFF for b in head[-40:])
            s.execute(
                update(ModelVersion).where(ModelVersion.version == version).values(head=flipped)
            )
        return version
    finally:
        engine.dispose()


def point_at(seeder: Seeder, version: int) -> None:
    engine = make_engine(seeder.database_url)
    try:
        with make_session_factory(engine).begin() as s:
            model_repository.set_active(s, version, "test:rogue-writer")
    finally:
        engine.dispose()


def test_replicas_follow_the_active_version_within_2s(
    fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    seeder.teach(0)
    seeder.teach(1)
    v1 = seeder.learn()
    seeder.teach(2)
    v2 = seeder.learn()
    replicas = [fleet.api("api-a"), fleet.api("api-b")]
    clients = [r.client() for r in replicas]
    assert [served(c) for c in clients] == [v2, v2]

    # Roll back through replica A: B follows.
    t0 = time.monotonic()
    r = clients[0].post(f"/v1/models/{v1}/activate", headers=ADMIN)
    assert r.status_code == 200, r.text
    rollback_s = follow_time(clients, v1, t0)
    # A worker (here: this process) learns and activates a new version: both follow.
    seeder.teach(3)
    v3 = seeder.learn()  # returns right after the commit that moved the pointer
    learned_s = follow_time(clients, v3, time.monotonic())
    print(f"replicas followed a rollback in {rollback_s:.2f} s, a new version in {learned_s:.2f} s")
    assert rollback_s < FOLLOW_S and learned_s < FOLLOW_S
    for c in clients:
        c.close()


def test_corrupt_or_incompatible_heads_are_never_activated(
    fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    identity = backbone.identity
    seeder.teach(0)
    seeder.teach(1)
    good = seeder.learn()
    blob = head_blob(seeder.sessions(), good)
    foreign = DenHead.from_bytes(blob)
    foreign.backbone_identity = "mobilenet-v2:sha256=0123456789abcdef:views-v1:other"
    nan_head = DenHead.from_bytes(blob)
    nan_head.w2[0, 0] = float("nan")
    bad = {
        "garbage": store_version(seeder, b"\x00not a head at all" * 20, good, identity),
        "truncated": store_version(seeder, blob[: len(blob) // 2], good, identity),
        "damaged in storage": damage_in_storage(
            seeder, store_version(seeder, blob, good, identity)
        ),
        "NaN weights": store_version(seeder, nan_head.to_bytes(), good, identity),
        "foreign backbone": store_version(seeder, foreign.to_bytes(), good, identity),
    }
    api = fleet.api("api-a")
    client = api.client()
    for what, version in bad.items():
        r = client.post(f"/v1/models/{version}/activate", headers=ADMIN)
        assert r.status_code == 409, (what, r.text)
        assert "cannot be activated" in r.json()["detail"]
        models = client.get("/v1/models", headers=READ).json()
        assert models["active_version"] == good, what
    # Even a pointer moved behind the API's back never makes a replica load a bad head.
    for what, version in bad.items():
        point_at(seeder, version)
        time.sleep(1.0)  # two registry polls
        assert served(client) == good, what
        ready = client.get("/readyz").json()
        assert ready["active_version"] == good, (what, ready)
    assert "not activating version" in api.log()
    # The CLI refuses too, with a non-zero exit and a reason.
    point_at(seeder, good)
    cli = subprocess.run(
        [sys.executable, "-m", "service.cli", "models", "activate", str(bad["truncated"])],
        env={**api.env, **TEST_ENV},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert cli.returncode != 0 and "cannot be activated" in (cli.stderr + cli.stdout)
    assert client.get("/v1/models", headers=READ).json()["active_version"] == good
    client.close()
