"""Aggregate trial results into report.json, report.md and the paper-style plots.

``report.json`` holds, per method: ``gca``, ``gca_std``, ``apa``, ``apa_std``, ``apa_paper``
(the published off-by-one variant, labelled), ``alc``, ``forgetting``, ``bwt``,
``old_accuracy``/``new_accuracy``, ``seconds_per_task`` (list, mean over trials),
``hidden_units`` (list of [h1, h2] per task, mean over trials, or null), ``params``,
``peak_memory_mb``, the raw per-trial ``accuracy`` lists and orders, and the accuracy matrix
averaged over orders (``accuracy_matrix_mean``).
Std is the sample std over orders (ddof=1); ``gca_ci95`` / ``apa_ci95`` are 95 % t-intervals of
the mean; ``gca_minus_den`` holds the per-order paired differences against ``den`` (same orders,
same seeds) with their mean, std and 95 % t-interval.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from models.evaluation.metrics import mean_curve, mean_std, t_interval
from models.evaluation.protocol import MethodResult

REPORT_KEYS = (
    "gca",
    "gca_std",
    "apa",
    "apa_std",
    "apa_paper",
    "alc",
    "forgetting",
    "bwt",
    "seconds_per_task",
    "hidden_units",
    "params",
    "accuracy",
)


def _clean(value: Any) -> Any:
    """NaN/inf -> None so report.json is strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.floating | np.integer):
        return _clean(value.item())
    return value


def summarise(result: MethodResult) -> dict[str, Any]:
    """The per-method block of report.json."""
    trials = result.trials
    ms = [t.metrics for t in trials if t.metrics is not None]
    gca, gca_std = mean_std([m.gca for m in ms])
    apa, apa_std = mean_std([m.apa for m in ms])
    gca_ci = list(t_interval([m.gca for m in ms]))
    apa_ci = list(t_interval([m.apa for m in ms]))
    apa_p, apa_p_std = mean_std([m.apa_paper for m in ms])
    fgt, fgt_std = mean_std([m.forgetting for m in ms])
    bwt, bwt_std = mean_std([m.bwt for m in ms])
    secs = mean_curve([t.seconds for t in trials])
    hidden = None
    units = [t.hidden_units for t in trials if t.hidden_units is not None]
    if units and len(units) == len(trials):
        arr = np.mean(np.asarray(units, dtype=float), axis=0)
        hidden = [[float(v) for v in row] for row in arr]
    old_acc = mean_curve([m.old_accuracy for m in ms])
    new_acc = mean_curve([m.new_accuracy for m in ms])
    all_secs = [s for t in trials for s in t.seconds]
    return _clean(
        {
            "feature_kind": result.feature_kind,
            "trials": len(trials),
            "gca": gca,
            "gca_std": gca_std,
            "gca_ci95": gca_ci,
            "gca_per_order": [m.gca for m in ms],
            "apa": apa,
            "apa_std": apa_std,
            "apa_ci95": apa_ci,
            "apa_paper": apa_p,
            "apa_paper_std": apa_p_std,
            "apa_paper_note": "paper variant: sum of T per-task accuracies / (T + 1); not a mean",
            "alc": float(np.mean([m.alc for m in ms])),
            "forgetting": fgt,
            "forgetting_std": fgt_std,
            "bwt": bwt,
            "bwt_std": bwt_std,
            "old_accuracy": old_acc,
            "new_accuracy": new_acc,
            "old_accuracy_mean": mean_std(old_acc)[0],
            "new_accuracy_mean": mean_std(new_acc)[0],
            "accuracy_mean": mean_curve([t.accuracy for t in trials]),
            "seconds_per_task": secs,
            "seconds_median": float(np.median(all_secs)),
            "seconds_total": float(np.sum(all_secs) / len(trials)),
            "hidden_units": hidden,
            "params": float(np.mean([t.params[-1] for t in trials])),
            "params_per_task": mean_curve([[float(p) for p in t.params] for t in trials]),
            "peak_memory_mb": float(np.max([t.peak_memory_mb for t in trials])),
            "expansions": [int(sum(bool(e) for e in t.expanded)) for t in trials],
            "selected_units": _selected_curve(trials),
            "accuracy": [t.accuracy for t in trials],
            # Mean over orders (columns are positions in each order, so this is "the k-th
            # category taught, after task i"); the per-order matrices made a COIL-100 report
            # 2.8 MB and nothing reads them.
            "accuracy_matrix_mean": mean_matrix([t.matrix for t in trials]),
            "orders": [t.order for t in trials],
        }
    )


