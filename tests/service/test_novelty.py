"""Recognize says "I don't know" for objects never taught (issue 11), per version, calibrated.

COIL-20: a few objects are taught from six triplets around them (view indices 0, 4, ..., 20);
the same objects at the never-taught angles half-way between must mostly be known, and objects
never taught at all must mostly be unknown, from the first version on (two categories).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from tests.conftest import coil20_triplet
from tests.service.conftest import ADMIN, READ, TEACH, multipart, run_worker, service_of

TAUGHT = {"duck": 1, "block": 2, "car": 3, "cat": 4}
NEVER_TAUGHT = [5, 6, 7, 8, 9, 10, 11, 12]
TAUGHT_STARTS = range(0, 24, 4)  # six triplets around the object (a robot walks around it)
UNSEEN_STARTS = range(2, 24, 4)  # the angles half-way between: never taught


def _teach(client: TestClient, coil20: Path, label: str, obj: int) -> None:
    for start in TAUGHT_STARTS:
        r = client.post(
            "/v1/teach",
            data={"label": label},
            files=multipart(coil20_triplet(coil20, obj, start)),
            headers=TEACH,
        )
        assert r.status_code == 202, r.text


def _known(client: TestClient, coil20: Path, obj: int, starts: range) -> list[bool]:
    out = []
    for start in starts:
        r = client.post(
            "/v1/recognize", files=multipart(coil20_triplet(coil20, obj, start)), headers=READ
        )
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["novelty"] is not None and body["novelty_threshold"] is not None
        assert body["known"] == (body["novelty"] <= body["novelty_threshold"])
        assert body["top_k"]  # an unknown still ranks the taught labels ("is it a cup?")
        out.append(body["known"])
    return out


@pytest.mark.parametrize("taught", [2, 4])
def test_never_taught_objects_are_unknown_taught_ones_known(
    make_client: Callable[..., TestClient], coil20: Path, taught: int
) -> None:
    client = make_client(novelty_target_rate=0.05)
    labels = list(TAUGHT)[:taught]
    for label in labels:
        _teach(client, coil20, label, TAUGHT[label])
    run_worker(client)
    known_views = [
        k for label in labels for k in _known(client, coil20, TAUGHT[label], UNSEEN_STARTS)
    ]
    novel_views = [k for obj in NEVER_TAUGHT for k in _known(client, coil20, obj, range(0, 24, 6))]
    false_unknown = 1 - sum(known_views) / len(known_views)
    flagged = 1 - sum(novel_views) / len(novel_views)
    assert false_unknown <= 0.15, (false_unknown, flagged)
    assert flagged >= 0.7, (false_unknown, flagged)
    version = service_of(client).registry.current
    assert version is not None
    detail = client.get(f"/v1/models/{version.version}", headers=ADMIN).json()["novelty"]
    assert detail["calibrated"] and detail["target_false_unknown_rate"] == 0.05
    assert detail["calibration_rule"] == "split"
    assert detail["threshold"] == pytest.approx(
        client.post(
            "/v1/recognize", files=multipart(coil20_triplet(coil20, 1, 13)), headers=READ
        ).json()["novelty_threshold"]
    )


def test_the_calibration_rule_is_a_setting_shown_per_version(
    make_client: Callable[..., TestClient], coil20: Path
) -> None:
    client = make_client(novelty_calibration="leave-one-out")
    for label in list(TAUGHT)[:2]:
        _teach(client, coil20, label, TAUGHT[label])
    run_worker(client)
    version = service_of(client).registry.current
    assert version is not None
    detail = client.get(f"/v1/models/{version.version}", headers=ADMIN).json()["novelty"]
    assert detail["calibration_rule"] == "leave-one-out" and detail["calibrated"]


def test_the_ask_rate_is_reported(make_client: Callable[..., TestClient], coil20: Path) -> None:
    client = make_client()
    for label in ("duck", "block"):
        _teach(client, coil20, label, TAUGHT[label])
    run_worker(client)
    answers = _known(client, coil20, 1, UNSEEN_STARTS) + _known(client, coil20, 9, range(0, 24, 6))
    ready = client.get("/readyz").json()
    assert ready["recent_recognitions"] == len(answers)
    assert ready["recent_unknown_rate"] == pytest.approx(1 - sum(answers) / len(answers))
    text = client.get("/metrics").text
    assert f'den3d_recognitions_total{{known="false"}} {float(len(answers) - sum(answers))}' in text
