"""``den3d evaluate``: the open-ended evaluation harness (models/evaluation) from the shell.

Example::

    den3d evaluate --dataset coil-100 --data-dir ../shared/datasets/coil-100 \\
        --methods den,joint-lr,ncm,slda,knn --seed 0 --out reports/coil100

    # tuning: held-back training angles only, the test split is never read
    den3d evaluate --dataset coil-100 --data-dir ../shared/datasets/coil-100 --validation \\
        --methods joint-lr --lr-option weight_decay=1e-3 --out /tmp/val-lr

``python -m tooling.evaluate`` takes the same arguments. Only argument parsing lives here; the
work is :func:`models.evaluation.runner.run_evaluation`. Heavy imports (torch, matplotlib)
happen inside :func:`run`; the ``eval`` extra (``pip install 'den3d[eval]'``) brings them.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, cast

from tooling import require_extra

DEFAULT_METHODS = "den,den-paper,replay-mlp,finetune,joint,joint-lr,ncm,slda,knn,orthographicnet"
DEFAULT_TRIALS = 10
"""The paper's count of category orders."""


def _key_values(items: list[str], what: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"den3d evaluate: {what} must be KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _add_dataset_arguments(parser)
    _add_protocol_arguments(parser)
    _add_open_set_arguments(parser)
    _add_run_arguments(parser)
    _add_method_options(parser)
    _add_output_arguments(parser)


def _add_dataset_arguments(parser: argparse.ArgumentParser) -> None:
    """What is evaluated: dataset, methods, trials, view fusion."""
    parser.add_argument(
        "--dataset",
        required=True,
        help="coil-100, coil-20, modelnet40 (MVCNN 12-view renders), folder "
        "(<root>/<category>/<instance>/<views>) or synthetic (3D shape families)",
    )
    parser.add_argument("--data-dir", type=Path, default=None, help="dataset folder")
    parser.add_argument(
        "--methods",
        default=DEFAULT_METHODS,
        help=f"comma-separated, in table order (default: {DEFAULT_METHODS})",
    )
    parser.add_argument(
        "--trials",
        type=int,
        default=DEFAULT_TRIALS,
        help=f"random category orders, shared by every method (default {DEFAULT_TRIALS})",
    )
    parser.add_argument(
        "--fusion",
        default=None,
        help="view fusion every method reads: stacked, per-view-mean, per-view-max, "
        "per-view-mean-colour, per-view-max-colour (default: the service's DEN3D_VIEW_FUSION "
        "default); orthographicnet always reads its own per-view grey max input",
    )


def _add_protocol_arguments(parser: argparse.ArgumentParser) -> None:
    """The split: validation (tuning) runs and few-shot teaching."""
    parser.add_argument(
        "--validation",
        action="store_true",
        help="tuning run: measure on the last --validation-fraction of each category's "
        "training rows (COIL: held-back training angles) and never read the test split",
    )
    parser.add_argument(
        "--validation-fraction",
        type=float,
        default=0.25,
        help="share of each category's training rows held back by --validation (default 0.25)",
    )
    parser.add_argument(
        "--train-triplets",
        type=int,
        default=None,
        metavar="N",
        help="few-shot teaching: N training triplets per category, spread over its training "
        "rows (e.g. 1, 2, 4)",
    )


def _add_open_set_arguments(parser: argparse.ArgumentParser) -> None:
    """--open-set and the served novelty score's parameters."""
    parser.add_argument(
        "--open-set",
        action="store_true",
        help="also measure novelty after every task: the untaught categories of the order are "
        "the unknowns; AUROC, FPR at 95 %% TPR, realised false-unknown and ask rates of the "
        "served score and of the baselines (models/evaluation/open_set.py)",
    )
    parser.add_argument(
        "--novelty-target-rate",
        type=float,
        default=None,
        help="with --open-set: the false-unknown rate the served threshold is calibrated to "
        "(default: the service's DEN3D_NOVELTY_TARGET_RATE default)",
    )
    parser.add_argument(
        "--novelty-bank",
        type=int,
        default=None,
        metavar="N",
        help="with --open-set: examples banked per category by the served score (default: the "
        "service's DEN3D_NOVELTY_BANK_PER_CATEGORY default)",
    )
    parser.add_argument(
        "--novelty-calibration",
        choices=("split", "leave-one-out"),
        default=None,
        help="with --open-set: how the served threshold is calibrated (default: the service's "
        "DEN3D_NOVELTY_CALIBRATION default)",
    )


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Seed, report folder, feature cache, backbone and dataset size."""
    parser.add_argument("--seed", type=int, default=0, help="random seed (category orders)")
    parser.add_argument(
        "--out", type=Path, default=Path("reports/evaluation"), help="report folder"
    )
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="feature cache (default $DEN3D_CACHE_DIR or ~/.cache/den3d/features)",
    )
    parser.add_argument("--no-cache", action="store_true", help="embed again, store nothing")
    parser.add_argument("--backbone", default="efficientnet-lite0", help="backbone spec")
    parser.add_argument("--image-size", type=int, default=128, help="stacked-view side (px)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument(
        "--runtime",
        default=None,
        help="backbone runtime (as DEN3D_BACKBONE_RUNTIME: eager, channels-last, onnxruntime, "
        "onnxruntime-int8-static, ...); default: the library's channels-last, the same features "
        "as onnxruntime. int8 ones are calibrated as den3d serve calibrates them",
    )
    parser.add_argument(
        "--max-categories", type=int, default=None, help="use only the first N categories"
    )
    parser.add_argument(
        "--synthetic-categories", type=int, default=40, help="synthetic shape families"
    )
    parser.add_argument(
        "--synthetic-instances", type=int, default=30, help="instances per synthetic family"
    )


def _add_method_options(parser: argparse.ArgumentParser) -> None:
    """Per-method trials and hyper-parameter overrides."""
    parser.add_argument(
        "--method-trials",
        action="append",
        default=[],
        metavar="METHOD=N",
        help="fewer trials for a slow method, e.g. den-paper=1 (repeatable)",
    )
    parser.add_argument(
        "--den-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a DenHyperParams.fast() field of `den` (JSON value; repeatable)",
    )
    parser.add_argument(
        "--joint-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an MlpConfig field of `joint` (e.g. optimizer=sgd, hidden=[2048,512])",
    )
    parser.add_argument(
        "--lr-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a LogisticConfig field of `joint-lr` (e.g. weight_decay=1e-3)",
    )


def _add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """report.md notes, --from-report, --readme and progress bars."""
    parser.add_argument("--note", action="append", default=[], help="a line for report.md")
    parser.add_argument(
        "--from-report",
        action="store_true",
        help="run nothing: print the table of the report already in --out (and --readme it)",
    )
    parser.add_argument(
        "--readme",
        type=Path,
        default=None,
        help="also write the table and plots into this Markdown file, between the lines "
        "'<!-- den3d-evaluate:NAME -->' and '<!-- /den3d-evaluate:NAME -->' (NAME: the --out "
        "folder's name); the markers must already be there",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


class _Refused(Exception):
    """A usage error: :func:`run` prints ``den3d evaluate: <message>`` and returns 2."""


@dataclass
class _Options:
    """The validated method, fusion and novelty options of a run."""

    methods: list[str]
    trials_for: dict[str, int]
    den_over: dict[str, Any]
    joint_over: dict[str, Any]
    lr_over: dict[str, Any]
    fusion: str
    novelty: Any


def run(args: argparse.Namespace, command: str | None = None) -> int:
    """Run the evaluation ``args`` ask for; ``command`` is the command line reports record
    (default: ``den3d evaluate`` and this process's arguments)."""
    from models.evaluation.runner import markdown_table, run_evaluation

    if args.from_report:
        return _from_report(args)
    try:
        options = _validated_options(args)
        dataset, backbone = _load_inputs(args)
        print(f"dataset {json.dumps(dataset.summary())}", flush=True)
        config = _build_config(args, options, command)
        report = run_evaluation(dataset, backbone, config)
        print()
        print(markdown_table(report))
        print(f"wrote {config.out / 'report.json'}, report.md and plots")
        _write_readme(args, config, report)
    except _Refused as exc:
        print(f"den3d evaluate: {exc}", file=sys.stderr)
        return 2
    return 0


def _validated_options(args: argparse.Namespace) -> _Options:
    """Check the method, override, fusion, novelty and few-shot arguments (:class:`_Refused`)."""
    from models.evaluation.methods import METHODS
    from models.views import VIEW_FUSIONS

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise _Refused(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")
    items = [part for item in args.method_trials for part in item.split(",") if part]
    try:
        trials_for = {k: int(v) for k, v in _key_values(items, "--method-trials").items()}
    except (TypeError, ValueError):
        raise _Refused(f"--method-trials wants METHOD=N, got {items}") from None
    den_over = _key_values(args.den_option, "--den-option")
    if "hidden" in den_over:
        den_over["hidden"] = tuple(den_over["hidden"])
    joint_over = _key_values(args.joint_option, "--joint-option")
    if "hidden" in joint_over:
        joint_over["hidden"] = tuple(joint_over["hidden"])
    lr_over = _key_values(args.lr_option, "--lr-option")
    fusion = args.fusion or _service_default_fusion()
    if fusion not in VIEW_FUSIONS:
        raise _Refused(f"unknown --fusion {fusion!r}; known: {', '.join(VIEW_FUSIONS)}")
    try:
        novelty = _service_novelty(
            args.novelty_target_rate, args.novelty_calibration, args.novelty_bank
        )
    except ValueError as exc:
        raise _Refused(str(exc)) from exc
    if args.train_triplets is not None and args.train_triplets < 1:
        raise _Refused("--train-triplets must be >= 1")
    return _Options(methods, trials_for, den_over, joint_over, lr_over, fusion, novelty)


def _load_inputs(args: argparse.Namespace) -> tuple[Any, Any]:
    """The dataset and the backbone ``args`` name (:class:`_Refused` when they cannot load)."""
    from models.backbone import build_backbone
    from models.errors import Den3dError
    from models.evaluation.datasets import DataDirRequiredError, load_dataset

    try:
        dataset = load_dataset(
            args.dataset,
            args.data_dir,
            seed=args.seed,
            max_categories=args.max_categories,
            synthetic_categories=args.synthetic_categories,
            synthetic_instances=args.synthetic_instances,
        )
        backbone = build_backbone(
            args.backbone,
            image_size=args.image_size,
            num_threads=args.threads,
            runtime=args.runtime,
        )
    except DataDirRequiredError as exc:
        raise _Refused(f"dataset {exc.dataset!r} needs --data-dir") from exc
    except Den3dError as exc:
        raise _Refused(str(exc)) from exc
    return dataset, backbone


def _build_config(args: argparse.Namespace, options: _Options, command: str | None) -> Any:
    """The :class:`models.evaluation.runner.EvaluationConfig` of the run."""
    from models.evaluation.methods import JOINT_CONFIG, LogisticConfig
    from models.evaluation.runner import EvaluationConfig

    joint_over, lr_over = options.joint_over, options.lr_over
    return EvaluationConfig(
        methods=options.methods,
        trials=args.trials,
        seed=args.seed,
        out=args.out,
        cache_dir=args.cache_dir,
        use_cache=not args.no_cache,
        progress=not args.no_progress,
        trials_for=options.trials_for,
        den_overrides=options.den_over,
        joint_config=replace(JOINT_CONFIG, **joint_over) if joint_over else None,
        logistic_config=LogisticConfig(**lr_over) if lr_over else None,
        fusion=options.fusion,
        validation=args.validation,
        validation_fraction=args.validation_fraction,
        train_triplets=args.train_triplets,
        open_set=args.open_set,
        novelty=options.novelty,
        command=command
        or command_line(sys.argv[2:] if sys.argv[1:2] == ["evaluate"] else sys.argv[1:]),
        notes=list(args.note),
    )


def _write_readme(args: argparse.Namespace, config: Any, report: dict[str, Any]) -> None:
    """With ``--readme``, write the run's table into it (refused for a --validation run)."""
    if args.readme is None:
        return
    if args.validation:
        raise _Refused("a --validation run is tuning, not a reported table; --readme refused")
    try:
        update_readme(args.readme, config.out, readme_table(report), str(config.command))
    except ValueError as exc:
        raise _Refused(str(exc)) from exc
    print(f"updated {args.readme}")


def _service_default_fusion() -> str:
    from service.settings import Settings

    return str(Settings.model_fields["view_fusion"].default)


def _service_novelty(
    target_rate: float | None, calibration: str | None = None, bank: int | None = None
) -> Any:
    """The novelty parameters a service on its defaults would fit (service/learning/worker.py)."""
    from models.novelty import CalibrationRule, NoveltyParams
    from service.settings import Settings

    fields = Settings.model_fields
    return NoveltyParams(
        kind=fields["novelty_kind"].default,
        target_rate=(fields["novelty_target_rate"].default if target_rate is None else target_rate),
        bank_per_category=fields["novelty_bank_per_category"].default if bank is None else bank,
        calibration=cast("CalibrationRule", calibration or fields["novelty_calibration"].default),
    )


def _from_report(args: argparse.Namespace) -> int:
    """Print (and with ``--readme`` write) the table of an existing ``--out`` report."""
    from models.evaluation.runner import markdown_table

    path = args.out / "report.json"
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        print(f"den3d evaluate: cannot read {path}: {exc}", file=sys.stderr)
        return 2
    print(markdown_table(report))
    if args.readme is not None:
        try:
            command = str(report["meta"]["command"])
            update_readme(args.readme, args.out, readme_table(report), command)
        except (ValueError, KeyError) as exc:
            print(f"den3d evaluate: {exc}", file=sys.stderr)
            return 2
        print(f"updated {args.readme}")
    return 0


def readme_table(report: dict[str, Any]) -> str:
    """What a README section shows: an --open-set run's open-set tables (its accuracy table is
    in its report.md), otherwise the results table."""
    from models.evaluation.open_set import open_set_at_sizes, open_set_table
    from models.evaluation.runner import markdown_table

    open_set = open_set_table(report)
    if open_set:
        return open_set + "\n" + open_set_at_sizes(report)
    return markdown_table(report)


OPEN_SET_PLOTS = ("open_set_auroc.png", "ask_rate.png")
RESULT_PLOTS = ("accuracy.png", "seconds.png", "hidden_units.png")


def update_readme(readme: Path, out: Path, table: str, command: str) -> None:
    """Replace the marked section of ``readme`` with ``table`` and links to the plots (an
    --open-set run's: its open-set plots)."""
    name = out.name
    start, end = f"<!-- den3d-evaluate:{name} -->", f"<!-- /den3d-evaluate:{name} -->"
    text = readme.read_text(encoding="utf-8")
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"{readme} has no section marked {start} ... {end}")
    try:
        rel = out.resolve().relative_to(readme.resolve().parent)
    except ValueError:
        rel = out.resolve()
    names = OPEN_SET_PLOTS if (out / OPEN_SET_PLOTS[0]).exists() else RESULT_PLOTS
    plots = " ".join(f"![{p}]({rel.as_posix()}/{p})" for p in names if (out / p).exists())
    body = (
        f"{start}\n_Generated by `{command}`; full report: [{rel.as_posix()}/report.md]"
        f"({rel.as_posix()}/report.md)._\n\n{table.strip()}\n\n{plots}\n{end}"
    )
    readme.write_text(text[:i] + body + text[j + len(end) :], encoding="utf-8")


def command_line(argv: list[str]) -> str:
    """The ``den3d evaluate ...`` command a report records (also for ``python -m
    tooling.evaluate``, which takes the same arguments)."""
    return " ".join(["den3d evaluate", *(shlex.quote(a) for a in argv)])


def main(argv: list[str] | None = None) -> int:
    """``den3d evaluate`` (service/cli/tools.py hands it the arguments after ``evaluate``) and
    ``python -m tooling.evaluate``."""
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(
        prog="den3d evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    require_extra("den3d evaluate", "eval")
    return run(args, command_line(argv))


if __name__ == "__main__":
    sys.exit(main())
