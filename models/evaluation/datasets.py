"""Multi-view datasets as lists of view triplets with a category, an instance and a split.

A :class:`ViewSample` renders its three grey views lazily (``uint8`` ``(3, S, S)``), so indexing a
dataset reads no pixel; only embedding (:mod:`models.evaluation.features`) does, and only once per
backbone thanks to the feature cache. Every dataset has a :attr:`ViewDataset.fingerprint` that
changes when its files or parameters change, which is what the cache key is built from.

Layouts:

* :func:`load_folder`: ``<root>/<category>/<instance>/<view files>`` (any user's data);
* :func:`load_coil`: COIL-100 / COIL-20 turntable images (``obj{N}__{A}.png``), the triplet rule
  and the angle-block split of ``shared/datasets/README.md``;
* :func:`load_modelnet_mvcnn`: ModelNet40 as MVCNN 12-view renders,
  ``<category>/<train|test>/<name>_<NNN>.png``;
* ``synthetic``: :func:`models.evaluation.synthetic.synthetic_dataset`, generated, no files.

:func:`load_dataset` picks one by name. The sample and dataset types live in
:mod:`models.evaluation.samples` (re-exported here), so the generator needs no loader.
"""

from __future__ import annotations

import random
import re
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from models.evaluation.samples import DatasetError, Split, ViewDataset, ViewSample
from models.evaluation.synthetic import synthetic_dataset
from models.views import ViewTriplet

