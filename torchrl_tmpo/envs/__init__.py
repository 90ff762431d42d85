"""Environments and reward landscapes."""

from torchrl_tmpo.envs.five_peaks import FivePeakReward
from torchrl_tmpo.envs.shared_reset import HAS_GYMNASIUM_ROBOTICS, grouped_env, pointmaze_env

__all__ = ["FivePeakReward", "HAS_GYMNASIUM_ROBOTICS", "grouped_env", "pointmaze_env"]
