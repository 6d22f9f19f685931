"""tuning: gradient-based tuning of jaxflex's paper controllers (uses only ``import jaxflex``).

The closed-loop loss (``LossWeights``, ``closed_loop_loss``) is a smooth function of
every gain and of the switching time, differentiated end to end through the
simulation; ``Tuner`` minimizes it over batches of perturbed maneuvers with optax,
with checkpoints and exact resume; ``random_search`` is a derivative-free baseline.
"""

import jaxflex as _jf  # noqa: F401  (turns on float64 before anything else)

from ._checkpoint import CheckpointError as CheckpointError
from ._checkpoint import checkpoint_exists as checkpoint_exists
from ._checkpoint import load_checkpoint as load_checkpoint
from ._checkpoint import save_checkpoint as save_checkpoint
from ._holdout import HOLDOUT_N_SAVE as HOLDOUT_N_SAVE
from ._holdout import HoldoutResult as HoldoutResult
from ._holdout import draw_samples as draw_samples
from ._holdout import holdout as holdout
from ._holdout import summarize_holdout as summarize_holdout
from ._loss import ACTIVE_FLOOR as ACTIVE_FLOOR
from ._loss import ADJOINTS as ADJOINTS
from ._loss import DEFAULT_LIMIT_WEIGHT as DEFAULT_LIMIT_WEIGHT
from ._loss import FEASIBILITY_TOLERANCE as FEASIBILITY_TOLERANCE
from ._loss import LIMIT_TOLERANCE as LIMIT_TOLERANCE
from ._loss import LOSS_SOLVERS as LOSS_SOLVERS
from ._loss import TERMINAL_RESOLUTION as TERMINAL_RESOLUTION
from ._loss import TERMS as TERMS
from ._loss import LossWeights as LossWeights
from ._loss import RunningCost as RunningCost
from ._loss import SimOptions as SimOptions
from ._loss import active_terms as active_terms
from ._loss import closed_loop_loss as closed_loop_loss
from ._loss import limit_excess as limit_excess
from ._loss import loss_terms as loss_terms
from ._loss import make_adjoint as make_adjoint
from ._loss import normalized_weights as normalized_weights
from ._loss import peak_inputs as peak_inputs
from ._loss import resolution_floors as resolution_floors
from ._loss import running_cost as running_cost
from ._loss import simulate_with_loss as simulate_with_loss
from ._loss import term_floor as term_floor
from ._loss import terms_from_weight_gradient as terms_from_weight_gradient
from ._params import GROUPS as GROUPS
from ._params import TUNABLE_STABILIZERS as TUNABLE_STABILIZERS
from ._params import TunableParams as TunableParams
from ._params import load_tuned as load_tuned
from ._params import save_tuned as save_tuned
from ._params import tuned_dict as tuned_dict
from ._random_search import RandomSearchResult as RandomSearchResult
from ._random_search import random_search as random_search
from ._tuner import HISTORY_COLUMNS as HISTORY_COLUMNS
from ._tuner import OPTIMIZERS as OPTIMIZERS
from ._tuner import TuneConfig as TuneConfig
from ._tuner import Tuner as Tuner
from ._tuner import TuneResult as TuneResult
from ._tuner import batch_loss as batch_loss
from ._tuner import batch_value as batch_value
from ._tuner import batch_value_and_grad as batch_value_and_grad
from ._tuner import default_optimizer as default_optimizer
from ._tuner import draw_batch as draw_batch
from ._tuner import has_initial_errors as has_initial_errors
from ._tuner import scale_by_group as scale_by_group
from ._tuner import tune as tune
