"""Validation screen of the closed-form learners' coefficients: ``lda-shrunk``'s shrinkage and
``ranpac``'s ridge coefficient (module constants of models/evaluation/methods.py), run through
``den3d evaluate --validation`` so only held-back training rows are read.

    .venv/bin/python docs/evaluation/tuning/closed_form_screen.py OUT -- EVALUATE-ARGS...

writes one report per value under OUT (lda-A, ranpac-L).
"""

from __future__ import annotations

import sys
from dataclasses import replace

from models.evaluation import methods
from tooling import evaluate

SHRINKAGES = (0.01, 0.03, 0.1, 0.3, 1.0)
LAMBDAS = (0.1, 1.0, 10.0, 100.0, 1000.0)


def main(argv: list[str]) -> int:
    out, rest = argv[0], argv[argv.index("--") + 1 :]
    for a in SHRINKAGES:
        methods.LDA_SHRINKAGE = a
        evaluate.main([*rest, "--validation", "--methods", "lda-shrunk", "--out", f"{out}/lda-{a}"])
    for lam in LAMBDAS:
        methods.RANPAC_CONFIG = replace(methods.RANPAC_CONFIG, lam=lam)
        evaluate.main(
            [*rest, "--validation", "--methods", "ranpac", "--out", f"{out}/ranpac-{lam}"]
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
