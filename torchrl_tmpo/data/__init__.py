"""The trajectory-group TensorDict layout shared by collectors and losses."""

from torchrl_tmpo.data.trajectory_groups import (
    LOG_PROB_REDUCTION_CODES,
    MissingEntryError,
    TrajectoryGroupKeys,
    check_layout,
    group_by_id,
    independent_groups,
)

__all__ = ["LOG_PROB_REDUCTION_CODES", "MissingEntryError", "TrajectoryGroupKeys", "check_layout", "group_by_id", "independent_groups"]
