"""Dual-target placement: a robot arm puts a block on either of two table goals (LEFT is closer).

``fetch`` (gymnasium-robotics Fetch with scripted controllers), ``robosuite`` (robosuite Panda) and
``task`` (both behind :class:`~torchrl_tmpo.tasks.StrategyTask`). The simulators are imported on
first use.
"""

from torchrl_tmpo.tasks.dual_target.fetch import (
    TARGET_LEFT,
    TARGET_NONE,
    TARGET_RIGHT,
    dual_target_fetch_demonstrations,
    dual_target_fetch_env,
    make_dual_target_fetch,
    reached_target,
    scripted_fetch_episode,
)
from torchrl_tmpo.tasks.dual_target.robosuite import (
    dual_target_robosuite_demonstrations,
    dual_target_robosuite_env,
    make_dual_target_robosuite,
    scripted_robosuite_episode,
)
from torchrl_tmpo.tasks.dual_target.task import DUAL_TARGET_TASKS, DualTargetTask, dual_target_task

__all__ = [
    "DUAL_TARGET_TASKS",
    "DualTargetTask",
    "TARGET_LEFT",
    "TARGET_NONE",
    "TARGET_RIGHT",
    "dual_target_fetch_demonstrations",
    "dual_target_fetch_env",
    "dual_target_robosuite_demonstrations",
    "dual_target_robosuite_env",
    "dual_target_task",
    "make_dual_target_fetch",
    "make_dual_target_robosuite",
    "reached_target",
    "scripted_fetch_episode",
    "scripted_robosuite_episode",
]
