"""A ROS 1 node that plays sensor and teacher for tests/examples/test_ros_bridge.py.

It reads one JSON command a line on stdin and answers each with one JSON line on stdout:

* ``{"cmd": "cloud", "family": F, "instance": I}``: publishes that synthetic object's cloud as a
  ``sensor_msgs/PointCloud2`` (x, y, z float32 with an rgb field and padding: 20-byte points)
  and answers with the bridge's answer for it (matched by the header's ``frame_id``),
  re-publishing every 2 s until it comes (the first publications may reach no subscriber);
* ``{"cmd": "views", "family": F, "instance": I}``: publishes that object's three views (the
  orthographic depth views of its cloud, 128 x 128) as ``sensor_msgs/Image`` on the three
  image topics (argv[1], comma-separated), one stamp for all three: view 0 ``rgb8``, view 1
  ``bgr8`` with 5 bytes of row padding, view 2 ``mono8`` with 3; answers as for a cloud.
  ``"encoding": E`` publishes view 1 in ``E`` instead (a refused encoding: the answer carries
  the bridge's ``error``);
* ``{"cmd": "teach", "label": L}``: publishes the label and answers what the bridge taught;
* ``{"cmd": "rate", "family": F, "instance": I, "frames": N}`` (``"input": "views"`` for
  triplets): publishes N clouds one after the other, each after the previous answer, and
  answers ``{"frames": N, "seconds": S}``;
* ``{"cmd": "quit"}``.

Every wait has a deadline; a missed one answers ``{"error": ...}``.
"""

from __future__ import annotations

import itertools
import json
import queue
import sys
import time
from typing import Any

import numpy as np

from den3d_ros.bridge import IMAGE_TOPICS, import_ros
from den3d_ros.image import encode_image
from models.evaluation.synthetic import instance_points
from models.views import orthographic_views

WAIT_S = 60.0


#: The published clouds' point layout: x, y, z float32, an rgb field and 4 bytes of padding.
POINT_LAYOUT = np.dtype(
    {
        "names": ["x", "y", "z", "rgb"],
        "formats": ["<f4", "<f4", "<f4", "<u4"],
        "offsets": [0, 4, 8, 12],
        "itemsize": 20,
    }
)


