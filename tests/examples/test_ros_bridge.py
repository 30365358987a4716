"""den3d-ros's bridge node (clients/ros) against a real roscore and a real ``den3d serve``, all
on loopback.

roscore, the bridge node (``den3d-ros-bridge`` from a fresh venv holding only den3d-client and
den3d-ros: tests/examples/ros_venv.py) and a driver node (tests/examples/ros_driver.py: sensor
and teacher) run as processes. The driver publishes taught and untaught synthetic objects,
as ``sensor_msgs/PointCloud2`` clouds or as view triplets on three ``sensor_msgs/Image``
topics (one test each, each with its own server), and teaches through the label topic when the
bridge asks. Skips when ROS 1 is not installed, saying so; ``DEN3D_TEST_REQUIRE_ROS=1`` makes
that a failure.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import sys
import xmlrpc.client
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from den3d_ros.bridge import ROS_PACKAGES, SYSTEM_ROS_PYTHON
from tests.clients.light_venv import light_env
from tests.examples.ros_helpers import ros_venv
from tests.faults.processes import ApiProcess, free_port, serving, wait_until
from tests.service.conftest import READ
from tests.support.db import sqlite_url

ROOT = Path(__file__).resolve().parents[2]
TEACH_KEY = "teach-key-0000-0001"
REQUIRE_ROS_ENV = "DEN3D_TEST_REQUIRE_ROS"
TAUGHT = ("chair", "torus")
IMAGE_TOPICS = "/cam0/image,/cam1/image,/cam2/image"


def _ros_missing() -> str | None:
    if shutil.which("roscore") is None:
        return "roscore is not installed"
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "from den3d_ros.bridge import import_ros, import_message_filters as m; import_ros(); "
            "assert m(), 'message_filters does not import'",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    if probe.returncode != 0:
        return f"rospy / sensor_msgs do not import: {probe.stderr.strip()[-300:]}"
    return None


@pytest.fixture(scope="module")
def ros_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    missing = _ros_missing()
    if missing is not None:
        reason = (
            f"ROS 1 MISSING: {missing} (Debian: apt-get install {ROS_PACKAGES}); "
            f"the ROS bridge's end-to-end test did NOT run"
        )
        if os.environ.get(REQUIRE_ROS_ENV, "").strip().lower() in ("1", "true", "yes"):
            pytest.fail(reason)
        pytest.skip(reason)
    home = tmp_path_factory.mktemp("ros")
    port = free_port()
    env = {
        **os.environ,
        "ROS_MASTER_URI": f"http://127.0.0.1:{port}",
        "ROS_IP": "127.0.0.1",
        "ROS_HOME": str(home),
        "ROS_LOG_DIR": str(home / "log"),
        "DEN3D_ROS_PYTHONPATH": SYSTEM_ROS_PYTHON,
    }
    env.pop("ROS_HOSTNAME", None)
    with (home / "roscore.log").open("wb") as log:
        core = subprocess.Popen(
            ["roscore", "-p", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT
        )
    master = xmlrpc.client.ServerProxy(env["ROS_MASTER_URI"])

    def up() -> bool:
        assert core.poll() is None, (home / "roscore.log").read_text()[-3000:]
        try:
            reply: Any = master.getSystemState("/den3d_test")
            code, _msg, state = reply
        except OSError:
            return False
        return code == 1 and any(topic == "/rosout" for topic, _ in state[1])

    try:
        wait_until(up, 60, "roscore", every=0.2)
        yield env
    finally:
        stop(core)


def stop(proc: subprocess.Popen[Any]) -> None:
    """SIGTERM, then SIGKILL after 20 s."""
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


class Driver:
    """The driver node as a subprocess: one JSON command in, one JSON answer out."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.log = log
        with log.open("wb") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "tests.examples.ros_driver", IMAGE_TOPICS],
                cwd=ROOT,
                env=env,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=err,
                text=True,
            )

    def __call__(
        self, timeout: float = 120.0, allow_error: bool = False, **cmd: Any
    ) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        assert ready, (
            f"driver gave no answer to {cmd} in {timeout} s\n{self.log.read_text()[-3000:]}"
        )
        line = self.proc.stdout.readline()
        assert line, f"driver exited\n{self.log.read_text()[-3000:]}"
        out: dict[str, Any] = json.loads(line)
        assert allow_error or not out.get("error"), (cmd, out)
        return out

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
                self.proc.stdin.close()
                self.proc.wait(timeout=20)
            except (subprocess.TimeoutExpired, BrokenPipeError):
                self.proc.kill()
                self.proc.wait(timeout=10)


def _learned(client: httpx.Client) -> int | None:
    """The active version once every queued job is done and it knows both taught families."""
    jobs = client.get("/v1/jobs", params={"limit": 100}, headers=READ).json()["jobs"]
    if any(j["status"] in ("queued", "running") for j in jobs):
        return None
    active = client.get("/v1/models", headers=READ).json()["active_version"]
    if active is None:
        return None
    categories = client.get(f"/v1/models/{active}", headers=READ).json()["categories"]
    return int(active) if set(TAUGHT) <= set(categories) else None


