"""What a task's learning did: one :class:`PhaseReport` a training phase, one
:class:`LearningReport` a task (for the job record and the evaluation)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class PhaseReport:
    """One training phase of a task."""

    name: str
    epochs: int
    seconds: float
    train_accuracy: float
    val_accuracy: float | None
    trained_params: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class LearningReport:
    """What :meth:`DenHead.learn` did, for the job record and the evaluation."""

    kind: str  # "initial" | "new-categories" | "refine"
    new_categories: list[str]
    refined_categories: list[str]
    n_train: int
    n_val: int
    validation_source: str  # "held-out" | "training" (too few examples to hold any out)
    rehearsal: dict[str, int]
    phases: list[PhaseReport] = field(default_factory=list)
    selected_units: list[int] = field(default_factory=list)
    val_accuracy_before: float | None = None
    val_accuracy: float | None = None
    expanded: bool = False
    units_added: list[int] = field(default_factory=lambda: [0, 0])
    units_pruned: list[int] = field(default_factory=lambda: [0, 0])
    hidden_sizes: list[int] = field(default_factory=list)
    params: int = 0
    nonzero_params: int = 0
    seconds: float = 0.0
    replayed_categories: int | None = None
    """``replay_categories``: how many old categories the task's sub-head replayed (None:
    the task worked on the whole head)."""

    @property
    def phase_names(self) -> list[str]:
        return [p.name for p in self.phases]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["phase_names"] = self.phase_names
        return d
