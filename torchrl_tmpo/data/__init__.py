"""The data contract shared by policies, collectors and losses: every key, and the trajectory-group layout."""

from torchrl_tmpo.data.keys import (
    LOG_PROB_REDUCTION_CODES,
    CollectorKeys,
    DemonstrationKeys,
    TrajectoryGroupKeys,
    TransitionKeys,
    record_log_prob,
    replace_keys,
)
from torchrl_tmpo.data.trajectory_groups import (
    MissingEntryError,
    check_layout,
    group_by_id,
    independent_groups,
)

__all__ = [
    "LOG_PROB_REDUCTION_CODES",
    "CollectorKeys",
    "DemonstrationKeys",
    "MissingEntryError",
    "TrajectoryGroupKeys",
    "TransitionKeys",
    "check_layout",
    "group_by_id",
    "independent_groups",
    "record_log_prob",
    "replace_keys",
]
