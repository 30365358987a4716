"""Issue 12: does the ``auto`` policy hold a mislabelled teach and promote a genuine one?

COIL-20 (real images): duck (object 1), car (3) and cat (4) are taught 10 triplets each (two
of each held out), then a new category "toy" is taught 10 triplets of object ``OBJ``: object 1
is the mislabelled case (the duck's views under another name), any other object a genuine new
category. Each trial is a fresh database (example ids, hence rehearsal draws, differ).

    .venv/bin/python docs/bench/gate_probe.py TRIALS OBJ
"""

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from fastapi.testclient import TestClient

from models.backbone import build_backbone
from service.app import create_app
from service.settings import Settings
from tests.conftest import coil20_triplet
from tests.service.conftest import KEYS, READ, run_worker
from tests.service.test_changes import teach

fusion = str(Settings.model_fields["view_fusion"].default)
bb = build_backbone("efficientnet-lite0", image_size=128, num_threads=2, fusion=fusion)
coil = Path(__file__).resolve().parents[3] / "shared/datasets/coil-20"
trials, obj = int(sys.argv[1]), int(sys.argv[2])
decisions = []
for trial in range(trials):
    d = tempfile.mkdtemp()
    app = create_app(Settings(database_url=f"sqlite:///{d}/t.db", api_keys=KEYS), backbone=bb)
    with TestClient(app, base_url="http://localhost") as c:
        for label, o in {"duck": 1, "car": 3, "cat": 4}.items():
            teach(c, label, [coil20_triplet(coil, o, s) for s in range(0, 20, 2)])
        run_worker(c)
        teach(c, "toy", [coil20_triplet(coil, obj, s) for s in range(1, 21, 2)])
        run_worker(c)
        m = c.get("/v1/models/2", headers=READ).json()
        ev = m["evaluation"]
        decisions.append(m["decision"])
        per = {k: v["accuracy"] for k, v in ev["candidate"]["per_category"].items()}
        print(trial, m["decision"], ev["old_drop_points"], ev["lost_rows"], per, flush=True)
print(f"object {obj}: {decisions.count('held')} held, {decisions.count('promoted')} promoted")
