"""Demo data for the robot bridge: synthetic segmented-object point clouds as a "topic" folder.

Writes ``NNN_<family>_<instance>.npy`` (N x 3 float32, interleaved by family the way objects
pass in front of a robot) and ``labels.json`` mapping a glob per family to its label. The shapes
come from :mod:`models.evaluation.synthetic` (procedural cups, chairs, tori...: every instance
has its own proportions, a random pose and a partly hidden side, as a depth sensor sees it).

    python examples/make_clouds.py /tmp/topic --families chair,torus,mug --instances 4
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

try:  # imported as examples.<name> (tests) or run as a script (examples/ is on sys.path)
    from examples.project_env import use_project_environment
except ModuleNotFoundError:
    from project_env import use_project_environment  # type: ignore[no-redef]

use_project_environment("numpy", "models.evaluation.synthetic")  # else re-runs in .venv

import numpy as np  # noqa: E402

from models.evaluation.synthetic import FAMILIES, instance_points  # noqa: E402


def make_clouds(folder: Path, families: list[str], instances: int, seed: int = 0) -> list[Path]:
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise SystemExit(f"unknown families {unknown}; choose from {sorted(FAMILIES)}")
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    frame = 0
    for instance in range(instances):
        for family in families:
            points = instance_points(family, instance, view=0, seed=seed).astype(np.float32)
            path = folder / f"{frame:03d}_{family}_{instance}.npy"
            np.save(path, points, allow_pickle=False)
            written.append(path)
            frame += 1
    labels = {f"*_{family}_*.npy": family for family in families}
    (folder / "labels.json").write_text(json.dumps(labels, indent=2) + "\n", encoding="utf-8")
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", type=Path)
    p.add_argument(
        "--families",
        default="chair,torus,mug",
        help=f"comma-separated, from: {', '.join(sorted(FAMILIES))}",
    )
    p.add_argument("--instances", type=int, default=4, help="objects per family")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    written = make_clouds(args.folder, args.families.split(","), args.instances, args.seed)
    print(f"wrote {len(written)} clouds and labels.json to {args.folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
