"""A ROS 1 node: ``sensor_msgs/PointCloud2`` in, den3d's answer out, and asking to be taught.

Each segmented object's cloud on ``~cloud`` (default ``/den3d/cloud``) is decoded to x, y, z
(``examples/pointcloud2.py``: any field layout, endianness, padding) and recognized with
``POST /v1/recognize/cloud`` through the light client. The answer goes out on ``~answer``
(``/den3d/answer``) as a ``std_msgs/String`` holding JSON::

    {"seq": 12, "frame_id": "camera", "points": 2048, "label": "mug", "known": true,
     "confidence": 0.93, "novelty": 0.41, "novelty_threshold": 1.0, "model_version": 3,
     "recognition_id": "...", "top_k": [["mug", 0.93], ["cup", 0.05]], "asked": false,
     "latency_ms": 18.2, "error": null}

When den3d does not know the object (``known: false``, or no model has been learned yet) the
node asks, as the paper's robot demo asks its teacher: a question goes out on ``~ask``
(``/den3d/ask``) and the cloud is kept. A label on ``~teach`` (``/den3d/teach``,
``std_msgs/String``) teaches the kept cloud (``POST /v1/teach/cloud``, with an Idempotency-Key
from the cloud's bytes and the label, so a repeated label stores nothing twice); with no
question open, a label that contradicts the last confident answer corrects it
(``POST /v1/correct``). What was taught goes out on ``~taught`` (``/den3d/taught``, JSON).

Clouds are taken one at a time, newest first (a subscriber queue of one): a robot wants the
answer about what it sees now, not a backlog. Server outages are answered with ``"error"`` and
the node goes on (the client already retried 429/503 with backoff).

    roscore &
    python examples/ros_bridge.py --url http://127.0.0.1:8000 --key "$DEN3D_API_KEY"

Needs ROS 1's Python packages (Debian: ``apt-get install ros-core python3-rospy
python3-sensor-msgs``; from a virtualenv, the system's ``/usr/lib/python3/dist-packages`` is
appended to the path when rospy is not importable otherwise), numpy and the light client
(``pip install ./clients/python``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

try:  # imported from the repository root (tests), or run as examples/ros_bridge.py
    from examples.pointcloud2 import CloudLayoutError, xyz_from_msg
except ModuleNotFoundError:
    from pointcloud2 import CloudLayoutError, xyz_from_msg  # type: ignore[no-redef]

try:
    from den3d_client import Den3dAPIError, Den3dClient, Den3dClientError, Recognition
except ModuleNotFoundError as exc:  # the light client (httpx)
    raise SystemExit(
        f"{Path(sys.argv[0]).name}: {exc}; install the light client with "
        "`pip install ./clients/python`"
    ) from exc

#: Where Debian installs ROS 1's Python packages (rospy, sensor_msgs, std_msgs).
SYSTEM_ROS_PYTHON = "/usr/lib/python3/dist-packages"

QUESTION = "I don't know this object. What is it?"

Publish = Callable[[dict[str, Any]], None]


def import_ros() -> tuple[Any, Any, Any]:
    """``rospy``, ``sensor_msgs.msg`` and ``std_msgs.msg``; from a virtualenv, Debian's
    dist-packages are appended to ``sys.path`` (after the venv's own packages)."""
    try:
        import rospy
    except ModuleNotFoundError:
        extra = os.environ.get("DEN3D_ROS_PYTHONPATH", SYSTEM_ROS_PYTHON)
        if extra not in sys.path:
            sys.path.append(extra)
        try:
            import rospy
        except ModuleNotFoundError as exc:
            raise SystemExit(
                f"{Path(sys.argv[0]).name}: {exc}; install ROS 1's Python packages "
                "(Debian: apt-get install ros-core python3-rospy python3-sensor-msgs)"
            ) from exc
    import sensor_msgs.msg
    import std_msgs.msg

    return rospy, sensor_msgs.msg, std_msgs.msg


def idempotency_key(cloud: bytes, label: str) -> str:
    digest = hashlib.sha256(cloud)
    digest.update(label.encode("utf-8"))
    return f"ros-bridge-{digest.hexdigest()[:32]}"


@dataclass
class Pending:
    """The cloud of the last question, kept until the teacher names it."""

    seq: int
    cloud: bytes  # raw little-endian float32 x, y, z


class BridgeCore:
    """What the node does with clouds and labels, without ROS: the node feeds it decoded
    points and labels; ``publish_*`` send JSON objects to the answer, ask and taught topics."""

    def __init__(
        self,
        client: Any,
        *,
        publish_answer: Publish,
        publish_ask: Publish,
        publish_taught: Publish,
        top_k: int = 3,
        wait: bool = False,
    ) -> None:
        self.client = client
        self.publish_answer = publish_answer
        self.publish_ask = publish_ask
        self.publish_taught = publish_taught
        self.top_k = top_k
        self.wait = wait
        self.pending: Pending | None = None
        self.last: Recognition | None = None
        self._lock = threading.Lock()  # a cloud and a label never interleave

    def on_cloud(self, points: np.ndarray, *, seq: int = 0, frame_id: str = "") -> dict[str, Any]:
        t0 = time.perf_counter()
        cloud = np.ascontiguousarray(points, dtype="<f4").tobytes()
        answer: dict[str, Any] = {
            "seq": seq,
            "frame_id": frame_id,
            "points": len(points),
            "label": None,
            "known": False,
            "confidence": None,
            "novelty": None,
            "novelty_threshold": None,
            "model_version": None,
            "recognition_id": None,
            "top_k": [],
            "asked": False,
            "error": None,
        }
        with self._lock:
            ask = False
            try:
                if len(points) == 0:
                    raise ValueError("the cloud holds no valid point")
                seen = self.client.recognize(cloud=cloud, top_k=self.top_k)
            except Den3dAPIError as exc:
                if exc.status == 409:  # no model yet: nothing is known, ask
                    ask = True
                else:
                    answer["error"] = f"{exc.status}: {exc.detail}"
            except (Den3dClientError, ValueError) as exc:
                answer["error"] = str(exc)
            else:
                self.last = seen
                answer.update(
                    label=seen.label,
                    known=seen.known,
                    confidence=seen.confidence,
                    novelty=seen.novelty,
                    novelty_threshold=seen.novelty_threshold,
                    model_version=seen.model_version,
                    recognition_id=seen.recognition_id,
                    top_k=[[s.label, s.score] for s in seen.top_k],
                )
                ask = not seen.known
            if ask:
                self.pending = Pending(seq, cloud)
                answer["asked"] = True
            answer["latency_ms"] = round((time.perf_counter() - t0) * 1000, 2)
            self.publish_answer(answer)
            if ask:
                self.publish_ask(
                    {
                        "seq": seq,
                        "frame_id": frame_id,
                        "question": QUESTION,
                        "guess": answer["label"],
                        "recognition_id": answer["recognition_id"],
                    }
                )
        return answer

    def on_label(self, label: str) -> dict[str, Any] | None:
        """The teacher's label: teaches the open question's cloud, or corrects the last
        confident answer it contradicts; anything else is ignored (returns None)."""
        label = label.strip()
        if not label:
            return None
        with self._lock:
            pending, last = self.pending, self.last
            out: dict[str, Any] = {"label": label, "error": None}
            try:
                if pending is not None:
                    accepted = self.client.teach(
                        label,
                        cloud=pending.cloud,
                        wait=self.wait,
                        idempotency_key=idempotency_key(pending.cloud, label),
                    )
                    self.pending = None
                    out.update(action="taught", seq=pending.seq)
                elif last is not None and last.known and last.label != label:
                    if last.recognition_id is None:
                        return None
                    accepted = self.client.correct(
                        last.recognition_id,
                        label,
                        wait=self.wait,
                        idempotency_key=f"ros-bridge-correct-{last.recognition_id}-{label}",
                    )
                    self.last = None
                    out.update(action="corrected", recognition_id=last.recognition_id)
                else:
                    return None
            except Den3dClientError as exc:
                out.update(action="failed", error=str(exc))
            else:
                out.update(
                    category=accepted.category,
                    examples_stored=accepted.examples_stored,
                    job_id=accepted.job_id,
                )
            self.publish_taught(out)
            return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", help="den3d's URL (default: $DEN3D_URL, else http://127.0.0.1:8000)")
    p.add_argument("--key", help="API key with the teach role (default: $DEN3D_API_KEY)")
    p.add_argument("--cloud-topic", default="/den3d/cloud", help="sensor_msgs/PointCloud2 in")
    p.add_argument("--answer-topic", default="/den3d/answer", help="std_msgs/String JSON out")
    p.add_argument("--ask-topic", default="/den3d/ask", help="questions out (std_msgs/String)")
    p.add_argument("--teach-topic", default="/den3d/teach", help="labels in (std_msgs/String)")
    p.add_argument("--taught-topic", default="/den3d/taught", help="what was taught (JSON)")
    p.add_argument("--top-k", type=int, default=3)
    p.add_argument("--wait", action="store_true", help="teach with wait=true (block on learning)")
    p.add_argument("--node-name", default="den3d_bridge")
    # rospy's remappings (name:=value) and its __name/__log arguments pass through.
    args, _ros = p.parse_known_args(argv)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    rospy, sensor_msgs, std_msgs = import_ros()
    rospy.init_node(args.node_name)

    def publisher(topic: str) -> Publish:
        pub = rospy.Publisher(topic, std_msgs.String, queue_size=10, latch=False)
        return lambda obj: pub.publish(std_msgs.String(data=json.dumps(obj)))

    client = Den3dClient(args.url, api_key=args.key)
    core = BridgeCore(
        client,
        publish_answer=publisher(args.answer_topic),
        publish_ask=publisher(args.ask_topic),
        publish_taught=publisher(args.taught_topic),
        top_k=args.top_k,
        wait=args.wait,
    )

    def on_cloud(msg: Any) -> None:
        try:
            points = xyz_from_msg(msg)
        except CloudLayoutError as exc:
            rospy.logwarn("den3d bridge: cloud %s refused: %s", msg.header.seq, exc)
            core.publish_answer({"seq": msg.header.seq, "error": f"bad cloud: {exc}"})
            return
        core.on_cloud(points, seq=int(msg.header.seq), frame_id=str(msg.header.frame_id))

    def on_label(msg: Any) -> None:
        core.on_label(str(msg.data))

    rospy.Subscriber(args.cloud_topic, sensor_msgs.PointCloud2, on_cloud, queue_size=1,
                     buff_size=2**24)  # fmt: skip
    rospy.Subscriber(args.teach_topic, std_msgs.String, on_label, queue_size=10)
    rospy.loginfo("den3d bridge: %s -> %s", args.cloud_topic, args.answer_topic)
    try:
        rospy.spin()
    finally:
        client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
