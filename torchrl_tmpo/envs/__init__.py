"""Environments and reward landscapes."""

from torchrl_tmpo.envs.digit_classifier import (
    DigitClassifier,
    DigitClassifierTraining,
    load_or_train_digit_classifier,
    train_digit_classifier,
)
from torchrl_tmpo.envs.digit_rewards import DigitCorrectnessReward, StrokeReward
from torchrl_tmpo.envs.digits import DIGIT_IMAGE_SHAPE, DIGIT_NUM_CLASSES, DigitsData, load_digits_images
from torchrl_tmpo.envs.dual_target_fetch import (
    TARGET_LEFT,
    TARGET_NONE,
    TARGET_RIGHT,
    dual_target_fetch_demonstrations,
    dual_target_fetch_env,
    make_dual_target_fetch,
    reached_target,
    scripted_fetch_episode,
)
from torchrl_tmpo.envs.dual_target_robosuite import (
    dual_target_robosuite_demonstrations,
    dual_target_robosuite_env,
    make_dual_target_robosuite,
    scripted_robosuite_episode,
)
from torchrl_tmpo.envs.dual_target_task import DUAL_TARGET_TASKS, DualTargetTask, dual_target_task
from torchrl_tmpo.envs.five_peaks import FivePeakReward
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
from torchrl_tmpo.envs.reward_mix import ScheduledRewardMix
from torchrl_tmpo.envs.robosuite_env import HAS_ROBOSUITE, SUCCESS_KEY, robosuite_env, robosuite_group_env
from torchrl_tmpo.envs.shared_reset import HAS_GYMNASIUM_ROBOTICS, grouped_env, pointmaze_env
from torchrl_tmpo.envs.wall_detour import ROUTE_LEFT, ROUTE_NONE, ROUTE_RIGHT, WallDetourEnv
from torchrl_tmpo.envs.wall_detour_demos import scripted_rollout, wall_detour_demonstrations
from torchrl_tmpo.envs.wall_detour_task import WALL_DETOUR_TASKS, WallDetourTask, wall_detour_task

__all__ = [
    "DIGIT_IMAGE_SHAPE",
    "DIGIT_NUM_CLASSES",
    "DigitClassifier",
    "DigitClassifierTraining",
    "DigitCorrectnessReward",
    "DigitsData",
    "DUAL_TARGET_TASKS",
    "DualTargetTask",
    "FivePeakReward",
    "GymnasiumGroupEnv",
    "HAS_GYMNASIUM_ROBOTICS",
    "HAS_METAWORLD",
    "HAS_ROBOSUITE",
    "MetaWorldEnvFactory",
    "MetaWorldExpertPolicy",
    "MetaWorldState",
    "MetaWorldTaskEnv",
    "ROUTE_LEFT",
    "ROUTE_NONE",
    "ROUTE_RIGHT",
    "SUCCESS_KEY",
    "TARGET_LEFT",
    "TARGET_NONE",
    "TARGET_RIGHT",
    "ScheduledRewardMix",
    "StrokeReward",
    "WALL_DETOUR_TASKS",
    "WallDetourEnv",
    "WallDetourTask",
    "dual_target_fetch_demonstrations",
    "dual_target_fetch_env",
    "dual_target_robosuite_demonstrations",
    "dual_target_robosuite_env",
    "dual_target_task",
    "get_metaworld_state",
    "grouped_env",
    "load_digits_images",
    "load_or_train_digit_classifier",
    "make_dual_target_fetch",
    "make_dual_target_robosuite",
    "metaworld_expert_policy",
    "metaworld_group_env",
    "metaworld_observation",
    "pointmaze_env",
    "reached_target",
    "robosuite_env",
    "robosuite_group_env",
    "scripted_fetch_episode",
    "scripted_robosuite_episode",
    "scripted_rollout",
    "set_metaworld_state",
    "train_digit_classifier",
    "wall_detour_demonstrations",
    "wall_detour_task",
]
