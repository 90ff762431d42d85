"""Losses over trajectory groups: Uni-TMPO matching, trajectory balance and the reward-max baseline."""

from torchrl_tmpo.objectives import functional
from torchrl_tmpo.objectives.common import VALIDATION_MODES, TrajectoryGroupLoss
from torchrl_tmpo.objectives.flow_grpo import FlowGRPOLoss
from torchrl_tmpo.objectives.flow_matching_bc import FlowMatchingBCLoss, fit_flow_matching
from torchrl_tmpo.objectives.trajectory_balance import TrajectoryBalanceLoss
from torchrl_tmpo.objectives.trajectory_matching import (
    DEFAULT_KL_BUDGET,
    DEFAULT_TRUST_REGION,
    TrajectoryMatchingLoss,
)

__all__ = [
    "DEFAULT_KL_BUDGET",
    "DEFAULT_TRUST_REGION",
    "FlowGRPOLoss",
    "FlowMatchingBCLoss",
    "TrajectoryBalanceLoss",
    "TrajectoryGroupLoss",
    "TrajectoryMatchingLoss",
    "VALIDATION_MODES",
    "fit_flow_matching",
    "functional",
]
