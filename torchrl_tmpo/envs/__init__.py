"""Environments and reward landscapes."""

from torchrl_tmpo.envs.five_peaks import FivePeakReward
from torchrl_tmpo.envs.robosuite_env import HAS_ROBOSUITE, SUCCESS_KEY, robosuite_env, robosuite_group_env
from torchrl_tmpo.envs.shared_reset import HAS_GYMNASIUM_ROBOTICS, grouped_env, pointmaze_env
from torchrl_tmpo.envs.wall_detour import ROUTE_LEFT, ROUTE_NONE, ROUTE_RIGHT, WallDetourEnv
from torchrl_tmpo.envs.wall_detour_demos import scripted_rollout, wall_detour_demonstrations

__all__ = [
    "FivePeakReward",
    "HAS_GYMNASIUM_ROBOTICS",
    "HAS_ROBOSUITE",
    "ROUTE_LEFT",
    "ROUTE_NONE",
    "ROUTE_RIGHT",
    "SUCCESS_KEY",
    "WallDetourEnv",
    "grouped_env",
    "pointmaze_env",
    "robosuite_env",
    "robosuite_group_env",
    "scripted_rollout",
    "wall_detour_demonstrations",
]
