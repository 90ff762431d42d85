"""Losses over trajectory groups: Uni-TMPO matching and the reward-max baseline."""

from torchrl_tmpo.objectives import functional
from torchrl_tmpo.objectives.common import TrajectoryGroupLoss
from torchrl_tmpo.objectives.flow_grpo import FlowGRPOLoss
from torchrl_tmpo.objectives.flow_matching_bc import FlowMatchingBCLoss, fit_flow_matching
from torchrl_tmpo.objectives.trajectory_matching import TrajectoryMatchingLoss

__all__ = ["FlowGRPOLoss", "FlowMatchingBCLoss", "TrajectoryGroupLoss", "TrajectoryMatchingLoss", "fit_flow_matching", "functional"]