class DriverNode:
    """The driver's topics: clouds, views and labels out; the bridge's answers, questions and
    teaches in."""

    def __init__(self, rospy: Any, sensor_msgs: Any, std_msgs: Any, image_topics: list[str]):
        self.rospy, self.sensor_msgs, self.std_msgs = rospy, sensor_msgs, std_msgs
        self.answers: queue.Queue[dict[str, Any]] = queue.Queue()
        self.taught: queue.Queue[dict[str, Any]] = queue.Queue()
        self.asks: list[dict[str, Any]] = []

        def json_into(sink: Any) -> Any:
            return lambda m: sink(json.loads(m.data))

        self.subscribers = [
            rospy.Subscriber("/den3d/answer", std_msgs.String, json_into(self.answers.put)),
            rospy.Subscriber("/den3d/taught", std_msgs.String, json_into(self.taught.put)),
            rospy.Subscriber("/den3d/ask", std_msgs.String, json_into(self.asks.append)),
        ]
        self.clouds = rospy.Publisher("/den3d/cloud", sensor_msgs.PointCloud2, queue_size=1)
        self.labels = rospy.Publisher("/den3d/teach", std_msgs.String, queue_size=10)
        self.cameras = [rospy.Publisher(t, sensor_msgs.Image, queue_size=3) for t in image_topics]
        self.tokens = itertools.count()
        field = sensor_msgs.PointField
        self.fields = [
            field("x", 0, field.FLOAT32, 1),
            field("y", 4, field.FLOAT32, 1),
            field("z", 8, field.FLOAT32, 1),
            field("rgb", 12, field.UINT32, 1),
        ]

    def connected(self, wait_s: float) -> bool:
        """Whether every topic is connected to the bridge, both ways, within ``wait_s``."""
        topics = [*self.subscribers, self.clouds, self.labels, *self.cameras]
        deadline = time.monotonic() + wait_s
        while any(t.get_num_connections() < 1 for t in topics):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    def cloud_message(self, points: np.ndarray, token: str) -> Any:
        packed = np.zeros(len(points), dtype=POINT_LAYOUT)
        for i, axis in enumerate("xyz"):
            packed[axis] = points[:, i]
        packed["rgb"] = 0x808080
        msg = self.sensor_msgs.PointCloud2(
            height=1,
            width=len(points),
            fields=self.fields,
            is_bigendian=False,
            point_step=20,
            row_step=20 * len(points),
            data=packed.tobytes(),
            is_dense=True,
        )
        msg.header.frame_id = token
        msg.header.stamp = self.rospy.Time.now()
        return msg

    def image_messages(self, views: np.ndarray, token: str, encoding: str | None) -> list[Any]:
        """Views 0, 1, 2 as rgb8, ``encoding`` (default bgr8) and mono8, one stamp for all."""
        stamp = self.rospy.Time.now()
        out = []
        for i, (view, enc, pad) in enumerate(
            zip(views, ["rgb8", encoding or "bgr8", "mono8"], [0, 5, 3], strict=True)
        ):
            if enc in ("rgb8", "bgr8", "mono8"):
                data, step = encode_image(view, enc)
                data, step = encode_image(view, enc, step=step + pad)
            else:  # a refused encoding: 4 bytes a pixel, say
                data, step = bytes(4 * view.size), 4 * view.shape[1]
            msg = self.sensor_msgs.Image(height=view.shape[0], width=view.shape[1], encoding=enc,
                                         is_bigendian=0, step=step, data=data)  # fmt: skip
            msg.header.frame_id = token if i == 0 else f"{token}-cam{i}"
            msg.header.stamp = stamp
            out.append(msg)
        return out

    def answer_for(
        self,
        points: np.ndarray,
        *,
        republish: bool = True,
        views: np.ndarray | None = None,
        encoding: str = "",
    ) -> dict[str, Any]:
        """The answer for a cloud of ``points``, or for ``views`` (3, H, W) when given."""
        token = f"probe-{next(self.tokens)}"
        if views is not None:
            msgs = self.image_messages(views, token, encoding)
        else:
            msgs = [self.cloud_message(points, token)]
        end = time.monotonic() + WAIT_S
        while time.monotonic() < end:
            if views is not None:
                for camera, msg in zip(self.cameras, msgs, strict=True):
                    camera.publish(msg)
            else:
                self.clouds.publish(msgs[0])
            resend = time.monotonic() + (2.0 if republish else WAIT_S)
            while time.monotonic() < min(resend, end):
                try:
                    got = self.answers.get(timeout=0.05)
                except queue.Empty:
                    continue
                if got.get("frame_id") == token:
                    return got
        return {"error": f"no answer for {token}"}

    def seen(self, points: np.ndarray, views: np.ndarray | None, encoding: str) -> dict[str, Any]:
        """The answer for one object, once the question it asked (if any) has arrived too."""
        out = self.answer_for(points, views=views, encoding=encoding)
        if out.get("asked"):  # the question follows the answer on its own topic
            end = time.monotonic() + 10.0
            while time.monotonic() < end and not any(
                a["frame_id"] == out["frame_id"] for a in self.asks
            ):
                time.sleep(0.02)
        out["asks_seen"] = len(self.asks)
        return out

    def rate(self, points: np.ndarray, views: np.ndarray | None, frames: int) -> dict[str, Any]:
        """``frames`` objects one after the other, each after the previous answer."""
        self.answer_for(points, views=views)  # warm: connections made, keep-alive HTTP open
        t0 = time.perf_counter()
        got = [self.answer_for(points, republish=False, views=views) for _ in range(frames)]
        seconds = time.perf_counter() - t0
        errors = [g for g in got if g.get("error")]
        return {"frames": len(got), "seconds": seconds, "errors": errors[:3]}

    def teach(self, label: str) -> dict[str, Any]:
        self.labels.publish(self.std_msgs.String(data=label))
        try:
            return self.taught.get(timeout=WAIT_S)
        except queue.Empty:
            return {"error": f"nothing taught for {label!r}"}

    def handle(self, cmd: dict[str, Any]) -> dict[str, Any]:
        """The answer to one command other than ``quit``."""
        if cmd["cmd"] in ("cloud", "views", "rate"):
            points = instance_points(cmd["family"], cmd["instance"], view=0).astype(np.float32)
            as_views = cmd["cmd"] == "views" or cmd.get("input") == "views"
            views = orthographic_views(points) if as_views else None
            if cmd["cmd"] == "rate":
                return self.rate(points, views, int(cmd["frames"]))
            return self.seen(points, views, cmd.get("encoding", ""))
        if cmd["cmd"] == "teach":
            return self.teach(cmd["label"])
        return {"error": f"unknown command {cmd['cmd']!r}"}


def main() -> int:
    image_topics = sys.argv[1].split(",") if len(sys.argv) > 1 else list(IMAGE_TOPICS)
    rospy, sensor_msgs, std_msgs = import_ros()
    rospy.init_node("den3d_test_driver", disable_signals=True)
    node = DriverNode(rospy, sensor_msgs, std_msgs, image_topics)
    if not node.connected(WAIT_S):
        print(json.dumps({"error": "the bridge never subscribed"}), flush=True)
        return 1
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["cmd"] == "quit":
            break
        print(json.dumps(node.handle(cmd)), flush=True)
    rospy.signal_shutdown("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
