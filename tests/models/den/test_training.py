"""The optimisation loop (models/den/training.py): the fixed-budget and epoch loops, the one
validation helper they share, and the best weights they keep."""

from __future__ import annotations

import hashlib
from dataclasses import replace

import pytest
import torch

from models.den import DenHead, DenHyperParams, training
from models.den.tasks import TaskData
from models.den.training import (
    BestWeights,
    Objective,
    PhaseRun,
    epoch_loop,
    fit,
    fixed_budget_loop,
    validation_accuracy,
)
from tests.models.den.helpers import DIM, accuracy, clusters, learn_sequence, small

N = 10  # training rows of the fake task: 2 batches of 5 (batch_size 5 below)


def _hp(**kw: object) -> DenHyperParams:
    return DenHyperParams(hidden=(2, 2), **kw)  # type: ignore[arg-type]


class _Recorder:
    """A fake step and validation: counts calls, returns scripted validation accuracies."""

    def __init__(self, correct: int = 0, accuracies: list[float] | None = None) -> None:
        self.steps: list[int] = []
        self.validations = 0
        self.correct = correct
        self.accuracies = accuracies or []

    def step(self, idx: torch.Tensor) -> int:
        self.steps.append(len(idx))
        return min(self.correct, len(idx))

    def validate(self) -> float:
        self.validations += 1
        if not self.accuracies:
            return 0.5
        return self.accuracies[min(self.validations, len(self.accuracies)) - 1]


def test_validation_accuracy_is_the_share_of_validation_rows_right() -> None:
    logits = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0]])

    def forward(idx: torch.Tensor | None, val: bool) -> torch.Tensor:
        assert idx is None and val
        return logits

    assert validation_accuracy(forward, torch.tensor([0, 1, 1, 1])) == 0.75


def test_best_weights_keep_ties_as_the_later_weights_and_restore_them() -> None:
    p = torch.zeros(2, requires_grad=True)
    best = BestWeights([p])
    assert best.restore() is None
    assert best.offer(0.5)
    with torch.no_grad():
        p.fill_(1.0)
    assert best.offer(0.5)  # a tie keeps the later weights
    with torch.no_grad():
        p.fill_(2.0)
    assert not best.offer(0.4)
    assert best.restore() == 0.5
    assert p.tolist() == [1.0, 1.0]


def test_fixed_budget_runs_exactly_its_steps_across_epochs_and_validates_ten_times() -> None:
    rec = _Recorder()
    best = BestWeights([torch.zeros(1)])
    result = fixed_budget_loop(_run(_hp(steps_per_phase=23, batch_size=5), rec, best))
    assert len(rec.steps) == 23  # 11 epochs of 2 batches and one more batch
    assert result.epochs == 12
    assert rec.validations == 12  # every 2nd step (23 // 10), and the last one
    assert best.state is not None


def test_epoch_loop_stops_after_perfect_epochs_and_at_max_steps() -> None:
    perfect = _Recorder(correct=5)
    result = epoch_loop(_run(_hp(batch_size=5, perfect_epochs_to_stop=3), perfect))
    assert result.epochs == 3 and result.train_accuracy == 1.0
    assert perfect.validations == 3  # one per epoch
    capped = _Recorder()
    result = epoch_loop(_run(_hp(batch_size=5, max_steps=5), capped))
    assert len(capped.steps) == 5 and result.epochs == 3  # the third epoch stops mid-way


def test_epoch_loop_with_patience_stops_when_validation_stalls_and_offers_each_epoch() -> None:
    rec = _Recorder(accuracies=[0.3, 0.6, 0.5, 0.5, 0.4])
    best = BestWeights([torch.zeros(1)])
    result = epoch_loop(_run(_hp(batch_size=5, val_patience=2), rec, best))
    assert result.epochs == 4 and result.val_accuracy == 0.5
    assert best.accuracy == 0.6
    without = _Recorder(accuracies=[0.3, 0.6, 0.5, 0.5, 0.4])
    unused = BestWeights([torch.zeros(1)])
    epoch_loop(_run(_hp(batch_size=5, max_epochs=5), without, unused))
    assert without.validations == 5 and unused.state is None


def test_fit_reports_the_kept_validation_accuracy_and_restores_its_weights() -> None:
    """Both loops go through fit the same way: on a learnable toy task the phase ends at the
    best weights it validated."""
    x = torch.tensor([[1.0, 0.0], [0.0, 1.0]] * 5)
    y = torch.tensor([0, 1] * 5)
    data = TaskData(x, y, x, y, held_out=False)
    for hp in (_hp(batch_size=5, steps_per_phase=20, lr=0.1), _hp(batch_size=5, lr=0.1)):
        w = torch.zeros((2, 2), requires_grad=True)

        def forward(idx: torch.Tensor | None, val: bool, w: torch.Tensor = w) -> torch.Tensor:
            rows = x if idx is None or val else x[idx]
            return rows @ w.T

        report = fit(hp, "toy", data, Objective([w], forward, [(w, None)]), _gen())
        assert report.name == "toy" and report.trained_params == 4
        assert report.val_accuracy == 1.0 == validation_accuracy(forward, y)


def _gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


def _run(hp: DenHyperParams, rec: _Recorder, best: BestWeights | None = None) -> PhaseRun:
    """A loop's inputs over the fake step and validation of ``rec``, on N rows."""
    return PhaseRun(hp, rec.step, rec.validate, best or BestWeights([]), N, _gen())


def test_multi_tensor_adam_learns_the_same_bytes_as_the_per_tensor_loop(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``adam`` uses PyTorch's foreach update for speed; the heads it learns must be exactly
    those of the default per-tensor loop, so no learned head or reported figure moved."""
    train, _ = clusters(seed=5, n=8)
    hp = small(cosine_scale=24.0, input_skip=True, steps_per_phase=20, lam=0.01, mu=0.0)
    blobs = []
    for foreach in (True, False):
        monkeypatch.setattr(
            training,
            "adam",
            lambda p, lr, kernel="foreach", f=foreach: torch.optim.Adam(p, lr=lr, foreach=f),
        )
        head = DenHead(DIM, hp)
        learn_sequence(head, train, rehearse=True)
        blobs.append(hashlib.sha256(head.to_bytes()).hexdigest())
    assert blobs[0] == blobs[1]


def test_adam_is_the_multi_tensor_update() -> None:
    opt = training.adam([torch.zeros(2, requires_grad=True)], 1e-3)
    assert opt.defaults["foreach"] is True


def test_the_fused_adam_is_chosen_by_the_hyper_parameter_and_learns_another_head() -> None:
    """``adam='fused'`` is a different rounding of the same update: the head learns (as well,
    on these clusters) but is not the same bytes, which is why it is a versioned
    hyper-parameter and not a silent swap."""
    assert training.adam([torch.zeros(2, requires_grad=True)], 1e-3, "fused").defaults["fused"]
    train, test = clusters(seed=5, n=8)
    hp = small(cosine_scale=24.0, input_skip=True, steps_per_phase=20, lam=0.01, mu=0.0)
    blobs, accs = [], []
    for kernel in ("foreach", "fused"):
        head = DenHead(DIM, replace(hp, adam=kernel))
        learn_sequence(head, train, rehearse=True)
        blobs.append(head.to_bytes())
        accs.append(accuracy(head, test, head.categories))
    assert blobs[0] != blobs[1]
    assert DenHead.from_bytes(blobs[1]).hparams.adam == "fused"
    assert accs[1] >= 0.9 and abs(accs[1] - accs[0]) <= 0.1, accs
