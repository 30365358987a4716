"""A ROS 1 node that plays sensor and teacher for tests/examples/test_ros_bridge.py.

It reads one JSON command a line on stdin and answers each with one JSON line on stdout:

* ``{"cmd": "cloud", "family": F, "instance": I}``: publishes that synthetic object's cloud as a
  ``sensor_msgs/PointCloud2`` (x, y, z float32 with an rgb field and padding: 20-byte points)
  and answers with the bridge's answer for it (matched by the header's ``frame_id``),
  re-publishing every 2 s until it comes (the first publications may reach no subscriber);
* ``{"cmd": "teach", "label": L}``: publishes the label and answers what the bridge taught;
* ``{"cmd": "rate", "family": F, "instance": I, "frames": N}``: publishes N clouds one after
  the other, each after the previous answer, and answers ``{"frames": N, "seconds": S}``;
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

from examples.ros_bridge import import_ros
from models.evaluation.synthetic import instance_points

WAIT_S = 60.0


def main() -> int:
    rospy, sensor_msgs, std_msgs = import_ros()
    rospy.init_node("den3d_test_driver", disable_signals=True)
    answers: queue.Queue[dict[str, Any]] = queue.Queue()
    taught: queue.Queue[dict[str, Any]] = queue.Queue()
    asks: list[dict[str, Any]] = []

    def json_into(sink: Any) -> Any:
        return lambda m: sink(json.loads(m.data))

    subscribers = [
        rospy.Subscriber("/den3d/answer", std_msgs.String, json_into(answers.put)),
        rospy.Subscriber("/den3d/taught", std_msgs.String, json_into(taught.put)),
        rospy.Subscriber("/den3d/ask", std_msgs.String, json_into(asks.append)),
    ]
    clouds = rospy.Publisher("/den3d/cloud", sensor_msgs.PointCloud2, queue_size=1)
    labels = rospy.Publisher("/den3d/teach", std_msgs.String, queue_size=10)
    topics = [*subscribers, clouds, labels]
    deadline = time.monotonic() + WAIT_S
    while any(t.get_num_connections() < 1 for t in topics):  # both ways connected to the bridge
        if time.monotonic() > deadline:
            print(json.dumps({"error": "the bridge never subscribed"}), flush=True)
            return 1
        time.sleep(0.05)
    tokens = itertools.count()
    field = sensor_msgs.PointField
    fields = [
        field("x", 0, field.FLOAT32, 1),
        field("y", 4, field.FLOAT32, 1),
        field("z", 8, field.FLOAT32, 1),
        field("rgb", 12, field.UINT32, 1),
    ]

    def message(points: np.ndarray, token: str) -> Any:
        layout = np.dtype(
            {
                "names": ["x", "y", "z", "rgb"],
                "formats": ["<f4", "<f4", "<f4", "<u4"],
                "offsets": [0, 4, 8, 12],
                "itemsize": 20,
            }
        )
        packed = np.zeros(len(points), dtype=layout)
        for i, axis in enumerate("xyz"):
            packed[axis] = points[:, i]
        packed["rgb"] = 0x808080
        msg = sensor_msgs.PointCloud2(
            height=1,
            width=len(points),
            fields=fields,
            is_bigendian=False,
            point_step=20,
            row_step=20 * len(points),
            data=packed.tobytes(),
            is_dense=True,
        )
        msg.header.frame_id = token
        msg.header.stamp = rospy.Time.now()
        return msg

    def answer_for(points: np.ndarray, *, republish: bool = True) -> dict[str, Any]:
        token = f"probe-{next(tokens)}"
        msg = message(points, token)
        end = time.monotonic() + WAIT_S
        while time.monotonic() < end:
            clouds.publish(msg)
            resend = time.monotonic() + (2.0 if republish else WAIT_S)
            while time.monotonic() < min(resend, end):
                try:
                    got = answers.get(timeout=0.05)
                except queue.Empty:
                    continue
                if got.get("frame_id") == token:
                    return got
        return {"error": f"no answer for {token}"}

    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["cmd"] == "quit":
            break
        if cmd["cmd"] in ("cloud", "rate"):
            points = instance_points(cmd["family"], cmd["instance"], view=0).astype(np.float32)
        if cmd["cmd"] == "cloud":
            out = answer_for(points)
            if out.get("asked"):  # the question follows the answer on its own topic
                end = time.monotonic() + 10.0
                while time.monotonic() < end and not any(
                    a["frame_id"] == out["frame_id"] for a in asks
                ):
                    time.sleep(0.02)
            out["asks_seen"] = len(asks)
        elif cmd["cmd"] == "rate":
            answer_for(points)  # warm: connections made, a keep-alive HTTP connection open
            t0 = time.perf_counter()
            got = [answer_for(points, republish=False) for _ in range(int(cmd["frames"]))]
            seconds = time.perf_counter() - t0
            errors = [g for g in got if g.get("error")]
            out = {"frames": len(got), "seconds": seconds, "errors": errors[:3]}
        elif cmd["cmd"] == "teach":
            labels.publish(std_msgs.String(data=cmd["label"]))
            try:
                out = taught.get(timeout=WAIT_S)
            except queue.Empty:
                out = {"error": f"nothing taught for {cmd['label']!r}"}
        else:
            out = {"error": f"unknown command {cmd['cmd']!r}"}
        print(json.dumps(out), flush=True)
    rospy.signal_shutdown("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
