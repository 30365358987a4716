"""The dynamically expandable head of 3D_DEN (Jain & Kasaei), see ``shared/docs/method.md``.

Architecture: ``features -> h1 -> h2 -> one output unit per category`` (ReLU hidden layers). A
task is learned as the paper's Algorithm 4 does, with the reference code's hyper-parameters
(:class:`DenHyperParams`) and without its flaws:

* task 1 (two or more categories): train the whole network, cross-entropy + ``mu * L1``;
* later tasks: rehearsal sampling (Algorithm 1), then **selective retraining** (Algorithm 2):
  train the output layer alone, select the top hidden units with a non-zero weight into a target
  output, walk down breadth-first over non-zero weights, and retrain that sub-network alone with a
  drift penalty ``lam * ||W_S - W_S_old||^2``;
* if the accuracy on a **validation split of the taught data** (never test data) is below ``tau``:
  **dynamic expansion** (Algorithm 3): ``k`` new units per hidden layer; new units read every unit
  of the layer below but feed only new units of the layer above (and the outputs); only new units
  are trained; afterwards new units whose outgoing weights are all below ``eps`` are removed.

After every training phase, trained weights with ``|w| < zero_threshold`` are set exactly to zero;
that sparsity is what makes the selection in Algorithm 2 select anything less than everything.

The "structurally absent" connections (old h2 units never read new h1 units) are kept as a boolean
mask on ``W2`` for the life of the head, so later tasks cannot silently re-wire them.

The modules, by responsibility (docs/den.md has the measurements behind the defaults):

* :mod:`~models.den.params`: :class:`DenHyperParams` and its presets, category names;
* :mod:`~models.den.tasks`: a task's examples checked, replayed and split;
* :mod:`~models.den.network`: the arithmetic under the network (initial weights, hidden
  layers, cosines, accuracy, exact zeros);
* :mod:`~models.den.weights`: :class:`DenWeights`, the network's tensors and the operations on
  them (hidden and output layers, adding and dropping output units, expansion, pruning);
* :mod:`~models.den.training`: the optimisation loop every phase shares;
* :mod:`~models.den.phases`: Eq. 1 (first task), Eq. 2 (output layer), the masked trainer;
* :mod:`~models.den.selection`: Algorithm 2 (selection, selective retraining);
* :mod:`~models.den.expansion`: Algorithm 3's training of the new units (Eq. 4);
* :mod:`~models.den.serialization`: the ``den3d-head-v1`` safetensors format;
* :mod:`~models.den.head`: :class:`DenHead`, which holds the categories, hyper-parameters and
  a :class:`DenWeights`, and drives the above.

The phases are functions of (weights, data, hyper-parameters, generator) that train a
:class:`DenWeights` in place and return a :class:`PhaseReport`.
"""

from models.den.head import DenHead
from models.den.params import (
    MAX_CATEGORY_NAME,
    DenHyperParams,
    InputNorm,
    L1Mode,
    validate_category_name,
)
from models.den.reports import LearningReport, PhaseReport
from models.den.serialization import FORMAT_VERSION
from models.den.weights import DenWeights

__all__ = [
    "FORMAT_VERSION",
    "MAX_CATEGORY_NAME",
    "DenHead",
    "DenHyperParams",
    "DenWeights",
    "InputNorm",
    "L1Mode",
    "LearningReport",
    "PhaseReport",
    "validate_category_name",
]
