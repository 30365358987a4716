"""``den3d bench TARGET``: the benchmarks, one module per target (service, recognize, learn,
backbone, batch, overload, costs).

:mod:`tooling.bench.common` holds ``bench service`` and the helpers every target shares (a real
``den3d serve`` on loopback, latency summaries, tables, JSON). ``den3d bench ...`` calls
:func:`main` with the arguments after ``bench``; this parser, not service/cli/, knows the
targets and their options.
"""

from __future__ import annotations

import argparse
import importlib

from tooling import require_extra

#: target -> (module, help line). Each module has ``add_arguments(parser)`` and ``run(args)``.
TARGETS: dict[str, tuple[str, str]] = {
    "service": ("tooling.bench.common", "teach a few categories, then sequential recognize"),
    "recognize": ("tooling.bench.recognize", "recognize latency, throughput, breakdown"),
    "learn": ("tooling.bench.learn", "teach-to-active seconds and worker peak memory"),
    "scale": ("tooling.bench.scale", "costs from 10 to 1,000 categories (COIL-100 + transformed)"),
    "backbone": ("tooling.bench.backbone", "backbone runtimes: latency and agreement"),
    "batch": ("tooling.bench.batch", "one recognize/batch call of N against N single calls"),
    "overload": ("tooling.bench.overload", "recognize at 2x capacity: load shed, nothing lost"),
    "gate": ("tooling.bench.gate", "promotion gate: mislabelled teaches held, new ones promoted"),
    "costs": ("tooling.bench.costs", "slow bodies, decode bombs, metric labels: bounded costs"),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="den3d bench", description="Benchmarks: a real server on loopback, or the backbone."
    )
    targets = p.add_subparsers(dest="target", required=True)
    for name, (module, text) in TARGETS.items():
        bench = importlib.import_module(module)
        t = targets.add_parser(name, help=text, description=(bench.__doc__ or "").split("\n")[0])
        bench.add_arguments(t)
        t.set_defaults(func=bench.run)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    require_extra("den3d bench", "bench")
    return int(args.func(args) or 0)
