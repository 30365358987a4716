"""A robot bridge: point clouds in, recognitions out, and asking to be taught what it doesn't know.

A folder of ``.npy`` files (one segmented object per file, N x 3 points) stands in for a sensor
topic: the bridge takes the files in name order at a fixed rate (``--watch`` keeps polling for
new ones, like a live topic), recognizes each with ``POST /v1/recognize/cloud``, and when the
answer is ``known: false`` -- or there is no model yet -- asks a teacher for the label and teaches
it (``POST /v1/teach/cloud``):

* interactively, on a terminal (or with ``--ask``): it prints a prompt and reads the label;
* non-interactively, with ``--labels labels.json``: ``{"file name, stem or glob": "label"}``.
  The file then also acts as the teacher of the open-ended protocol: a *confident* answer that
  the file contradicts is corrected (``POST /v1/correct``), so mistakes are learned from too.

Each teach carries an Idempotency-Key derived from the file's bytes and the label, so running
the bridge again over the same folder never stores an example twice. Server outages are logged and
the bridge moves on to the next frame (the client already retried 429/503 with backoff).

    python examples/make_clouds.py /tmp/topic             # demo data + /tmp/topic/labels.json
    python examples/robot_bridge.py /tmp/topic --labels /tmp/topic/labels.json --wait

It needs only the light client, ``pip install ./clients/python`` (httpx; no numpy, no den3d
server package): the ``.npy`` files travel as they are and the server reads them.
"""

from __future__ import annotations

import argparse
import fnmatch
import hashlib
import json
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TextIO

try:
    from den3d_client import (
        Den3dAPIError,
        Den3dClient,
        Den3dClientError,
        Recognition,
        TeachAccepted,
    )
except ModuleNotFoundError as exc:  # the one dependency: the light client (httpx)
    raise SystemExit(
        f"{Path(sys.argv[0]).name}: {exc}; install the light client with "
        "`pip install ./clients/python` (it needs only httpx)"
    ) from exc

NPY_MAGIC = b"\x93NUMPY"

Teacher = Callable[[Path, Recognition | None], str | None]


@dataclass
class Event:
    """What the bridge did with one frame (one line of ``--events``)."""

    frame: int
    file: str
    action: str  # recognized | taught | corrected | unknown | error
    label: str | None = None
    confidence: float | None = None
    known: bool | None = None
    model_version: int | None = None
    taught: str | None = None
    job_id: str | None = None
    detail: str | None = None


@dataclass
class Summary:
    """Counts over the frames handled. ``unknown``: frames den3d did not recognize (answered
    ``known: false``, or no model yet), whatever the bridge did next; ``untaught``: those of
    them nobody gave a label for. The actions ``recognized``, ``taught``, ``corrected`` and
    ``errors`` count each frame once."""

    frames: int = 0
    recognized: int = 0
    taught: int = 0
    corrected: int = 0
    unknown: int = 0
    untaught: int = 0
    errors: int = 0
    late_frames: int = 0
    labels: dict[str, int] = field(default_factory=dict)


def load_labels(path: Path) -> dict[str, str]:
    data = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
        raise SystemExit(f"{path}: expected a JSON object of file name/stem/glob -> label")
    return {str(k): v for k, v in data.items()}


def label_from_mapping(mapping: dict[str, str], file: Path) -> str | None:
    """Exact file name, then stem, then the first glob that matches the name."""
    for key in (file.name, file.stem):
        if key in mapping:
            return mapping[key]
    return next((v for k, v in mapping.items() if fnmatch.fnmatchcase(file.name, k)), None)


def mapping_teacher(mapping: dict[str, str]) -> Teacher:
    return lambda file, _seen: label_from_mapping(mapping, file)


def prompt_teacher(stdin: TextIO, stdout: TextIO) -> Teacher:
    def ask(file: Path, seen: Recognition | None) -> str | None:
        guess = f" (best guess {seen.label!r} at {seen.confidence:.2f})" if seen else ""
        stdout.write(
            f"I don't know the object in {file.name}{guess}. What is it? [label, or Enter to skip] "
        )
        stdout.flush()
        line = stdin.readline()
        return line.strip() or None

    return ask


def frames(folder: Path, watch: bool, poll_s: float) -> Iterator[Path]:
    """The folder's .npy files in name order; with ``watch``, new ones as they appear."""
    done: set[str] = set()
    while True:
        fresh = sorted(p for p in folder.glob("*.npy") if p.name not in done)
        for path in fresh:
            done.add(path.name)
            yield path
        if not watch:
            return
        if not fresh:
            time.sleep(poll_s)


def idempotency_key(cloud: bytes, label: str) -> str:
    digest = hashlib.sha256(cloud)
    digest.update(label.encode("utf-8"))
    return f"robot-bridge-{digest.hexdigest()[:32]}"