def paired_against(result: MethodResult, reference: MethodResult) -> dict[str, Any]:
    """GCA of ``result`` minus ``reference``'s, order by order (the orders both ran)."""
    pairs = [
        (t.metrics.gca, r.metrics.gca)
        for t, r in zip(result.trials, reference.trials, strict=False)
        if t.metrics is not None and r.metrics is not None and t.order == r.order
    ]
    diffs = [a - b for a, b in pairs]
    mean, std = mean_std(diffs)
    return {
        "reference": reference.name,
        "orders": len(diffs),
        "mean": mean,
        "std": std,
        "ci95": list(t_interval(diffs)),
        "per_order": diffs,
    }


def _selected_curve(trials: Sequence[Any]) -> list[list[float] | None] | None:
    """Per task, mean over trials of the units per layer selective retraining trained."""
    if not trials or not any(any(s for s in t.selected_units) for t in trials):
        return None
    out: list[list[float] | None] = []
    for i in range(max(len(t.selected_units) for t in trials)):
        rows = [t.selected_units[i] for t in trials if i < len(t.selected_units)]
        rows = [r for r in rows if r]
        out.append([float(v) for v in np.mean(np.asarray(rows, float), axis=0)] if rows else None)
    return out


def _selected_at(sel: Sequence[Any], hidden: Sequence[Any], task: int) -> str:
    task = min(task, len(hidden))
    if not sel or task - 1 >= len(sel) or sel[task - 1] is None:
        return "-"
    pairs = zip(sel[task - 1], hidden[task - 1], strict=False)
    return " + ".join(f"{s:.0f}/{u:.0f}" for s, u in pairs)


