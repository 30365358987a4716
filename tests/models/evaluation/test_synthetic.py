"""The synthetic shape families: deterministic, >= 40 of them, instances split train/test."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from models.evaluation.synthetic import FAMILIES, instance_points, synthetic_dataset


def test_at_least_40_families_all_render() -> None:
    assert len(FAMILIES) >= 40
    ds = synthetic_dataset(n_categories=len(FAMILIES), n_instances=2)
    for s in ds.samples[::2]:
        views = s.render(32)
        assert views.shape == (3, 32, 32) and views.dtype == np.uint8
        assert (views > 0).mean() > 0.02  # the object is visible in every view


def test_generator_is_deterministic_and_seeded() -> None:
    a = instance_points("cup", 3, 0, seed=1)
    assert np.array_equal(a, instance_points("cup", 3, 0, seed=1))
    assert not np.array_equal(a[:50], instance_points("cup", 3, 0, seed=2)[:50])
    ds1, ds2 = synthetic_dataset(5, 4, seed=0), synthetic_dataset(5, 4, seed=0)
    assert ds1.fingerprint == ds2.fingerprint
    assert np.array_equal(ds1.samples[7].render(32), ds2.samples[7].render(32))
    assert synthetic_dataset(5, 4, seed=1).fingerprint != ds1.fingerprint


def test_instances_vary_and_train_test_instances_are_disjoint() -> None:
    ds = synthetic_dataset(n_categories=40, n_instances=6, views_per_instance=2)
    assert len(ds.categories) == 40
    train = {(s.category, s.instance) for s in ds.split("train")}
    test = {(s.category, s.instance) for s in ds.split("test")}
    assert train and test and not train & test
    assert len(test) == 40 * 2
    cup0, cup1 = instance_points("cup", 0, 0), instance_points("cup", 1, 0)
    assert not np.allclose(np.ptp(cup0, 0), np.ptp(cup1, 0))


def test_the_generator_does_not_import_the_loaders() -> None:
    """datasets.py imports synthetic.py (load_dataset), never the other way round."""
    probe = (
        "import sys\n"
        "import models.evaluation.synthetic\n"
        "assert 'models.evaluation.datasets' not in sys.modules\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
