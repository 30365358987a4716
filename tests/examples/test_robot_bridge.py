"""The robot bridge and the client CLI against a real `den3d serve` on loopback.

The bridge runs from a venv holding only the light client (``tests/clients/light_venv.py``):
it must need nothing of the server package.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from den3d_client import Den3dClient
from examples.robot_bridge import Bridge, label_from_mapping
from models.evaluation.synthetic import instance_points
from tests.clients.light_venv import light_python, run_light
from tests.conftest import coil20_triplet
from tests.support.server import READ, Server

ROOT = Path(__file__).resolve().parents[2]
TEACH_KEY, READ_KEY = "e2e-teach-key-00001", "e2e-read-key-00001"
FAMILIES = ["chair", "torus", "mug"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("bridge-server")
    srv = Server(tmp / "den3d.db", tmp / "server.log")
    srv.start()
    yield srv
    srv.stop()


def run(
    cmd: list[str],
    *,
    env: dict[str, str] | None = None,
    stdin: str | None = None,
    timeout: float = 300,
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        cmd,
        cwd=ROOT,
        capture_output=True,
        text=True,
        input=stdin,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def test_bridge_teaches_what_it_does_not_know_and_then_recognizes_it(
    server: Server, tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    topic = tmp_path / "topic"
    made = run(
        [
            sys.executable,
            "examples/make_clouds.py",
            str(topic),
            "--families",
            ",".join(FAMILIES),
            "--instances",
            "3",
        ]
    )
    assert made.returncode == 0, made.stderr
    events_path = tmp_path / "events.jsonl"
    bridge = run_light(
        light_python(tmp_path_factory),
        [
            str(ROOT / "examples" / "robot_bridge.py"),
            str(topic),
            "--url",
            server.url,
            "--key",
            TEACH_KEY,
            "--labels",
            str(topic / "labels.json"),
            "--wait",
            "--rate",
            "20",
            "--events",
            str(events_path),
        ],
        cwd=tmp_path,
    )
    assert bridge.returncode == 0, bridge.stdout + bridge.stderr
    events = [json.loads(line) for line in events_path.read_text().splitlines()]
    assert len(events) == 9 and all(e["action"] != "error" for e in events), events
    # Cold start: no model, so the first two objects are taught (a head needs two categories).
    assert [(e["action"], e["taught"], e["label"]) for e in events[:2]] == [
        ("taught", "chair", None),
        ("taught", "torus", None),
    ]
    # The mug is new: taught when unknown, or corrected when confidently mistaken.
    assert events[2]["action"] in ("taught", "corrected") and events[2]["taught"] == "mug"
    # The last round: unseen instances of the three families, recognized by the learned head.
    last = events[6:]
    right = [e for e in last if e["label"] == e["file"].split("_")[1]]
    assert len(right) >= 2, last
    assert "summary: " in bridge.stdout and "[   0] 000_chair_0.npy" in bridge.stdout
    summary = json.loads(bridge.stdout.rsplit("summary: ", 1)[1].splitlines()[0])
    not_known = [e for e in events if not e["known"]]
    assert summary["unknown"] == len(not_known) >= 2  # the cold start's two at least
    lines = {
        e["frame"]: line
        for e in events
        for line in bridge.stdout.splitlines()
        if line.startswith(f"[{e['frame']:4d}] ")
    }
    for e in not_known:  # an unknown frame never reads as recognized, taught or not
        said = lines[e["frame"]]
        assert "no model yet" in said if e["label"] is None else "-> unknown, best guess" in said
    with Den3dClient(server.url, READ_KEY) as client:
        cats = {c.name: c.example_count for c in client.categories()}
        assert set(cats) == set(FAMILIES), cats
        taught = sum(e["action"] in ("taught", "corrected") for e in events)
        assert sum(cats.values()) == taught
        models = client.models()
        assert models.active_version is not None and len(models.versions) >= 2
        assert sorted(models.versions[0].categories) == sorted(FAMILIES)


def test_cli_recognize_and_teach_against_the_server(
    server: Server, tmp_path: Path, coil20: Path
) -> None:
    den3d = [sys.executable, "-m", "service.cli"]
    env = {"DEN3D_URL": server.url, "DEN3D_API_KEY": TEACH_KEY}
    views = [tmp_path / f"v{i}.png" for i in range(3)]
    for path, data in zip(views, coil20_triplet(coil20, 1, 0), strict=True):
        path.write_bytes(data)
    six = [str(p) for p in views] + [str(coil20 / f"obj2__{i}.png") for i in (0, 24, 48)]
    out = run([*den3d, "teach", "duck", *six[:3]], env=env)
    assert out.returncode == 0 and "stored 1 example of 'duck'" in out.stdout, out.stderr
    out = run([*den3d, "teach", "block", *six[3:], "--wait"], env=env)
    assert out.returncode == 0, out.stderr
    assert "succeeded: model v" in out.stdout and "is active" in out.stdout, out.stdout

    cloud = tmp_path / "cone.npy"
    np.save(cloud, instance_points("cone", 0, 0))
    out = run([*den3d, "teach", "cone", "--cloud", str(cloud), "--wait", "--json"], env=env)
    assert out.returncode == 0, out.stderr
    answer = json.loads(out.stdout)
    assert answer["category"] == "cone" and answer["job"]["status"] == "succeeded"

    # Flags win over the environment; the read key is enough to recognize.
    out = run(
        [*den3d, "recognize", *[str(p) for p in views], "--url", server.url, "--key", READ_KEY],
        env={"DEN3D_URL": "http://127.0.0.1:9"},
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] in ("duck", "unknown") and "top 3:" in out.stdout
    assert "recognition " in out.stdout
    np.save(cloud, instance_points("cone", 5, 0))
    out = run([*den3d, "recognize", "--cloud", str(cloud), "--json", "--top-k", "2"], env=env)
    assert out.returncode == 0, out.stderr
    seen = json.loads(out.stdout)
    assert len(seen["top_k"]) == 2 and seen["recognition_id"]
    r = httpx.get(
        f"{server.url}/v1/recognitions/{seen['recognition_id']}/views.png", headers=READ, timeout=10
    )
    assert r.status_code == 200 and r.content[:8] == b"\x89PNG\r\n\x1a\n"

    out = run([*den3d, "teach", "duck", *six[:3]], env={**env, "DEN3D_API_KEY": READ_KEY})
    assert out.returncode == 1 and "403 Forbidden" in out.stderr, out.stderr
    out = run([*den3d, "recognize", "--cloud", str(tmp_path / "missing.npy")], env=env)
    assert out.returncode == 2 and "missing.npy" in out.stderr
    out = run([*den3d, "recognize", *six[:2]], env=env)
    assert out.returncode == 2 and "expected 3 view images" in out.stderr
    out = run([*den3d, "recognize", *six[:3], "--url", "http://127.0.0.1:9"], env=env)
    assert out.returncode == 3 and "cannot reach the server" in out.stderr


# --------------------------------------------------------------------- bridge logic (no server)
def scripted_client(answers: list[httpx.Response]) -> tuple[Den3dClient, list[httpx.Request]]:
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return answers.pop(0)

    http = httpx.Client(transport=httpx.MockTransport(handler), base_url="http://den3d")
    return Den3dClient(http=http, sleep=lambda _: None), seen


def recognition(label: str, confidence: float, known: bool) -> httpx.Response:
    return httpx.Response(
        200,
        json={
            "label": label,
            "confidence": confidence,
            "known": known,
            "model_version": 3,
            "top_k": [{"label": label, "score": confidence}],
            "recognition_id": "rec-1",
            "timings_ms": {},
        },
    )


ACCEPTED = httpx.Response(202, json={"job_id": "j9", "category": "mug", "examples_stored": 1})


def test_interactive_bridge_prompts_for_unknowns_and_teaches_the_answer(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", instance_points("mug", 0, 0).astype(np.float32))
    client, seen = scripted_client([recognition("cup", 0.31, False), ACCEPTED])
    from examples.robot_bridge import prompt_teacher

    out = io.StringIO()
    bridge = Bridge(
        client, prompt_teacher(io.StringIO("mug\n"), out), correct=False, wait=False, out=out
    )
    event = bridge.handle(0, tmp_path / "a.npy")
    assert event.action == "taught" and event.taught == "mug" and event.job_id == "j9"
    assert "I don't know the object in a.npy (best guess 'cup' at 0.31)" in out.getvalue()
    teach = seen[1]
    assert teach.url.path == "/v1/teach/cloud" and teach.url.params["label"] == "mug"
    assert teach.headers["Idempotency-Key"].startswith("robot-bridge-")


def test_teacher_file_corrects_confident_mistakes_and_skips_when_it_has_no_label(
    tmp_path: Path,
) -> None:
    np.save(tmp_path / "007_mug_1.npy", instance_points("mug", 1, 0))
    labels = {"*_mug_*.npy": "mug"}
    client, seen = scripted_client(
        [recognition("cup", 0.9, True), ACCEPTED, recognition("cup", 0.2, False)]
    )
    bridge = Bridge(
        client,
        lambda f, _s: label_from_mapping(labels, f),
        correct=True,
        wait=True,
        out=io.StringIO(),
    )
    event = bridge.handle(0, tmp_path / "007_mug_1.npy")
    assert event.action == "corrected" and event.taught == "mug"
    assert json.loads(seen[1].content) == {"recognition_id": "rec-1", "label": "mug"}
    assert seen[1].url.params["wait"] == "true"
    np.save(tmp_path / "008_cone_0.npy", instance_points("cone", 0, 0))
    event = bridge.handle(1, tmp_path / "008_cone_0.npy")
    assert event.action == "unknown" and event.detail == "skipped" and len(seen) == 3


def test_an_unknown_frame_that_is_taught_is_printed_and_counted_as_unknown(
    tmp_path: Path,
) -> None:
    np.save(tmp_path / "012_chair_1.npy", instance_points("chair", 1, 0).astype(np.float32))
    np.save(tmp_path / "013_mug_1.npy", instance_points("mug", 1, 0).astype(np.float32))
    client, _ = scripted_client(
        [recognition("mug", 0.36, False), ACCEPTED, recognition("mug", 0.91, True)]
    )
    out = io.StringIO()
    bridge = Bridge(client, lambda f, _s: f.stem.split("_")[1], correct=False, wait=False, out=out)
    for frame, name in enumerate(("012_chair_1.npy", "013_mug_1.npy")):
        bridge.record(bridge.handle(frame, tmp_path / name))
    first, second = out.getvalue().splitlines()
    assert first == (
        "[   0] 012_chair_1.npy -> unknown, best guess mug (0.36, v3); taught 'chair' (job j9)"
    )
    assert second == "[   1] 013_mug_1.npy -> mug (0.91, v3)"
    summary = bridge.summary
    assert (summary.unknown, summary.taught, summary.recognized, summary.untaught) == (1, 1, 1, 0)


def test_label_mapping_prefers_exact_names_then_stems_then_globs() -> None:
    mapping = {"a.npy": "x", "b": "y", "c_*.npy": "z"}
    assert label_from_mapping(mapping, Path("a.npy")) == "x"
    assert label_from_mapping(mapping, Path("b.npy")) == "y"
    assert label_from_mapping(mapping, Path("c_12.npy")) == "z"
    assert label_from_mapping(mapping, Path("d.npy")) is None


def test_a_file_that_is_not_npy_is_an_error_event_and_nothing_is_sent(tmp_path: Path) -> None:
    (tmp_path / "junk.npy").write_bytes(b"not a cloud")
    client, seen = scripted_client([])
    bridge = Bridge(client, None, correct=False, wait=False, out=io.StringIO())
    event = bridge.handle(0, tmp_path / "junk.npy")
    assert event.action == "error" and event.detail == "unreadable: not a .npy file"
    assert seen == []
