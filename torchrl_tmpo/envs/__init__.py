"""Environments and reward landscapes."""

from torchrl_tmpo.envs.five_peaks import FivePeakReward

__all__ = ["FivePeakReward"]