@contextmanager
def bridge_node(bin_dir: Path, url: str, env: dict[str, str], log_path: Path) -> Iterator[None]:
    """``den3d-ros-bridge`` from the den3d-ros venv, on the test's roscore."""
    node_env = {**light_env(), **{k: v for k, v in env.items() if k.startswith(("ROS", "DEN3D"))}}
    with log_path.open("wb") as log:
        bridge = subprocess.Popen(
            [str(bin_dir / "den3d-ros-bridge"), "--url", url, "--key", TEACH_KEY,
             "--image-topics", IMAGE_TOPICS],
            env=node_env, cwd=log_path.parent, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        yield
    finally:
        stop(bridge)


@pytest.mark.parametrize("kind", ["cloud", "views"])
def test_the_bridge_asks_is_taught_over_ros_and_recognizes_what_it_sees(
    kind: str,
    ros_env: dict[str, str],
    tmp_path: Path,
    tmp_path_factory: pytest.TempPathFactory,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``cloud``: PointCloud2 messages; ``views``: three Image topics (rgb8, padded bgr8,
    padded mono8), one stamp a triplet. Taught and recognized the same way."""
    bin_dir = ros_venv(tmp_path_factory)
    api = ApiProcess(
        "api",
        database_url=sqlite_url(tmp_path),
        log_dir=tmp_path,
        env={"DEN3D_START_WORKER": "true"},
    )
    with (
        serving(api),
        api.client() as client,
        bridge_node(bin_dir, api.url, ros_env, tmp_path / "bridge.log"),
    ):
        driver = Driver(ros_env, tmp_path / "driver.log")
        try:
            _teach_when_asked(driver, kind)
            version = _answers_from_learned_version(client, driver, kind)
            _recognizes_held_out_objects(driver, kind, version)
            _teaches_an_untaught_object(driver, kind)
            if kind == "views":
                _answers_an_unread_encoding_with_the_reason(driver)
            _answers_one_object_after_the_other(driver, kind, capsys)
        finally:
            driver.close()


def _teach_when_asked(driver: Driver, kind: str) -> None:
    """Teaching: the bridge asks (no model yet, or "I don't know"), the teacher answers; a
    confident mistake is corrected instead."""
    asked = 0
    for instance in range(4):
        for family in TAUGHT:
            answer = driver(cmd=kind, family=family, instance=instance)
            assert answer["input"] == kind and answer["error"] is None, answer
            if kind == "cloud":
                assert answer["points"] > 100, answer
            else:
                assert answer["views"] == ["128x128 rgb8", "128x128 bgr8", "128x128 mono8"]
            if answer["asked"]:
                asked += 1
                assert answer["asks_seen"] >= asked
                taught = driver(cmd="teach", label=family)
                assert taught["action"] == "taught" and taught["category"] == family
                assert taught["input"] == kind and taught["examples_stored"] == 1
            elif answer["label"] != family:
                taught = driver(cmd="teach", label=family)
                assert taught["action"] == "corrected", taught
    assert asked >= 2  # the cold start: nothing is known before two categories


def _answers_from_learned_version(client: httpx.Client, driver: Driver, kind: str) -> int:
    """The version that learned both families, once the bridge answers from it."""
    version = wait_until(lambda: _learned(client), 240, "learning both families", 0.5)
    wait_until(  # the replica refreshes its head every few seconds
        lambda: driver(cmd=kind, family="chair", instance=9)["model_version"] == version,
        60,
        f"the bridge's answers from version {version}",
        0.5,
    )
    return version


def _recognizes_held_out_objects(driver: Driver, kind: str, version: int) -> None:
    """Held-out objects of the taught families (see tests/service/test_cloud.py: a head learned
    from 4 objects a family is not certain on every new instance)."""
    for family in TAUGHT:
        right = 0
        for instance in (9, 10, 11):
            answer = driver(cmd=kind, family=family, instance=instance)
            assert answer["model_version"] == version, answer
            assert isinstance(answer["known"], bool) and answer["recognition_id"]
            assert isinstance(answer["novelty"], float)
            assert answer["top_k"][0][0] == answer["label"]
            right += answer["label"] == family and answer["known"]
        assert right >= 2, (family, right)


def _teaches_an_untaught_object(driver: Driver, kind: str) -> None:
    """An untaught object: asked about ("I don't know"), or confidently mistaken and
    corrected; either way the bridge teaches "mug" (from what it kept: the same views)."""
    answer = driver(cmd=kind, family="mug", instance=0)
    assert answer["label"] in TAUGHT
    taught = driver(cmd="teach", label="mug")
    assert taught["action"] == ("taught" if answer["asked"] else "corrected"), taught
    assert taught["category"] == "mug" and taught["examples_stored"] == 1


def _answers_an_unread_encoding_with_the_reason(driver: Driver) -> None:
    """A view in an encoding the bridge does not read: answered with the reason, and the node
    goes on."""
    bad = driver(cmd="views", family="chair", instance=9, encoding="32FC1", allow_error=True)
    assert "bad image" in bad["error"] and "floating-point" in bad["error"], bad
    assert driver(cmd="views", family="chair", instance=9)["error"] is None


def _answers_one_object_after_the_other(
    driver: Driver, kind: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Throughput: one object after the other, each after the previous answer."""
    rate = driver(cmd="rate", input=kind, family="chair", instance=10, frames=30, timeout=300)
    assert rate["frames"] == 30 and not rate["errors"], rate
    fps = rate["frames"] / rate["seconds"]
    what = (
        f"{driver(cmd='cloud', family='chair', instance=10)['points']}-point clouds"
        if kind == "cloud"
        else "view triplets of 3 x 128 x 128 images (rgb8, bgr8, mono8)"
    )
    with capsys.disabled():
        print(f"\nros bridge: {fps:.1f} frames/s publish -> answer, {what}")
    assert fps > 1.0
