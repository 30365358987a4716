"""The optimisation loop every training phase shares.

A phase hands :func:`fit` an :class:`Objective` (its parameters, forward pass and penalties).
:func:`fit` runs Adam over mini-batches in one of two loops, chosen by ``steps_per_phase``:

* :func:`fixed_budget_loop`: exactly ``steps_per_phase`` steps, validation ten times, the best
  weights kept (a task's cost stays flat as the rehearsed set grows; not in the paper);
* :func:`epoch_loop`: the reference code's epochs with early stopping after
  ``perfect_epochs_to_stop`` perfect epochs, optionally capped by ``max_steps`` and stopped by
  ``val_patience`` (keeping the best epoch).

Both validate through the one helper :func:`validation_accuracy` and keep weights through
:class:`BestWeights` (ties keep the later, longer-trained weights).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from models.den.network import accuracy
from models.den.params import AdamKernel, DenHyperParams
from models.den.reports import PhaseReport
from models.den.tasks import TaskData

Forward = Callable[[torch.Tensor | None, bool], torch.Tensor]
"""``forward(idx, val)``: logits of the validation rows (``val``), of all training rows
(``idx`` None) or of the training rows ``idx``."""
Step = Callable[[torch.Tensor], int]
"""One optimiser step on the training rows ``idx``; returns how many it classified right."""


@dataclass(frozen=True)
class Objective:
    """What one phase optimises: ``params`` through ``forward``, cross-entropy plus L1 on
    ``l1_terms`` (weight, optional 0/1 mask) as ``l1_mode`` says, plus ``extra_penalty``.
    ``grad_hook`` runs between backward and the optimiser step, ``after_step`` after it."""

    params: list[torch.Tensor]
    forward: Forward
    l1_terms: Sequence[tuple[torch.Tensor, torch.Tensor | None]]
    extra_penalty: Callable[[], torch.Tensor] | None = None
    grad_hook: Callable[[], None] | None = None
    after_step: Callable[[], None] | None = None


@dataclass
class LoopResult:
    """What a loop ran: epochs started, training accuracy, the last validation accuracy."""

    epochs: int
    train_accuracy: float
    val_accuracy: float | None


class BestWeights:
    """The best validation accuracy offered so far and a copy of the weights that had it."""

    def __init__(self, params: Sequence[torch.Tensor]) -> None:
        self.params = list(params)
        self.accuracy = -1.0
        self.state: list[torch.Tensor] | None = None

    def offer(self, val_accuracy: float) -> bool:
        """Keep the current weights if they are at least as good (ties: the later weights,
        since a tiny validation split is at 100 % after one step); True if kept."""
        if val_accuracy < self.accuracy:
            return False
        self.accuracy = val_accuracy
        self.state = [p.detach().clone() for p in self.params]
        return True

    def restore(self) -> float | None:
        """Copy the kept weights back into the parameters; their accuracy, None if none kept."""
        if self.state is None:
            return None
        with torch.no_grad():
            for p, b in zip(self.params, self.state, strict=True):
                p.copy_(b)
        return self.accuracy


def validation_accuracy(forward: Forward, y_val: torch.Tensor) -> float:
    """Accuracy of the current weights on the validation rows."""
    with torch.no_grad():
        return accuracy(forward(None, True), y_val)


@dataclass(frozen=True)
class PhaseRun:
    """What a loop drives: the step and validation of one phase, the best weights it keeps,
    and the ``n`` training rows it shuffles with ``gen``."""

    hp: DenHyperParams
    step: Step
    validate: Callable[[], float]
    best: BestWeights
    n: int
    gen: torch.Generator

    def epoch(self) -> list[torch.Tensor]:
        """One epoch: a fresh permutation of the rows cut into mini-batches."""
        perm = torch.randperm(self.n, generator=self.gen)
        size = self.hp.batch_size
        return [perm[start : start + size] for start in range(0, self.n, size)]


def fixed_budget_loop(run: PhaseRun) -> LoopResult:
    """Exactly ``hp.steps_per_phase`` steps (batches drawn across epochs), the same work
    whatever the amount of task data; validated every tenth of the budget and at its end."""
    hp = run.hp
    assert hp.steps_per_phase is not None
    budget = hp.steps_per_phase
    check = max(1, budget // 10)
    epochs = done = correct = seen = 0
    val_acc: float | None = None
    while done < budget:
        epochs += 1
        for idx in run.epoch():
            correct += run.step(idx)
            seen += len(idx)
            done += 1
            if done % check == 0 or done == budget:
                val_acc = run.validate()
                run.best.offer(val_acc)
            if done >= budget:
                break
    return LoopResult(epochs, correct / max(seen, 1), val_acc)


def epoch_loop(run: PhaseRun) -> LoopResult:
    """Up to ``hp.max_epochs`` epochs (and ``hp.max_steps`` steps), validated after each;
    stops after ``perfect_epochs_to_stop`` epochs at 100 % training accuracy or, with
    ``val_patience``, when validation accuracy stalls (offering each epoch to ``best``)."""
    hp = run.hp

    def capped(steps: int) -> bool:
        return hp.max_steps is not None and steps >= hp.max_steps

    epochs = steps = perfect = since_best = 0
    train_acc = 0.0
    val_acc: float | None = None
    for _epoch in range(hp.max_epochs):
        if capped(steps):
            break
        epochs += 1
        correct = seen = 0
        for idx in run.epoch():
            if capped(steps):
                break
            correct += run.step(idx)
            seen += len(idx)
            steps += 1
        train_acc = correct / max(seen, 1)
        val_acc = run.validate()
        if hp.val_patience > 0:
            if run.best.offer(val_acc):
                since_best = 0
            else:
                since_best += 1
                if since_best >= hp.val_patience:
                    break
        perfect = perfect + 1 if train_acc >= 1.0 else 0
        if perfect >= hp.perfect_epochs_to_stop:
            break
    return LoopResult(epochs, train_acc, val_acc)


def adam(params: list[torch.Tensor], lr: float, kernel: AdamKernel = "foreach") -> torch.optim.Adam:
    """Adam with the multi-tensor ("foreach") update, or the fused one (``hp.adam``).

    PyTorch picks the per-tensor loop on the CPU by default; on a head's handful of tensors the
    multi-tensor one does the same arithmetic (the learned heads are the same bytes,
    tests/models/den/test_training.py) in fewer dispatches (less time per task; docs/den.md).
    The fused kernel makes one pass over each tensor and
    rounds differently: other heads, as accurate on validation rows
    (docs/evaluation/ablation.md)."""
    if kernel == "fused":
        return torch.optim.Adam(params, lr=lr, fused=True)
    return torch.optim.Adam(params, lr=lr, foreach=True)


def adam_step(hp: DenHyperParams, objective: Objective, y_train: torch.Tensor) -> Step:
    """The step function of one phase: Adam on the objective's loss, then the proximal L1
    shrink (``l1_mode='proximal'``) and ``after_step``."""
    proximal = hp.l1_mode == "proximal"
    opt = adam(objective.params, hp.lr, hp.adam)

    def penalty() -> torch.Tensor:
        total = torch.zeros(())
        if not proximal and hp.mu > 0:  # mu = 0 (fast preset): nothing to add or backprop
            for w, m in objective.l1_terms:
                total = total + hp.mu * (w.abs() if m is None else (w * m).abs()).sum()
        if objective.extra_penalty is not None:
            total = total + objective.extra_penalty()
        return total

    def shrink() -> None:
        # ISTA soft-threshold by lr * mu: exact zeros where the data does not hold a weight up.
        with torch.no_grad():
            by = hp.lr * hp.mu
            for w, m in objective.l1_terms:
                shrunk = torch.sign(w) * torch.clamp(w.abs() - by, min=0.0)
                w.copy_(shrunk if m is None else torch.where(m.bool(), shrunk, w))

    def step(idx: torch.Tensor) -> int:
        opt.zero_grad(set_to_none=True)
        out = objective.forward(idx, False)
        loss = F.cross_entropy(out, y_train[idx]) + penalty()
        loss.backward()
        if objective.grad_hook is not None:
            objective.grad_hook()
        opt.step()
        if proximal and hp.mu > 0:
            shrink()
        if objective.after_step is not None:
            objective.after_step()
        return int((out.detach().argmax(dim=1) == y_train[idx]).sum())

    return step


def warm_up() -> None:
    """Pay torch's one-time cost of a first optimiser step now (the first ``torch.optim.Adam``
    imports ``torch._dynamo``, seconds of start-up), so it does not land on the first
    task a freshly started worker learns."""
    for kernel in ("foreach", "fused"):
        weight = torch.zeros(2, requires_grad=True)
        opt = adam([weight], 1e-3, kernel)
        (weight * weight).sum().backward()
        opt.step()


def fit(
    hp: DenHyperParams, name: str, data: TaskData, objective: Objective, gen: torch.Generator
) -> PhaseReport:
    """Train one phase; the parameters end at the best weights kept, if any were."""
    t0 = time.perf_counter()
    best = BestWeights(objective.params)

    def validate() -> float:
        return validation_accuracy(objective.forward, data.y_val)

    step = adam_step(hp, objective, data.y_train)
    run = PhaseRun(hp, step, validate, best, len(data.y_train), gen)
    result = fixed_budget_loop(run) if hp.steps_per_phase is not None else epoch_loop(run)
    kept = best.restore()
    val_acc = result.val_accuracy if kept is None else kept
    trained = sum(int(p.numel()) for p in objective.params)
    return PhaseReport(
        name, result.epochs, time.perf_counter() - t0, result.train_accuracy, val_acc, trained
    )
