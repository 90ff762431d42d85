"""Simulator adapters with shared resets: groups of env slots that start from one reset
(``grouped_env``, gymnasium PointMaze), natively batched gymnasium envs (``GymnasiumGroupEnv``),
MetaWorld with bitwise state clones, and robosuite.

Optional simulators (gymnasium-robotics, MetaWorld, MuJoCo, robosuite) are imported on first use,
never by ``import torchrl_tmpo.envs``; ``HAS_*`` say whether they are installed. The reproduction
tasks built on these adapters live in :mod:`torchrl_tmpo.tasks`, rewards in :mod:`torchrl_tmpo.rewards`.
"""

from torchrl_tmpo._deprecation import moved_names
from torchrl_tmpo.envs.gymnasium_group_env import GymnasiumGroupEnv
from torchrl_tmpo.envs.metaworld_env import (
    HAS_METAWORLD,
    MetaWorldEnvFactory,
    MetaWorldExpertPolicy,
    MetaWorldState,
    MetaWorldTaskEnv,
    get_metaworld_state,
    metaworld_expert_policy,
    metaworld_group_env,
    metaworld_observation,
    set_metaworld_state,
)
from torchrl_tmpo.envs.robosuite_env import HAS_ROBOSUITE, SUCCESS_KEY, robosuite_env, robosuite_group_env
from torchrl_tmpo.envs.shared_reset import (
    HAS_GYMNASIUM_ROBOTICS,
    grouped_env,
    pointmaze_env,
    register_gymnasium_robotics,
)

__all__ = [
    "GymnasiumGroupEnv",
    "HAS_GYMNASIUM_ROBOTICS",
    "HAS_METAWORLD",
    "HAS_ROBOSUITE",
    "MetaWorldEnvFactory",
    "MetaWorldExpertPolicy",
    "MetaWorldState",
    "MetaWorldTaskEnv",
    "SUCCESS_KEY",
    "get_metaworld_state",
    "grouped_env",
    "metaworld_expert_policy",
    "metaworld_group_env",
    "metaworld_observation",
    "pointmaze_env",
    "register_gymnasium_robotics",
    "robosuite_env",
    "robosuite_group_env",
    "set_metaworld_state",
]

# Moved in 0.8 (CHANGELOG "Changed"): rewards to torchrl_tmpo.rewards, the reproduction tasks to
# torchrl_tmpo.tasks. Still importable from here for one release, with a DeprecationWarning.
_MOVED = {
    "torchrl_tmpo.rewards": (
        "DIGIT_IMAGE_SHAPE", "DIGIT_NUM_CLASSES", "DigitClassifier", "DigitClassifierTraining",
        "DigitCorrectnessReward", "DigitsData", "FivePeakReward", "ScheduledRewardMix", "StrokeReward",
        "load_digits_images", "load_or_train_digit_classifier", "train_digit_classifier"),
    "torchrl_tmpo.tasks": (
        "DUAL_TARGET_TASKS", "DualTargetTask", "ROUTE_LEFT", "ROUTE_NONE", "ROUTE_RIGHT", "TARGET_LEFT",
        "TARGET_NONE", "TARGET_RIGHT", "WALL_DETOUR_TASKS", "WallDetourEnv", "WallDetourTask",
        "dual_target_fetch_demonstrations", "dual_target_fetch_env", "dual_target_robosuite_demonstrations",
        "dual_target_robosuite_env", "dual_target_task", "make_dual_target_fetch", "make_dual_target_robosuite",
        "reached_target", "scripted_fetch_episode", "scripted_robosuite_episode", "scripted_rollout",
        "wall_detour_demonstrations", "wall_detour_task"),
}
__getattr__ = moved_names(__name__, {name: home for home, names in _MOVED.items() for name in names})
