"""den3d-ros-bridge: a ROS 1 node putting den3d on a robot's topics, and asking to be taught.

Two inputs, each answered on ``--answer-topic`` (``/den3d/answer``) as a ``std_msgs/String``
holding JSON:

* a segmented object's ``sensor_msgs/PointCloud2`` on ``--cloud-topic`` (``/den3d/cloud``),
  decoded to x, y, z (:mod:`den3d_ros.pointcloud2`: any field layout, endianness, padding) and
  recognized with ``POST /v1/recognize/cloud``;
* three views of one object, ``sensor_msgs/Image`` on the three ``--image-topics``
  (``/den3d/view_0``, ``/den3d/view_1``, ``/den3d/view_2``), paired by header stamp within
  ``--image-slop`` seconds (``message_filters.ApproximateTimeSynchronizer``), decoded
  (:mod:`den3d_ros.image`: rgb8, bgr8, mono8 and more; other encodings are refused with the
  reason) and recognized as a view triplet with ``POST /v1/recognize``.

An answer::

    {"input": "cloud", "seq": 12, "frame_id": "camera", "stamp": 1766570000.25,
     "points": 2048, "label": "mug", "known": true, "confidence": 0.93, "novelty": 0.41,
     "novelty_threshold": 1.0, "model_version": 3, "recognition_id": "...",
     "top_k": [["mug", 0.93], ["cup", 0.05]], "asked": false, "latency_ms": 18.2,
     "error": null}

(a triplet's answer has ``"input": "views"`` and ``"views": ["640x480 rgb8", ...]`` instead of
``points``; ``seq``, ``frame_id`` and ``stamp`` are view 0's header's).

When den3d does not know the object (``known: false``, or no model has been learned yet) the
node asks, as the paper's robot demo asks its teacher: a question goes out on ``--ask-topic``
(``/den3d/ask``) and the cloud or the three views are kept. A label on ``--teach-topic``
(``/den3d/teach``, ``std_msgs/String``) teaches what was kept (``POST /v1/teach/cloud`` or
``POST /v1/teach`` with the same views, with an Idempotency-Key from their bytes and the label,
so a repeated label stores nothing twice); with no question open, a label that contradicts the
last confident answer corrects it (``POST /v1/correct``). What was taught goes out on
``--taught-topic`` (``/den3d/taught``, JSON).

Objects are taken one at a time, newest first: a robot wants the answer about what it sees
now, not a backlog (clouds: a subscriber queue of one; triplets: a slot holding the newest
paired triplet, replaced when a newer one pairs before it is answered). Server outages are
answered with ``"error"`` and the node goes on (the client already retried 429/503).

    roscore &
    den3d-ros-bridge --url http://127.0.0.1:8000 --key "$DEN3D_API_KEY"

Needs ROS 1's Python packages (Debian: ``apt-get install ros-core python3-rospy
python3-sensor-msgs python3-message-filters``; from a virtualenv, the system's
``/usr/lib/python3/dist-packages`` is appended to the path when rospy is not importable
otherwise), numpy and the light client (den3d-client).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from den3d_ros.image import ImageEncodingError, image_from_msg, png
from den3d_ros.pointcloud2 import CloudLayoutError, xyz_from_msg

try:
    from den3d_client import Den3dAPIError, Den3dClient, Den3dClientError, Recognition
except ModuleNotFoundError as exc:  # the light client (httpx)
    raise SystemExit(
        f"{Path(sys.argv[0]).name}: {exc}; install the light client with "
        "`pip install ./clients/python`"
    ) from exc

#: Where Debian installs ROS 1's Python packages (rospy, sensor_msgs, std_msgs).
SYSTEM_ROS_PYTHON = "/usr/lib/python3/dist-packages"
#: The Debian packages the node needs.
ROS_PACKAGES = "ros-core python3-rospy python3-sensor-msgs python3-message-filters"

QUESTION = "I don't know this object. What is it?"
IMAGE_TOPICS = ("/den3d/view_0", "/den3d/view_1", "/den3d/view_2")

Publish = Callable[[dict[str, Any]], None]


def _system_path() -> None:
    extra = os.environ.get("DEN3D_ROS_PYTHONPATH", SYSTEM_ROS_PYTHON)
    if extra not in sys.path:
        sys.path.append(extra)


def import_ros() -> tuple[Any, Any, Any]:
    """``rospy``, ``sensor_msgs.msg`` and ``std_msgs.msg``; from a virtualenv, Debian's
    dist-packages are appended to ``sys.path`` (after the venv's own packages)."""
    try:
        import rospy
    except ModuleNotFoundError:
        _system_path()
        try:
            import rospy
        except ModuleNotFoundError as exc:
            raise SystemExit(
                f"{Path(sys.argv[0]).name}: {exc}; install ROS 1's Python packages "
                f"(Debian: apt-get install {ROS_PACKAGES})"
            ) from exc
    import sensor_msgs.msg
    import std_msgs.msg

    return rospy, sensor_msgs.msg, std_msgs.msg


def import_message_filters() -> Any:
    """ROS 1's ``message_filters`` (Debian: python3-message-filters), or None if missing."""
    try:
        import message_filters
    except ModuleNotFoundError:
        _system_path()
        try:
            import message_filters
        except ModuleNotFoundError:
            return None
    return message_filters


def idempotency_key(payload: Sequence[bytes], label: str) -> str:
    digest = hashlib.sha256()
    for part in payload:
        digest.update(hashlib.sha256(part).digest())
    digest.update(label.encode("utf-8"))
    return f"ros-bridge-{digest.hexdigest()[:32]}"


@dataclass
class Pending:
    """What the last question was about, kept until the teacher names it: a cloud (raw
    little-endian float32 x, y, z) or three PNG views."""

    seq: int
    cloud: bytes | None = None
    views: list[bytes] | None = None

    @property
    def payload(self) -> list[bytes]:
        return [self.cloud] if self.cloud is not None else list(self.views or [])


class BridgeCore:
    """What the node does with clouds, view triplets and labels, without ROS: the node feeds
    it decoded points, decoded views and labels; ``publish_*`` send JSON objects to the answer,
    ask and taught topics."""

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
        self._lock = threading.Lock()  # an object and a label never interleave

    def on_cloud(
        self, points: np.ndarray, *, seq: int = 0, frame_id: str = "", stamp: float = 0.0
    ) -> dict[str, Any]:
        """Recognize one object's (N, 3) points; publishes and returns the answer."""
        cloud = np.ascontiguousarray(points, dtype="<f4").tobytes()
        answer = self._answer("cloud", seq, frame_id, stamp)
        answer["points"] = len(points)
        empty = "the cloud holds no valid point" if len(points) == 0 else None
        return self._recognize(
            answer,
            Pending(seq, cloud=cloud),
            lambda: self.client.recognize(cloud=cloud, top_k=self.top_k),
            empty,
        )

    def on_views(
        self,
        views: Sequence[np.ndarray],
        *,
        seq: int = 0,
        frame_id: str = "",
        stamp: float = 0.0,
        encodings: Sequence[str] = (),
    ) -> dict[str, Any]:
        """Recognize one object from three decoded views (``(H, W)`` grey or ``(H, W, 3)`` RGB
        uint8, see :mod:`den3d_ros.image`); publishes and returns the answer."""
        if len(views) != 3:
            raise ValueError(f"a view triplet is 3 images, got {len(views)}")
        encoded = [png(v) for v in views]
        answer = self._answer("views", seq, frame_id, stamp)
        answer["views"] = [
            f"{v.shape[1]}x{v.shape[0]}" + (f" {e}" if e else "")
            for v, e in zip(views, [*encodings, "", "", ""][:3], strict=True)
        ]
        return self._recognize(
            answer,
            Pending(seq, views=encoded),
            lambda: self.client.recognize(views=encoded, top_k=self.top_k),
            None,
        )

    @staticmethod
    def _answer(kind: str, seq: int, frame_id: str, stamp: float) -> dict[str, Any]:
        return {
            "input": kind,
            "seq": seq,
            "frame_id": frame_id,
            "stamp": stamp,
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

    def _recognize(
        self,
        answer: dict[str, Any],
        pending: Pending,
        recognize: Callable[[], Recognition],
        refused: str | None,
    ) -> dict[str, Any]:
        t0 = time.perf_counter()
        with self._lock:
            ask = False
            try:
                if refused is not None:
                    raise ValueError(refused)
                seen = recognize()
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
                self.pending = pending
                answer["asked"] = True
            answer["latency_ms"] = round((time.perf_counter() - t0) * 1000, 2)
            self.publish_answer(answer)
            if ask:
                self.publish_ask(
                    {
                        "input": answer["input"],
                        "seq": answer["seq"],
                        "frame_id": answer["frame_id"],
                        "stamp": answer["stamp"],
                        "question": QUESTION,
                        "guess": answer["label"],
                        "recognition_id": answer["recognition_id"],
                    }
                )
        return answer

    def on_label(self, label: str) -> dict[str, Any] | None:
        """The teacher's label: teaches the open question's cloud or views, or corrects the
        last confident answer it contradicts; anything else is ignored (returns None)."""
        label = label.strip()
        if not label:
            return None
        with self._lock:
            pending, last = self.pending, self.last
            out: dict[str, Any] = {"label": label, "error": None}
            try:
                if pending is not None:
                    key = idempotency_key(pending.payload, label)
                    if pending.cloud is not None:
                        accepted = self.client.teach(
                            label, cloud=pending.cloud, wait=self.wait, idempotency_key=key
                        )
                    else:
                        accepted = self.client.teach(
                            label, views=pending.views, wait=self.wait, idempotency_key=key
                        )
                    self.pending = None
                    out.update(
                        action="taught",
                        seq=pending.seq,
                        input="cloud" if pending.cloud is not None else "views",
                    )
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


class Newest:
    """A slot holding the newest item, for a worker thread: :meth:`put` replaces what was not
    taken yet (counted in :attr:`dropped`), :meth:`take` waits for an item or ``timeout``."""

    def __init__(self) -> None:
        self._item: Any = None
        self._full = False
        self._cond = threading.Condition()
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._cond:
            self.dropped += self._full
            self._item, self._full = item, True
            self._cond.notify()

    def take(self, timeout: float) -> Any:
        with self._cond:
            if not self._cond.wait_for(lambda: self._full, timeout):
                return None
            item, self._item, self._full = self._item, None, False
            return item


def stamp_s(header: Any) -> float:
    """A header's stamp in seconds (ROS 1 ``rospy.Time``)."""
    stamp = header.stamp
    return float(stamp.secs) + float(stamp.nsecs) * 1e-9


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="den3d-ros-bridge", description=(__doc__ or "").split("\n\n")[0]
    )
    p.add_argument("--url", help="den3d's URL (default: $DEN3D_URL, else http://127.0.0.1:8000)")
    p.add_argument("--key", help="API key with the teach role (default: $DEN3D_API_KEY)")
    p.add_argument("--cloud-topic", default="/den3d/cloud", help="sensor_msgs/PointCloud2 in")
    p.add_argument(
        "--image-topics",
        default=None,
        help="three sensor_msgs/Image topics, comma-separated: the views of one object "
        f"(default: {','.join(IMAGE_TOPICS)}; '' turns view triplets off)",
    )
    p.add_argument(
        "--image-slop",
        type=float,
        default=0.05,
        help="seconds the three views' header stamps may differ and still pair (default 0.05)",
    )
    p.add_argument(
        "--image-queue",
        type=int,
        default=5,
        help="unpaired images kept a topic while waiting for the other views (default 5)",
    )
    p.add_argument("--answer-topic", default="/den3d/answer", help="std_msgs/String JSON out")
    p.add_argument("--ask-topic", default="/den3d/ask", help="questions out (std_msgs/String)")
    p.add_argument("--teach-topic", default="/den3d/teach", help="labels in (std_msgs/String)")
    p.add_argument("--taught-topic", default="/den3d/taught", help="what was taught (JSON)")
    p.add_argument("--top-k", type=int, default=3)
    p.add_argument("--wait", action="store_true", help="teach with wait=true (block on learning)")
    p.add_argument("--node-name", default="den3d_bridge")
    # rospy's remappings (name:=value) and its __name/__log arguments pass through.
    args, _ros = p.parse_known_args(argv)
    if args.image_topics is None:
        args.image_topics_given = False
        args.image_topics = list(IMAGE_TOPICS)
    else:
        args.image_topics_given = True
        args.image_topics = [t.strip() for t in args.image_topics.split(",") if t.strip()]
        if len(args.image_topics) not in (0, 3):
            p.error(f"--image-topics names 3 topics (or none), got {len(args.image_topics)}")
    if args.image_slop <= 0 or args.image_queue < 1:
        p.error("--image-slop must be positive and --image-queue at least 1")
    return args


def _message_filters(args: argparse.Namespace) -> Any:
    """ROS 1's message_filters when view triplets are on, else None. Without it, asked-for
    ``--image-topics`` stop the node; the default ones are turned off (said once it logs)."""
    message_filters: Any = import_message_filters() if args.image_topics else None
    if args.image_topics and message_filters is None:
        if args.image_topics_given:
            raise SystemExit(
                "den3d-ros-bridge: --image-topics needs ROS 1's message_filters "
                "(Debian: apt-get install python3-message-filters)"
            )
        args.image_topics = []
    return message_filters


def _publisher(rospy: Any, std_msgs: Any, topic: str) -> Publish:
    """Publishes an object as JSON in a ``std_msgs/String`` on ``topic``."""
    pub = rospy.Publisher(topic, std_msgs.String, queue_size=10, latch=False)
    return lambda obj: pub.publish(std_msgs.String(data=json.dumps(obj)))


def _subscribe_clouds_and_labels(
    rospy: Any, sensor_msgs: Any, std_msgs: Any, core: BridgeCore, args: argparse.Namespace
) -> None:
    """Clouds on ``--cloud-topic`` to ``core.on_cloud`` (a cloud it cannot decode is answered
    with the reason), labels on ``--teach-topic`` to ``core.on_label``."""

    def on_cloud(msg: Any) -> None:
        header = msg.header
        try:
            points = xyz_from_msg(msg)
        except CloudLayoutError as exc:
            rospy.logwarn("den3d bridge: cloud %s refused: %s", header.seq, exc)
            core.publish_answer(
                {"input": "cloud", "seq": header.seq, "frame_id": str(header.frame_id),
                 "stamp": stamp_s(header), "error": f"bad cloud: {exc}"}
            )  # fmt: skip
            return
        core.on_cloud(
            points, seq=int(header.seq), frame_id=str(header.frame_id), stamp=stamp_s(header)
        )

    def on_label(msg: Any) -> None:
        core.on_label(str(msg.data))

    rospy.Subscriber(args.cloud_topic, sensor_msgs.PointCloud2, on_cloud, queue_size=1,
                     buff_size=2**24)  # fmt: skip
    rospy.Subscriber(args.teach_topic, std_msgs.String, on_label, queue_size=10)
    rospy.loginfo("den3d bridge: %s -> %s", args.cloud_topic, args.answer_topic)


def _answer_triplets(rospy: Any, core: BridgeCore, triplets: Newest, stop: threading.Event) -> None:
    """Answer the newest paired triplet, one at a time, until ``stop`` or ROS shuts down (a
    view it cannot decode is answered with the reason)."""
    while not stop.is_set() and not rospy.is_shutdown():
        msgs = triplets.take(timeout=0.5)
        if msgs is None:
            continue
        header = msgs[0].header
        meta: dict[str, Any] = {
            "seq": int(header.seq),
            "frame_id": str(header.frame_id),
            "stamp": stamp_s(header),
        }
        try:
            views = [image_from_msg(m) for m in msgs]
        except ImageEncodingError as exc:
            rospy.logwarn("den3d bridge: views %s refused: %s", header.seq, exc)
            core.publish_answer({"input": "views", **meta, "error": f"bad image: {exc}"})
            continue
        core.on_views(views, encodings=[str(m.encoding) for m in msgs], **meta)


def _start_views(
    rospy: Any,
    sensor_msgs: Any,
    message_filters: Any,
    core: BridgeCore,
    args: argparse.Namespace,
    stop: threading.Event,
) -> threading.Thread | None:
    """Pair the ``--image-topics`` by stamp and answer the triplets in a thread (returned);
    None when view triplets are off."""
    if not args.image_topics:
        if not args.image_topics_given:
            rospy.logwarn(
                "den3d bridge: view triplets off: message_filters is not installed "
                "(Debian: apt-get install python3-message-filters)"
            )
        return None
    triplets = Newest()
    subs = [
        message_filters.Subscriber(topic, sensor_msgs.Image, queue_size=1, buff_size=2**24)
        for topic in args.image_topics
    ]
    sync = message_filters.ApproximateTimeSynchronizer(
        subs, queue_size=args.image_queue, slop=args.image_slop
    )
    sync.registerCallback(lambda *msgs: triplets.put(msgs))
    worker = threading.Thread(
        target=_answer_triplets, args=(rospy, core, triplets, stop), name="den3d-views", daemon=True
    )
    worker.start()
    rospy.loginfo(
        "den3d bridge: views %s (stamps within %.3f s) -> %s",
        ", ".join(args.image_topics),
        args.image_slop,
        args.answer_topic,
    )
    return worker


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    rospy, sensor_msgs, std_msgs = import_ros()
    message_filters = _message_filters(args)
    rospy.init_node(args.node_name)
    client = Den3dClient(args.url, api_key=args.key)
    core = BridgeCore(
        client,
        publish_answer=_publisher(rospy, std_msgs, args.answer_topic),
        publish_ask=_publisher(rospy, std_msgs, args.ask_topic),
        publish_taught=_publisher(rospy, std_msgs, args.taught_topic),
        top_k=args.top_k,
        wait=args.wait,
    )
    _subscribe_clouds_and_labels(rospy, sensor_msgs, std_msgs, core, args)
    stop = threading.Event()
    worker = _start_views(rospy, sensor_msgs, message_filters, core, args, stop)
    try:
        rospy.spin()
    finally:
        stop.set()
        if worker is not None:
            worker.join(timeout=5)
        client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
