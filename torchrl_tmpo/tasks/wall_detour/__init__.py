"""WallDetour: a 2-D point reaches a target by a short LEFT or a longer RIGHT detour around a wall.

``env`` (the pure-torch batched :class:`WallDetourEnv`), ``maze`` (the gymnasium-robotics PointMaze
variant), ``demonstrations`` (scripted routes) and ``task`` (both behind
:class:`~torchrl_tmpo.tasks.StrategyTask`).
"""

from torchrl_tmpo.tasks.wall_detour.demonstrations import scripted_rollout, wall_detour_demonstrations
from torchrl_tmpo.tasks.wall_detour.env import ROUTE_LEFT, ROUTE_NONE, ROUTE_RIGHT, WallDetourEnv
from torchrl_tmpo.tasks.wall_detour.task import WALL_DETOUR_TASKS, WallDetourTask, wall_detour_task

__all__ = [
    "ROUTE_LEFT",
    "ROUTE_NONE",
    "ROUTE_RIGHT",
    "WALL_DETOUR_TASKS",
    "WallDetourEnv",
    "WallDetourTask",
    "scripted_rollout",
    "wall_detour_demonstrations",
    "wall_detour_task",
]
