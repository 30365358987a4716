"""What a point cloud costs the service: parse + projection vs embedding, by size and format.

Builds the app in-process (temporary SQLite, one torch thread), teaches two synthetic
families by cloud, then posts ``--repeats`` recognitions per (N, format) and prints medians of
the server's own ``timings_ms`` (``decode`` = body read + parse + orthographic projection) and
of the client's wall time.

    python examples/bench_cloud.py --sizes 8000,100000,500000 --repeats 5
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import tempfile
import time

import numpy as np
from fastapi.testclient import TestClient

from models.backbone import build_backbone
from models.evaluation.synthetic import instance_points
from service.api.app import create_app
from service.learning.worker import LearningWorker
from service.settings import Settings

OCTET, NPY, JSON = "application/octet-stream", "application/x-npy", "application/json"


def bodies(points: np.ndarray, json_limit: int) -> dict[str, tuple[bytes, str]]:
    out = {"octet": (points.astype("<f4").tobytes(), OCTET)}
    buf = io.BytesIO()
    np.save(buf, points.astype("<f4"))
    out["npy"] = (buf.getvalue(), NPY)
    if len(points) <= json_limit:
        out["json"] = (json.dumps({"points": points.round(5).tolist()}).encode(), JSON)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="8000,100000,500000")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json-limit", type=int, default=100_000, help="largest N sent as JSON")
    args = p.parse_args(argv)
    backbone = build_backbone("efficientnet-lite0", image_size=128, num_threads=1)
    with tempfile.TemporaryDirectory() as tmp:
        app = create_app(Settings(database_url=f"sqlite:///{tmp}/bench.db"), backbone=backbone)
        with TestClient(app) as client:
            for family in ("chair", "torus"):
                for instance in range(3):
                    raw = instance_points(family, instance, 0).astype("<f4").tobytes()
                    r = client.post(
                        "/v1/teach/cloud",
                        params={"label": family},
                        content=raw,
                        headers={"Content-Type": OCTET},
                    )
                    assert r.status_code == 202, r.text
            service = app.state.service
            worker = LearningWorker(
                service.settings,
                service.sessions,
                worker_id="bench",
                feature_identity=backbone.identity,
                feature_dim=backbone.feature_dim,
            )
            while worker.run_once():
                pass
            service.registry.refresh()
            rng = np.random.default_rng(0)
            base = instance_points("chair", 9, 0)
            for n in (int(s) for s in args.sizes.split(",")):
                points = base[rng.integers(0, len(base), n)] + rng.normal(scale=1e-3, size=(n, 3))
                for fmt, (body, media) in bodies(points, args.json_limit).items():
                    decode, embed, wall = [], [], []
                    for _ in range(args.repeats):
                        t0 = time.perf_counter()
                        r = client.post(
                            "/v1/recognize/cloud", content=body, headers={"Content-Type": media}
                        )
                        wall.append((time.perf_counter() - t0) * 1000)
                        assert r.status_code == 200, r.text
                        decode.append(r.json()["timings_ms"]["decode"])
                        embed.append(r.json()["timings_ms"]["embed"])
                    print(
                        f"N={n:>7} {fmt:<5} body {len(body) / 1e6:5.2f} MB  "
                        f"decode p50 {statistics.median(decode):7.1f} ms  "
                        f"embed p50 {statistics.median(embed):6.1f} ms  "
                        f"wall p50 {statistics.median(wall):7.1f} ms",
                        flush=True,
                    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
