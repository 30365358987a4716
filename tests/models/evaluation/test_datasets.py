"""Loaders on generated trees: folder layout, ModelNet40 MVCNN, COIL naming and split."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.evaluation.datasets import (
    DataDirRequiredError,
    DatasetError,
    load_coil,
    load_dataset,
    load_folder,
    load_modelnet_mvcnn,
    parse_coil_name,
    triplet_indices,
)

from .conftest import write_png


def _names(sample: object) -> list[str]:
    return [p.split(":")[0].split("/")[-1] for p in sample.key.split("|")]  # type: ignore[attr-defined]


def test_triplet_rule_is_120_degrees() -> None:
    assert triplet_indices(12) == [(0, 4, 8), (1, 5, 9), (2, 6, 10), (3, 7, 11)]
    assert triplet_indices(3) == [(0, 1, 2)]
    assert triplet_indices(2) == []


def test_folder_layout_splits_by_instance_and_sorts_views_by_number(tmp_path: Path) -> None:
    for inst in ("i1", "i2", "i3"):
        for k, angle in enumerate(range(0, 360, 60)):  # 6 views: 2 triplets per instance
            write_png(tmp_path / "mug" / inst / f"view_{angle}.png", k)
    for k in range(9):  # a single instance: split by triplet
        write_png(tmp_path / "ball" / "only" / f"v{k}.png", 50 + k)
    ds = load_folder(tmp_path, test_fraction=0.3, seed=0)
    mug = [s for s in ds.samples if s.category == "mug"]
    assert len(mug) == 6
    train_inst = {s.instance for s in mug if s.split == "train"}
    test_inst = {s.instance for s in mug if s.split == "test"}
    assert len(test_inst) == 1 and len(train_inst) == 2 and not train_inst & test_inst
    first = next(s for s in mug if s.instance == "i1")
    # Numeric order: view_0, view_60, view_120... not the string order view_0, view_120...
    assert _names(first) == ["view_0.png", "view_120.png", "view_240.png"]
    ball = [s for s in ds.samples if s.category == "ball"]
    assert [s.split for s in ball] == ["train", "train", "test"]
    views = first.render(32)
    assert views.shape == (3, 32, 32) and views.dtype == np.uint8
    assert ds.categories == ["ball", "mug"]
    again = load_folder(tmp_path, test_fraction=0.3, seed=0)
    assert again.fingerprint == ds.fingerprint


def test_folder_fingerprint_changes_when_a_file_changes(tmp_path: Path) -> None:
    for k in range(3):
        write_png(tmp_path / "a" / "x" / f"{k}.png", k)
        write_png(tmp_path / "b" / "y" / f"{k}.png", k + 9)
    before = load_folder(tmp_path).fingerprint
    write_png(tmp_path / "a" / "x" / "0.png", 3, size=16)
    assert load_folder(tmp_path).fingerprint != before


def test_modelnet_mvcnn_layout(tmp_path: Path) -> None:
    for cat in ("chair", "lamp"):
        for split, objs in (("train", ["a_0001", "a_0002"]), ("test", ["a_0100"])):
            for obj in objs:
                for v in range(1, 13):
                    write_png(tmp_path / cat / split / f"{cat}_{obj}_{v:03d}.png", v)
    for v in range(1, 12):  # an incomplete object (11 views) is skipped
        write_png(tmp_path / "lamp" / "train" / f"lamp_broken_{v:03d}.png", v)
    ds = load_modelnet_mvcnn(tmp_path)
    assert ds.categories == ["chair", "lamp"]
    assert len(ds.split("train")) == 4 and len(ds.split("test")) == 2
    s = ds.split("test")[0]
    assert _names(s) == [f"{s.category}_a_0100_{v:03d}.png" for v in (1, 5, 9)]
    assert len(load_modelnet_mvcnn(tmp_path, all_triplets=True).samples) == 24
    with pytest.raises(DatasetError):
        load_modelnet_mvcnn(tmp_path / "chair")


def test_coil_names_triplets_and_angle_block_split(tmp_path: Path) -> None:
    assert parse_coil_name("obj12__355.png") == (12, 355)
    assert parse_coil_name("obj12_355.png") is None
    for obj in (1, 2, 3):
        for angle in range(0, 360, 5):
            write_png(tmp_path / f"obj{obj}__{angle}.png", obj * 10 + angle // 5)
    (tmp_path / "readme.txt").write_text("not an image")
    ds = load_coil(tmp_path, "coil-100")
    assert ds.categories == ["obj001", "obj002", "obj003"]
    assert len(ds.split("train")) == 36 and len(ds.split("test")) == 36
    s0 = ds.samples[0]
    assert _names(s0) == ["obj1__0.png", "obj1__120.png", "obj1__240.png"]
    train_files = {n for s in ds.split("train") for n in _names(s)}
    test_files = {n for s in ds.split("test") for n in _names(s)}
    assert not train_files & test_files  # test triplets hold only unseen views
    starts = {int(_names(s)[0].split("__")[1][:-4]) for s in ds.split("test")}
    assert min(starts) == 60 and max(starts) == 115
    assert len(load_coil(tmp_path, "coil-100", max_categories=2).categories) == 2


def test_coil20_indices(tmp_path: Path) -> None:
    for i in range(72):
        write_png(tmp_path / f"obj1__{i}.png", i)
    ds = load_coil(tmp_path, "coil-20")
    assert _names(ds.samples[0]) == ["obj1__0.png", "obj1__24.png", "obj1__48.png"]
    assert [s.split for s in ds.samples] == ["train"] * 12 + ["test"] * 12


def test_missing_folder_is_a_dataset_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetError):
        load_coil(tmp_path / "nope")
    with pytest.raises(DatasetError):
        load_folder(tmp_path)


def test_a_file_dataset_without_its_folder_names_no_command_line_flag() -> None:
    with pytest.raises(DataDirRequiredError) as caught:
        load_dataset("coil-20")
    assert caught.value.dataset == "coil-20" and isinstance(caught.value, DatasetError)
    assert "--" not in str(caught.value)  # the flag is the CLI's wording (tooling/evaluate.py)
