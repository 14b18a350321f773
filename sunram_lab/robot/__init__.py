"""The Sunram 7: model (Table I), kinematics (eq. 1-9), workspace maps (II-B.3)."""

from ..errors import UnreachableError
from .discretise import (
    Discretisation,
    grid_search,
    joint_effect_search,
    optimal_steps,
    pareto_front,
    round_steps,
)
from .kinematics import (
    REASONS,
    IKResult,
    direction_from_q,
    forward,
    forward_pose,
    inverse,
    inverse_batch,
)
from .model import SUNRAM7, SUNRAM7_TABLE_I, RobotModel, load_model

__all__ = [
    "SUNRAM7",
    "SUNRAM7_TABLE_I",
    "RobotModel",
    "load_model",
    "forward",
    "forward_pose",
    "inverse",
    "inverse_batch",
    "direction_from_q",
    "IKResult",
    "REASONS",
    "UnreachableError",
    "Discretisation",
    "round_steps",
    "grid_search",
    "joint_effect_search",
    "optimal_steps",
    "pareto_front",
]
