"""Cost of a version's novelty model (models/novelty.py) at 10, 100 and 1,000 categories.

Synthetic 1280-d features, 32 stored per category; prints the calibration (fit) time the worker
pays per learned version and the per-recognize score time, for 16 and 32 banked per category,
and, for 16 banked, the fit with every banked row calibrated (no ``max_calibration_rows`` cap:
the uncapped cost, quadratic in the bank). Single-threaded BLAS, as the worker runs.
From the repository root:

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 .venv/bin/python docs/bench/novelty_cost.py
"""

from __future__ import annotations

import time

import numpy as np

from models.novelty import NoveltyModel, NoveltyParams


def main() -> None:
    rng = np.random.default_rng(0)
    for categories in (10, 100, 1000):
        data = {f"c{i}": rng.normal(size=(32, 1280)).astype(np.float32) for i in range(categories)}
        for bank in (16, 32):
            t0 = time.perf_counter()
            model = NoveltyModel.fit(data, NoveltyParams(bank_per_category=bank))
            fit_s = time.perf_counter() - t0
            uncapped = ""
            if bank == 16:
                t0 = time.perf_counter()
                full = NoveltyModel.fit(
                    data, NoveltyParams(bank_per_category=bank, max_calibration_rows=10**9)
                )
                uncapped = (
                    f" (every row: {time.perf_counter() - t0:.3f} s, threshold "
                    f"{full.threshold:.4f} vs {model.threshold:.4f})"
                )
            x = rng.normal(size=(1, 1280)).astype(np.float32)
            for _ in range(20):
                model.score(x)
            times = []
            for _ in range(300):
                t0 = time.perf_counter()
                model.score(x)
                times.append(time.perf_counter() - t0)
            print(
                f"{categories:4d} categories x {bank:2d} banked: fit {fit_s:.3f} s{uncapped}, "
                f"score p50 {np.median(times) * 1000:.3f} ms, p90 "
                f"{np.quantile(times, 0.9) * 1000:.3f} ms"
            )


if __name__ == "__main__":
    main()