__all__ = [
    "DATASETS",
    "DataDirRequiredError",
    "DatasetError",
    "Split",
    "ViewDataset",
    "ViewSample",
    "load_coil",
    "load_dataset",
    "load_folder",
    "load_modelnet_mvcnn",
    "parse_coil_name",
    "triplet_indices",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DATASETS = ("folder", "coil-100", "coil-20", "modelnet40", "synthetic")


def _file_key(root: Path, paths: Sequence[Path]) -> str:
    # Name and size of each file: cheap, and changes when a file is replaced by another image.
    return "|".join(f"{p.relative_to(root).as_posix()}:{p.stat().st_size}" for p in paths)


def _render_files(paths: tuple[Path, Path, Path], image_size: int) -> NDArray[np.uint8]:
    triplet = ViewTriplet.from_images([p.read_bytes() for p in paths], image_size=image_size)
    return np.asarray(triplet.views)


def _render_files_colour(paths: tuple[Path, Path, Path], image_size: int) -> NDArray[np.uint8]:
    triplet = ViewTriplet.from_images(
        [p.read_bytes() for p in paths], image_size=image_size, colour=True
    )
    assert triplet.colour is not None
    return np.asarray(triplet.colour)


def triplet_indices(n_views: int) -> list[tuple[int, int, int]]:
    """Views about 120 degrees apart: ``(k, k + n/3, k + 2n/3)`` for ``k < n/3`` (n >= 3)."""
    if n_views < 3:
        return []
    third = n_views // 3
    return [(k, k + third, k + 2 * third) for k in range(third)]


_NUMBER = re.compile(r"(\d+)(?!.*\d)")


def _view_order(files: list[Path]) -> list[Path]:
    """By the last number in the name (an angle or view index) when every name has one."""
    numbers = [_NUMBER.search(f.stem) for f in files]
    if all(numbers):
        return [
            f
            for _, f in sorted(
                zip([int(m.group(1)) for m in numbers if m], files, strict=True),
                key=lambda t: (t[0], t[1].name),
            )
        ]
    return sorted(files, key=lambda f: f.name)


def _images_in(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]


def _require_dir(root: Path) -> Path:
    root = Path(root).expanduser()
    if not root.is_dir():
        raise DatasetError(f"dataset folder not found: {root}")
    return root


def load_folder(
    root: Path | str,
    *,
    test_fraction: float = 0.3,
    seed: int = 0,
    name: str = "folder",
) -> ViewDataset:
    """``<root>/<category>/<instance>/<view files>``: several triplets per instance.

    With several instances in a category, a seeded ``test_fraction`` of them (at least one) is
    held out whole, so the test measures recognition of unseen objects. A category with a single
    instance is split by triplet instead: the first ``1 - test_fraction`` of its triplets (in
    view order) train, the rest test, so test views are never adjacent copies of training views.
    """
    root = _require_dir(Path(root))
    rng = random.Random(seed)
    samples: list[ViewSample] = []
    for cat_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        instances: list[tuple[str, list[tuple[Path, Path, Path]]]] = []
        for inst_dir in sorted(p for p in cat_dir.iterdir() if p.is_dir()):
            views = _view_order(_images_in(inst_dir))
            trips = [(views[a], views[b], views[c]) for a, b, c in triplet_indices(len(views))]
            if trips:
                instances.append((inst_dir.name, trips))
        if not instances:
            continue
        if len(instances) >= 2:
            n_test = max(1, round(len(instances) * test_fraction))
            n_test = min(n_test, len(instances) - 1)
            test_ids = set(rng.sample(range(len(instances)), n_test))
            for i, (inst, trips) in enumerate(instances):
                split: Split = "test" if i in test_ids else "train"
                for t in trips:
                    samples.append(_file_sample(root, cat_dir.name, inst, split, t))
        else:
            inst, trips = instances[0]
            n_train = max(1, min(len(trips) - 1, round(len(trips) * (1 - test_fraction))))
            for i, t in enumerate(trips):
                split = "train" if i < n_train or len(trips) == 1 else "test"
                samples.append(_file_sample(root, cat_dir.name, inst, split, t))
    if not samples:
        raise DatasetError(
            f"no view triplets under {root}: expected <category>/<instance>/<3+ images>"
        )
    params = {"layout": "folder", "test_fraction": test_fraction, "seed": seed}
    return ViewDataset(name, params, samples)


def _file_sample(
    root: Path, category: str, instance: str, split: Split, paths: tuple[Path, Path, Path]
) -> ViewSample:
    return ViewSample(
        category=category,
        instance=instance,
        split=split,
        key=_file_key(root, paths),
        render=partial(_render_files, paths),
        render_colour=partial(_render_files_colour, paths),
    )


_COIL_NAME = re.compile(r"^obj(\d+)__(\d+)\.png$")


@dataclass(frozen=True)
class CoilLayout:
    """How one COIL variant names its files and is split (shared/datasets/README.md)."""

    name: str
    objects: int
    views: int
    index_unit: int
    """File number / index_unit = view index (COIL-100 names angles in degrees, step 5)."""
    train_below: int
    """Triplets whose first view index is below this train; the rest test (angle blocks)."""


COIL_LAYOUTS = {
    "coil-100": CoilLayout("coil-100", 100, 72, 5, 12),
    "coil-20": CoilLayout("coil-20", 20, 72, 1, 12),
}


def parse_coil_name(filename: str) -> tuple[int, int] | None:
    """``obj{N}__{A}.png`` -> (N, A); None for any other name."""
    m = _COIL_NAME.match(filename)
    return (int(m.group(1)), int(m.group(2))) if m else None


def load_coil(
    root: Path | str, variant: str = "coil-100", *, max_categories: int | None = None
) -> ViewDataset:
    """COIL-100 or COIL-20: each object is a category; 24 triplets 120 degrees apart per object.

    Triplet ``k`` is views ``(k, k + 24, k + 48)`` (COIL-100: angles A, A+120, A+240). Triplets
    with ``k < 12`` (A < 60 degrees) train, the others test: the test triplets then contain only
    views never seen in training (adjacent-angle splits would be near 100 %). Triplets with a
    missing file are skipped.
    """
    if variant not in COIL_LAYOUTS:
        raise DatasetError(f"unknown COIL variant {variant!r}; known: {sorted(COIL_LAYOUTS)}")
    layout = COIL_LAYOUTS[variant]
    root = _require_dir(Path(root))
    files: dict[int, dict[int, Path]] = {}
    for p in root.iterdir():
        parsed = parse_coil_name(p.name)
        if parsed is None:
            continue
        obj, number = parsed
        if number % layout.index_unit:
            continue
        files.setdefault(obj, {})[number // layout.index_unit] = p
    if not files:
        raise DatasetError(f"no obj{{N}}__{{A}}.png files in {root} ({variant})")
    objects = sorted(files)
    if max_categories is not None:
        objects = objects[:max_categories]
    samples: list[ViewSample] = []
    for obj in objects:
        views = files[obj]
        for k, b, c in triplet_indices(layout.views):
            if not all(i in views for i in (k, b, c)):
                continue
            split: Split = "train" if k < layout.train_below else "test"
            paths = (views[k], views[b], views[c])
            samples.append(_file_sample(root, f"obj{obj:03d}", f"obj{obj:03d}", split, paths))
    params = {
        "layout": variant,
        "max_categories": max_categories,
        "train_below": layout.train_below,
    }
    return ViewDataset(variant, params, samples)


_MVCNN_NAME = re.compile(r"^(.+)_(\d{3})\.(png|jpg|jpeg)$", re.IGNORECASE)
MVCNN_VIEWS = 12
MVCNN_TRIPLET = (0, 4, 8)
"""Views 1, 5 and 9 of 12 (30 degrees apart): 120 degrees apart, as the paper picks."""


def load_modelnet_mvcnn(
    root: Path | str,
    *,
    all_triplets: bool = False,
    max_categories: int | None = None,
) -> ViewDataset:
    """ModelNet40 MVCNN renders, ``<category>/<train|test>/<name>_<NNN>.png`` (12 per object).

    One triplet per object (views 1, 5, 9), as the paper does; ``all_triplets`` gives the four
    ``(k, k+4, k+8)``. Objects with other than 12 views are skipped. The split is the folders'.
    """
    root = _require_dir(Path(root))
    samples: list[ViewSample] = []
    cats = sorted(p for p in root.iterdir() if p.is_dir())
    if max_categories is not None:
        cats = cats[:max_categories]
    for cat_dir in cats:
        for split in ("train", "test"):
            folder = cat_dir / split
            if not folder.is_dir():
                continue
            objects: dict[str, dict[int, Path]] = {}
            for p in folder.iterdir():
                m = _MVCNN_NAME.match(p.name)
                if m:
                    objects.setdefault(m.group(1), {})[int(m.group(2))] = p
            for obj in sorted(objects):
                views = [objects[obj][i] for i in sorted(objects[obj])]
                if len(views) != MVCNN_VIEWS:
                    continue
                chosen = triplet_indices(MVCNN_VIEWS) if all_triplets else [MVCNN_TRIPLET]
                for a, b, c in chosen:
                    samples.append(
                        _file_sample(
                            root,
                            cat_dir.name,
                            obj,
                            split,
                            (views[a], views[b], views[c]),
                        )
                    )
    if not samples:
        raise DatasetError(
            f"no MVCNN objects under {root}: expected <category>/<train|test>/<name>_001..012.png"
        )
    params = {
        "layout": "modelnet-mvcnn",
        "all_triplets": all_triplets,
        "max_categories": max_categories,
    }
    return ViewDataset("modelnet40", params, samples)


class DataDirRequiredError(DatasetError):
    """A dataset that is read from files was asked for without the folder that holds it."""

    def __init__(self, dataset: str) -> None:
        super().__init__(f"dataset {dataset!r} is read from files: give the folder that holds it")
        self.dataset = dataset


def load_dataset(
    name: str,
    data_dir: Path | str | None = None,
    *,
    seed: int = 0,
    max_categories: int | None = None,
    synthetic_categories: int = 40,
    synthetic_instances: int = 30,
) -> ViewDataset:
    """Build a dataset by name (see :data:`DATASETS`); ``data_dir`` for the file-based ones."""
    if name == "synthetic":
        n = (
            synthetic_categories
            if max_categories is None
            else min(max_categories, synthetic_categories)
        )
        return synthetic_dataset(n_categories=n, n_instances=synthetic_instances, seed=seed)
    if data_dir is None:
        raise DataDirRequiredError(name)
    if name in COIL_LAYOUTS:
        return load_coil(data_dir, name, max_categories=max_categories)
    if name == "modelnet40":
        return load_modelnet_mvcnn(data_dir, max_categories=max_categories)
    if name == "folder":
        return load_folder(data_dir, seed=seed)
    raise DatasetError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")