class Bridge:
    def __init__(
        self,
        client: Den3dClient,
        teacher: Teacher | None,
        *,
        correct: bool,
        wait: bool,
        out: TextIO,
    ) -> None:
        self.client = client
        self.teacher = teacher
        self.correct = correct
        self.wait = wait
        self.out = out
        self.summary = Summary()

    def handle(self, index: int, file: Path) -> Event:
        try:
            cloud = file.read_bytes()
        except OSError as exc:
            return Event(index, file.name, "error", detail=f"unreadable: {exc}")
        if not cloud.startswith(NPY_MAGIC):
            return Event(index, file.name, "error", detail="unreadable: not a .npy file")
        try:
            return self._handle(index, file, cloud)
        except Den3dAPIError as exc:
            return Event(index, file.name, "error", detail=str(exc))
        except Den3dClientError as exc:  # unreachable: keep going, the next frame may work
            return Event(index, file.name, "error", detail=str(exc))

    def _handle(self, index: int, file: Path, cloud: bytes) -> Event:
        seen: Recognition | None
        try:
            seen = self.client.recognize(cloud=cloud)
        except Den3dAPIError as exc:
            if exc.status != 409:  # 409: no model yet, so nothing is known
                raise
            seen = None
        event = Event(index, file.name, "recognized")
        if seen is not None:
            event.label, event.confidence = seen.label, round(seen.confidence, 4)
            event.known, event.model_version = seen.known, seen.model_version
        if seen is not None and seen.known:
            truth = self.teacher(file, seen) if self.correct and self.teacher else None
            if truth is not None and truth != seen.label and seen.recognition_id:
                done = self.client.correct(
                    seen.recognition_id,
                    truth,
                    wait=self.wait,
                    idempotency_key=idempotency_key(cloud, truth),
                )
                event.action, event.taught, event.job_id = "corrected", truth, done.job_id
                self._follow(done)
            return event
        label = self.teacher(file, seen) if self.teacher else None
        if label is None:
            event.action = "unknown"
            event.detail = "no teacher" if self.teacher is None else "skipped"
            return event
        done = self.client.teach(
            label, cloud=cloud, wait=self.wait, idempotency_key=idempotency_key(cloud, label)
        )
        event.action, event.taught, event.job_id = "taught", label, done.job_id
        self._follow(done)
        return event

    def _follow(self, done: TeachAccepted, timeout_s: float = 10.0) -> None:
        """After a waited-for job, wait until the serving process answers with its version.

        The job's end is not the API process's swap: that follows within DEN3D_VERSION_POLL_S,
        and /readyz reports the version the process actually serves.
        """
        version = done.job.result_version if done.job is not None else None
        if version is None:
            return
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            active = self.client.ready().active_version
            if active is not None and active >= version:
                return
            time.sleep(0.1)

    def record(self, event: Event) -> None:
        s = self.summary
        s.frames += 1
        key = {
            "recognized": "recognized",
            "taught": "taught",
            "corrected": "corrected",
            "unknown": "untaught",
            "error": "errors",
        }[event.action]
        setattr(s, key, getattr(s, key) + 1)
        if event.action != "error" and not event.known:
            s.unknown += 1
        if event.taught:
            s.labels[event.taught] = s.labels.get(event.taught, 0) + 1
        if event.label is None:
            said = "no model yet"
        else:
            said = f"{event.label} ({event.confidence:.2f}, v{event.model_version})"
            if not event.known:  # what was taught next must not read as what was recognized
                said = f"unknown, best guess {said}"
        if event.action == "recognized":
            text = f"-> {said}"
        elif event.action in ("taught", "corrected"):
            text = f"-> {said}; {event.action} {event.taught!r} (job {event.job_id})"
        elif event.action == "unknown":
            text = f"-> {said}; not taught: {event.detail}"
        else:
            text = f"-> {said}; {event.action}: {event.detail}"
        print(f"[{event.frame:4d}] {event.file} {text}", file=self.out, flush=True)


def run(args: argparse.Namespace, stdin: TextIO = sys.stdin, out: TextIO = sys.stdout) -> Summary:
    teacher: Teacher | None = None
    if args.labels is not None:
        teacher = mapping_teacher(load_labels(args.labels))
    elif args.ask or stdin.isatty():
        teacher = prompt_teacher(stdin, out)
    period = 1.0 / args.rate
    events = args.events.open("w", encoding="utf-8") if args.events else None
    with Den3dClient(args.url, args.key, timeout_s=args.timeout) as client:
        bridge = Bridge(
            client,
            teacher,
            correct=args.labels is not None and not args.no_correct,
            wait=args.wait,
            out=out,
        )
        next_tick = time.monotonic()
        try:
            for index, file in enumerate(frames(args.folder, args.watch, period)):
                if args.max_frames is not None and index >= args.max_frames:
                    break
                delay = next_tick - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif index:
                    bridge.summary.late_frames += 1  # the last frame took longer than a period
                next_tick = max(next_tick, time.monotonic()) + period
                event = bridge.handle(index, file)
                bridge.record(event)
                if events is not None:
                    events.write(json.dumps(asdict(event)) + "\n")
                    events.flush()
        except KeyboardInterrupt:
            print("stopped", file=out)
        finally:
            if events is not None:
                events.close()
    print("summary: " + json.dumps(asdict(bridge.summary), sort_keys=True), file=out, flush=True)
    return bridge.summary


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", type=Path, help="folder of .npy point clouds (N x 3), one per frame")
    p.add_argument("--url", default=None, help="den3d URL (DEN3D_URL, default 127.0.0.1:8000)")
    p.add_argument("--key", default=None, help="API key with the teach role (DEN3D_API_KEY)")
    p.add_argument("--rate", type=float, default=2.0, help="frames per second (default 2)")
    p.add_argument("--labels", type=Path, help="JSON {file name|stem|glob: label}: no prompts")
    p.add_argument("--ask", action="store_true", help="prompt on stdin even if not a terminal")
    p.add_argument(
        "--no-correct",
        action="store_true",
        help="with --labels: only teach unknowns, never correct confident answers",
    )
    p.add_argument(
        "--wait", action="store_true", help="wait for each learning job before the next frame"
    )
    p.add_argument("--watch", action="store_true", help="keep polling the folder for new files")
    p.add_argument("--max-frames", type=int, help="stop after this many frames")
    p.add_argument("--events", type=Path, help="write one JSON line per frame here")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds per request")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.rate <= 0:
        raise SystemExit("--rate must be positive")
    if not args.folder.is_dir():
        raise SystemExit(f"{args.folder} is not a folder")
    summary = run(args)
    return 1 if summary.errors and summary.errors == summary.frames else 0


if __name__ == "__main__":
    sys.exit(main())
