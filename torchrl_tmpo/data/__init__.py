"""The trajectory-group TensorDict layout shared by collectors and losses."""

from torchrl_tmpo.data.trajectory_groups import (
    MissingEntryError,
    TrajectoryGroupKeys,
    check_layout,
    group_by_id,
    independent_groups,
)

__all__ = ["MissingEntryError", "TrajectoryGroupKeys", "check_layout", "group_by_id", "independent_groups"]
