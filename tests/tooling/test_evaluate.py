"""``den3d evaluate`` argument handling and the README section it writes."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from tooling import evaluate


def test_update_readme_replaces_only_the_marked_section(tmp_path: Path) -> None:
    out = tmp_path / "docs" / "evaluation" / "coil100"
    out.mkdir(parents=True)
    (out / "accuracy.png").write_bytes(b"png")
    readme = tmp_path / "README.md"
    readme.write_text(
        "# top\n<!-- den3d-evaluate:coil100 -->\nold table\n<!-- /den3d-evaluate:coil100 -->\n"
        "## after\n",
        encoding="utf-8",
    )
    evaluate.update_readme(readme, out, "| a | b |\n| 1 | 2 |\n", "den3d evaluate x")
    text = readme.read_text(encoding="utf-8")
    assert "old table" not in text
    assert "| a | b |\n| 1 | 2 |" in text
    assert "![accuracy.png](docs/evaluation/coil100/accuracy.png)" in text
    assert "seconds.png" not in text  # only plots that exist are linked
    assert text.startswith("# top\n") and text.endswith("## after\n")
    # Idempotent: a second run leaves one section.
    evaluate.update_readme(readme, out, "| c |\n", "den3d evaluate y")
    text = readme.read_text(encoding="utf-8")
    assert text.count("<!-- den3d-evaluate:coil100 -->") == 1 and "| c |" in text


def test_update_readme_without_markers_is_an_error(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text("# nothing marked\n", encoding="utf-8")
    with pytest.raises(ValueError, match="den3d-evaluate:out"):
        evaluate.update_readme(readme, tmp_path / "out", "| t |", "cmd")


def _args(**kw: object) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    evaluate.add_arguments(p)
    ns = p.parse_args(["--dataset", "synthetic"])
    for k, v in kw.items():
        setattr(ns, k, v)
    return ns


def test_bad_method_trials_and_unknown_methods_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert evaluate.run(_args(methods="den,nope")) == 2
    assert "unknown method" in capsys.readouterr().err
    assert evaluate.run(_args(methods="ncm", method_trials=["ncm=x"])) == 2
    assert "METHOD=N" in capsys.readouterr().err


def test_a_file_dataset_without_data_dir_exits_2_naming_the_flag(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert evaluate.run(_args(dataset="coil-20", data_dir=None)) == 2
    assert "dataset 'coil-20' needs --data-dir" in capsys.readouterr().err


def test_from_report_rewrites_the_readme_from_report_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "coil100"
    out.mkdir()
    (out / "report.json").write_text("{not json", encoding="utf-8")
    assert evaluate.run(_args(from_report=True, out=out)) == 2
    assert "cannot read" in capsys.readouterr().err


def test_from_report_with_the_checked_in_coil100_report(tmp_path: Path) -> None:
    src = Path(__file__).resolve().parents[2] / "docs" / "evaluation" / "coil100" / "report.json"
    out = tmp_path / "coil100"
    out.mkdir()
    (out / "report.json").write_bytes(src.read_bytes())
    readme = tmp_path / "README.md"
    readme.write_text("<!-- den3d-evaluate:coil100 -->\n<!-- /den3d-evaluate:coil100 -->\n")
    assert evaluate.run(_args(from_report=True, out=out, readme=readme)) == 0
    text = readme.read_text(encoding="utf-8")
    assert "| den |" in text and "| orthographicnet |" in text and "| joint-lr |" in text
    assert "--fusion per-view-max-colour" in text and "GCA - den (95 % CI)" in text


def test_an_unknown_runtime_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert evaluate.run(_args(runtime="bogus")) == 2
    assert "unknown backbone runtime 'bogus'" in capsys.readouterr().err


def test_a_runtime_that_changes_features_is_its_own_feature_identity(tmp_path: Path) -> None:
    # An int8 A/B (issue 14) evaluates on the served int8 features, cached apart from fp32's.
    out = tmp_path / "int8"
    args = _args(
        runtime="onnxruntime-int8-static",
        methods="ncm",
        trials=1,
        synthetic_categories=3,
        synthetic_instances=3,
        out=out,
        cache_dir=tmp_path / "cache",
        no_progress=True,
    )
    assert evaluate.run(args) == 0
    report = (out / "report.md").read_text(encoding="utf-8")
    assert ":runtime=onnxruntime-int8-static" in report
    assert list((tmp_path / "cache").glob("*.npz"))  # embedded once, cached under that identity