def mechanics_table(report: dict[str, Any]) -> str:
    """What the DEN steps did, per method with hidden layers: expansions and selection."""
    lines = [
        "| method | expansions per order (mean, range) | tasks that expanded % "
        "| units selected / hidden, task 10 | units selected / hidden, last task |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, m in report["methods"].items():
        hidden = m.get("hidden_units")
        if not hidden:
            continue
        exp = m.get("expansions") or []
        tasks = len(m.get("seconds_per_task") or []) or 1
        sel = m.get("selected_units") or []
        rate = 100 * float(np.mean(exp)) / tasks if exp else 0.0
        spread = f"{np.mean(exp):.1f} ({min(exp)}-{max(exp)})" if exp else "-"
        lines.append(
            f"| {name} | {spread} | {rate:.1f} | {_selected_at(sel, hidden, 10)} "
            f"| {_selected_at(sel, hidden, tasks)} |"
        )
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""


def build_report(results: Sequence[MethodResult], meta: dict[str, Any]) -> dict[str, Any]:
    methods = {r.name: summarise(r) for r in results}
    den = next((r for r in results if r.name == "den"), None)
    if den is not None:
        for r in results:
            if r is not den:
                methods[r.name]["gca_minus_den"] = paired_against(r, den)
    return _clean({"meta": meta, "methods": methods})


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def _at(curve: Sequence[float | None] | None, task: int) -> float | None:
    if not curve:
        return None
    return curve[min(task, len(curve)) - 1]


def _interval(ci: Sequence[float | None] | None) -> str:
    if not ci or ci[0] is None or ci[1] is None:
        return "-"
    return f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def _paired(m: dict[str, Any]) -> str:
    d = m.get("gca_minus_den")
    if not d or d.get("mean") is None:
        return "-" if "gca_minus_den" in m or "gca_ci95" in m else ""
    return f"{100 * d['mean']:+.1f} {_interval(d.get('ci95'))}"


FEATURE_LABELS = {
    "stacked": "stacked grey",
    "per-view-mean": "per-view grey, mean",
    "per-view-max": "per-view grey, max",
    "per-view-mean-colour": "per-view colour, mean",
    "per-view-max-colour": "per-view colour, max",
}


def markdown_table(report: dict[str, Any]) -> str:
    """The results table: percentages; mean ± sample std over orders, 95 % t-interval of the
    mean, and the paired per-order difference to ``den`` with its 95 % t-interval."""
    methods = report["methods"]
    n_tasks = max((len(m["seconds_per_task"]) for m in methods.values()), default=0)
    late = n_tasks
    early = min(10, n_tasks)
    head = (
        f"| method | features | orders | GCA % | GCA 95 % CI | GCA - den (95 % CI) | APA % "
        f"| APA % (paper variant) | forgetting % | BWT % "
        f"| old / new acc % | s/task median | s task {early} | s task {late} "
        f"| hidden units after task {late} | params | peak MB |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- "
        "| --- | --- | --- |\n"
    )
    rows = []
    for name, m in methods.items():
        hidden = m["hidden_units"]
        h = (
            "-"
            if not hidden
            else "+".join(f"{v:.0f}" for v in hidden[-1]) + (f" = {sum(hidden[-1]):.0f}")
        )
        kind = m.get("feature_kind", "stacked")
        rows.append(
            f"| {name} | {FEATURE_LABELS.get(kind, kind)} | {m['trials']} "
            f"| {_pct(m['gca'])} ± {_pct(m['gca_std'])} | {_interval(m.get('gca_ci95'))} "
            f"| {_paired(m)} "
            f"| {_pct(m['apa'])} ± {_pct(m['apa_std'])} | {_pct(m['apa_paper'])} "
            f"| {_pct(m['forgetting'])} | {_pct(m['bwt'])} "
            f"| {_pct(m['old_accuracy_mean'])} / {_pct(m['new_accuracy_mean'])} "
            f"| {m['seconds_median']:.3f} | {_fmt_s(_at(m['seconds_per_task'], early))} "
            f"| {_fmt_s(_at(m['seconds_per_task'], late))} | {h} | {m['params'] / 1e6:.2f} M "
            f"| {m['peak_memory_mb']:.0f} |"
        )
    table = head + "\n".join(rows) + "\n"
    from models.evaluation.open_set import open_set_at_sizes, open_set_table

    open_set = open_set_table(report)
    if open_set:
        table += (
            "\nOpen set (the untaught categories of each order are the unknowns; per order "
            "averaged over its tasks, then mean ± sample std over orders):\n\n"
            + open_set
            + "\n"
            + open_set_at_sizes(report)
        )
    return table


def _fmt_s(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def write_markdown(report: dict[str, Any], path: Path, plots: Sequence[str]) -> None:
    meta = report["meta"]
    lines = [
        f"# Open-ended evaluation: {meta.get('dataset', {}).get('name', '?')}",
        "",
        f"Generated by `{meta.get('command', 'den3d evaluate')}`.",
        "",
        f"- dataset: `{json.dumps(meta.get('dataset', {}), sort_keys=True)}`",
        f"- backbone: `{meta.get('backbone', '?')}`",
        f"- trials: {meta.get('trials')} (seed {meta.get('seed')}); every method saw the same "
        "category orders; task 1 = two categories, then one per task",
        f"- features: {meta.get('fusion', 'stacked')} (orthographicnet: its own per-view grey "
        "max input)",
        f"- split: {_split_line(meta)}",
        f"- machine: {meta.get('machine', '?')}",
        "",
        "GCA = accuracy on all categories after the last task; APA = mean over tasks of the "
        "accuracy on the categories seen so far (true mean); the paper variant divides the sum "
        "of the T per-task accuracies by T + 1, as the published numbers do. Forgetting "
        "(Chaudhry 2018) and BWT (Lopez-Paz 2017) over the categories learned before the last "
        "task. Seconds are the learning time of a task alone (no feature extraction, no "
        "testing). After ±: sample std over orders (ddof=1); CI: 95 % t-interval of the mean; "
        "GCA - den: mean of the per-order paired differences, with its 95 % t-interval.",
        "",
        markdown_table(report),
    ]
    mechanics = mechanics_table(report)
    if mechanics:
        lines += [
            "",
            "DEN mechanics (selective retraining's selection, Algorithm 2; expansion, "
            "Algorithm 3):",
            "",
            mechanics,
        ]
    notes = meta.get("notes")
    if notes:
        lines += ["", *[f"- {n}" for n in notes]]
    for p in plots:
        lines += ["", f"![{p}]({p})"]
    path.write_text("\n".join(lines) + "\n")


def _split_line(meta: dict[str, Any]) -> str:
    shots = meta.get("train_triplets")
    few = f"; {shots} training triplet(s) per category" if shots else ""
    if meta.get("split") == "validation":
        return (
            f"VALIDATION (tuning only): the last {meta.get('validation_fraction')} of each "
            f"category's training rows measured, the test split not read{few}"
        )
    return f"test (reported){few}"


def write_plots(report: dict[str, Any], out: Path) -> list[str]:
    """accuracy.png, seconds.png, hidden_units.png; returns the file names written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = report["methods"]
    written = []
    specs = [
        ("accuracy.png", "accuracy on all categories seen", "accuracy_mean", 100.0),
        ("seconds.png", "learning seconds per task", "seconds_per_task", 1.0),
    ]
    for fname, ylabel, key, scale in specs:
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for name, m in methods.items():
            curve = m.get(key) or []
            if curve:
                ax.plot(
                    range(1, len(curve) + 1),
                    [np.nan if v is None else v * scale for v in curve],
                    label=name,
                    lw=1.4,
                )
        ax.set_xlabel("task")
        ax.set_ylabel(ylabel + (" (%)" if scale == 100.0 else ""))
        if key == "seconds_per_task":
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=2)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
        written.append(fname)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, m in methods.items():
        hidden = m.get("hidden_units")
        if hidden:
            arr = np.asarray(hidden, dtype=float)
            x = range(1, len(arr) + 1)
            (line,) = ax.plot(x, arr.sum(1), label=f"{name} (h1+h2)", lw=1.6)
            ax.plot(x, arr[:, 0], ls="--", color=line.get_color(), lw=0.8, label=f"{name} h1")
            ax.plot(x, arr[:, 1], ls=":", color=line.get_color(), lw=0.8, label=f"{name} h2")
    ax.set_xlabel("task")
    ax.set_ylabel("hidden units")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "hidden_units.png", dpi=110)
    plt.close(fig)
    written.append("hidden_units.png")
    from models.evaluation.open_set import write_open_set_plots

    written += write_open_set_plots(report, out)
    return written


def mean_matrix(matrices: list[list[list[float]]]) -> list[list[float]]:
    """Element-wise mean of per-order accuracy matrices; NaN (not yet taught) stays NaN."""
    stacked = np.asarray(matrices, dtype=np.float64)
    taught = ~np.isnan(stacked)
    counts = taught.sum(axis=0)
    sums = np.where(taught, stacked, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return [[round(float(v), 4) for v in row] for row in mean]


def write_report(report: dict[str, Any], out: Path) -> list[Path]:
    """report.json, report.md and the PNGs under ``out``; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(report, separators=(",", ":"), allow_nan=False)  # compact: < 2 MB
    (out / "report.json").write_text(text + "\n")
    plots = write_plots(report, out)
    write_markdown(report, out / "report.md", plots)
    return [out / "report.json", out / "report.md", *(out / p for p in plots)]
