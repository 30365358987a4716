"""Issue 12 target: forget / rename / merge to active version <= a new category's
teach-to-active, measured in one run on COIL-20 (real images).

The app runs in process (TestClient) and the learning worker runs right after each request
(no polling delay on either side), so both figures are request + job + the registry swap.
18 categories are taught first (4 triplets each); then, alternately, one more category is
taught (teach-to-active) and an undo is made (forget, rename, merge in turn), 6 rounds.

    .venv/bin/python docs/bench/lifecycle.py --coil20 ../shared/datasets/coil-20
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from fastapi.testclient import TestClient

from models.backbone import build_backbone
from service.app import create_app
from service.settings import Settings
from tests.conftest import coil20_triplet
from tests.service.conftest import ADMIN, KEYS, READ, TEACH, b64, run_worker


def teach(client: TestClient, label: str, root: Path, obj: int) -> None:
    body = {
        "label": label,
        "examples": [{"views": b64(coil20_triplet(root, obj, s))} for s in (0, 5, 10, 15)],
    }
    assert client.post("/v1/teach", json=body, headers=TEACH).status_code == 202


def timed(client: TestClient, call: Callable[[], object]) -> float:
    before = client.get("/v1/models", headers=READ).json()["active_version"]
    t0 = time.perf_counter()
    call()
    run_worker(client)
    seconds = time.perf_counter() - t0
    after = client.get("/v1/models", headers=READ).json()["active_version"]
    assert after != before, "no new active version"
    return seconds


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--coil20", type=Path, required=True)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--out", type=Path, default=Path("docs/bench/lifecycle.json"))
    args = ap.parse_args()
    fusion = str(Settings.model_fields["view_fusion"].default)
    backbone = build_backbone("efficientnet-lite0", image_size=128, num_threads=2, fusion=fusion)
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(database_url=f"sqlite:///{tmp}/bench.db", api_keys=KEYS)
        with TestClient(create_app(settings, backbone=backbone), base_url="http://localhost") as c:
            for obj in range(1, 19):
                teach(c, f"obj{obj}", args.coil20, obj)
            run_worker(c)
            rows: dict[str, list[float]] = {"teach": [], "forget": [], "rename": [], "merge": []}
            undo = ["forget", "rename", "merge"]
            for r in range(args.rounds):
                label = f"new{r}"
                rows["teach"].append(timed(c, partial(teach, c, label, args.coil20, 19 + r % 2)))
                kind = undo[r % 3]
                if kind == "forget":
                    rows[kind].append(
                        timed(c, partial(c.delete, f"/v1/categories/{label}", headers=ADMIN))
                    )
                elif kind == "rename":
                    patch = partial(
                        c.patch,
                        f"/v1/categories/{label}",
                        json={"name": f"renamed{r}"},
                        headers=ADMIN,
                    )
                    rows[kind].append(timed(c, patch))
                    forget = partial(c.delete, f"/v1/categories/renamed{r}", headers=ADMIN)
                    rows["forget"].append(timed(c, forget))
                else:
                    merge = partial(
                        c.post,
                        f"/v1/categories/{label}/merge",
                        json={"into": "obj1"},
                        headers=ADMIN,
                    )
                    rows[kind].append(timed(c, merge))
    teach_median = statistics.median(rows["teach"])
    result = {
        "categories": 18,
        "rounds": args.rounds,
        "median_s": {k: round(statistics.median(v), 3) for k, v in rows.items() if v},
        "n": {k: len(v) for k, v in rows.items()},
        "ratio_to_teach": {
            k: round(statistics.median(v) / teach_median, 3) for k, v in rows.items() if v
        },
    }
    met = all(result["ratio_to_teach"][k] <= 1.0 for k in ("forget", "rename", "merge"))
    result["target_met"] = met
    print(json.dumps(result, indent=2))
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print("target (undo <= teach-to-active):", "met" if met else "MISSED")


if __name__ == "__main__":
    main()
