"""torchrl_tmpo: Uni-TMPO trajectory matching for diffusion and flow policies in TorchRL."""

from torchrl_tmpo.objectives import FlowGRPOLoss, TrajectoryBalanceLoss, TrajectoryMatchingLoss

__version__ = "0.9.0"

__all__ = ["FlowGRPOLoss", "TrajectoryBalanceLoss", "TrajectoryMatchingLoss", "__version__"]
