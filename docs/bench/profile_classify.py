"""Scratch (issue 14): share of a py-spy raw profile's busy samples per part of the recognize path.

    py-spy record --pid PID --rate 250 --format raw --nonblocking -d 15 -o c1.txt
    .venv/bin/python docs/bench/profile_classify.py c1.txt [c8.txt ...]

Each stack goes to the first part that one of its frames belongs to, from the leaf upwards.
Stacks whose leaf is uvloop's ``run`` on the event-loop thread are left out: a ``--native``
profile shows that time is ``epoll_pwait``, i.e. the loop waiting, which py-spy counts as busy.
"""

from __future__ import annotations

import re
import sys
from collections import Counter

RULES = (
    ("backbone: ONNX Runtime run", r"onnxruntime"),
    (
        "backbone: input check / view batch (torch, numpy)",
        r"_check_batch|models/fusion\.py|embed_fused|models/backbone",
    ),
    (
        "recognition log writer: PNG montage",
        r"to_png|PIL/PngImagePlugin|ImageFile\.py:6|_encode_tile",
    ),
    (
        "recognition log writer: SQL insert/commit",
        r"recognition_log|recognition_repository|sqlalchemy",
    ),
    ("image decode", r"models/views\.py|PIL/"),
    ("head predict", r"models/den/"),
    ("novelty score", r"novelty"),
    ("multipart parse", r"multipart|formparsers|read_multipart|_get_form"),
    (
        "response model / JSON",
        r"serialize_response|jsonable_encoder|json|render|pydantic|recognition_body",
    ),
    ("metrics middleware + prometheus", r"prometheus|service/metrics\.py"),
    ("auth (key digest)", r"service/auth\.py"),
    ("batcher (queue, wake-ups)", r"service/batching\.py"),
    ("recognize route + core (other)", r"service/routers/objects\.py|service/core\.py"),
    (
        "threadpool hop (anyio, queue, locks)",
        r"anyio|concurrency\.py|queue\.py|threading\.py|concurrent/futures",
    ),
    ("ASGI stack (routing, dependencies, middlewares)", r"starlette|fastapi|service/guards"),
    ("HTTP protocol (uvicorn/httptools)", r"uvicorn|httptools|service/http_server"),
)


def classify(frames: list[str]) -> str:
    for frame in reversed(frames):
        for name, pattern in RULES:
            if re.search(pattern, frame):
                return name
    return "other"


def main(paths: list[str]) -> None:
    for path in paths:
        parts: Counter[str] = Counter()
        idle = busy = 0
        with open(path) as f:
            for line in f:
                stack, _, count = line.rstrip().rpartition(" ")
                if not stack:
                    continue
                frames, n = stack.split(";"), int(count)
                if frames[-1].startswith("run (asyncio/runners.py"):
                    idle += n
                    continue
                busy += n
                parts[classify(frames)] += n
        print(f"== {path}: {busy} busy samples (+{idle} event-loop idle left out)")
        for name, n in parts.most_common():
            print(f"{100 * n / busy:5.1f} %  {name}")


if __name__ == "__main__":
    main(sys.argv[1:])
