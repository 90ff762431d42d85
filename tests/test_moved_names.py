"""0.8's layout: every moved public name still imports from its old package for one release, with a
DeprecationWarning naming its new home, and is the very object of the new home; the tasks follow the
StrategyTask protocol the strategy-coverage experiment runs on."""

import importlib
import warnings

import pytest
import torch

from torchrl_tmpo.tasks import DUAL_TARGET_TASKS, WALL_DETOUR_TASKS, StrategyNames, StrategyTask, wall_detour_task

MOVED = {
    "torchrl_tmpo.envs": {
        "torchrl_tmpo.rewards": ["DIGIT_IMAGE_SHAPE", "DIGIT_NUM_CLASSES", "DigitClassifier", "DigitClassifierTraining",
                                 "DigitCorrectnessReward", "DigitsData", "FivePeakReward", "ScheduledRewardMix",
                                 "StrokeReward", "load_digits_images", "load_or_train_digit_classifier",
                                 "train_digit_classifier"],
        "torchrl_tmpo.tasks": ["DUAL_TARGET_TASKS", "DualTargetTask", "ROUTE_LEFT", "ROUTE_NONE", "ROUTE_RIGHT",
                               "TARGET_LEFT", "TARGET_NONE", "TARGET_RIGHT", "WALL_DETOUR_TASKS", "WallDetourEnv",
                               "WallDetourTask", "dual_target_fetch_demonstrations", "dual_target_fetch_env",
                               "dual_target_robosuite_demonstrations", "dual_target_robosuite_env", "dual_target_task",
                               "make_dual_target_fetch", "make_dual_target_robosuite", "reached_target",
                               "scripted_fetch_episode", "scripted_robosuite_episode", "scripted_rollout",
                               "wall_detour_demonstrations", "wall_detour_task"],
    },
    "torchrl_tmpo.collectors": {"torchrl_tmpo.rewards": ["SuccessEfficiencyReward"]},
    "torchrl_tmpo.trainers": {
        "torchrl_tmpo.experiments": ["CHECKPOINT_ARGUMENTS", "ExperimentCheckpoint", "method_loss", "run_method_grid",
                                     "script_config", "seed_statistics", "train_with_checkpoints", "write_json"],
    },
}
CASES = [(old, new, name) for old, homes in MOVED.items() for new, names in homes.items() for name in names]


def test_the_case_list_counts_every_moved_name():
    assert len(CASES) == 12 + 24 + 1 + 8


@pytest.mark.parametrize(("old", "new", "name"), CASES)
def test_a_moved_name_warns_and_is_the_object_of_its_new_home(old, new, name):
    with pytest.warns(DeprecationWarning, match=rf"{old}\.{name} moved to {new}\.{name}"):
        aliased = getattr(importlib.import_module(old), name)
    assert aliased is getattr(importlib.import_module(new), name)
    assert name in importlib.import_module(new).__all__ and name not in importlib.import_module(old).__all__


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_unknown_name_is_still_an_attribute_error(old):
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        getattr(importlib.import_module(old), "not_a_name")


def test_names_that_stayed_import_without_a_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        from torchrl_tmpo.collectors import GroupedCollector  # noqa: F401
        from torchrl_tmpo.envs import GymnasiumGroupEnv, grouped_env  # noqa: F401
        from torchrl_tmpo.trainers import atomic_file, load_checkpoint, save_checkpoint, train_step  # noqa: F401


@pytest.mark.parametrize("task", [*WALL_DETOUR_TASKS.values(), *DUAL_TARGET_TASKS.values()], ids=lambda t: t.name)
def test_every_task_variant_follows_the_strategy_task_protocol(task):
    assert isinstance(task, StrategyTask)
    assert isinstance(task.names, StrategyNames) and task.names.paths_figure != task.names.share_figure
    assert task.strategies_and_success.__func__ is (getattr(type(task), "routes_and_success", None)
                                                    or type(task).targets_and_success)


def test_the_wall_detour_paths_are_the_recorded_positions():
    from torchrl_tmpo.collectors import GroupedCollector
    from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE

    task = wall_detour_task("torch")
    torch.manual_seed(0)
    sampler = FlowSampler(ChunkVelocity(task.horizon, 2, observation_dim=2, hidden=16), FlowSDE(0.5),
                          event_shape=(task.horizon, 2), num_steps=2)
    policy = ActionChunkPolicy(sampler, execute_horizon=task.execute, generator=torch.Generator().manual_seed(0))
    env = task.make_env(4, max_steps=8)
    batch = next(iter(GroupedCollector(env, policy, groups_per_batch=2, group_size=2, max_steps=8, total_groups=2,
                                       record_keys=list(task.record_keys), episode_reward=task.episode_reward())))
    paths, valid = task.drawn_paths(batch)
    assert paths.shape == (4, 8, 2) and valid.shape == (4, 8)
    assert torch.equal(paths, batch["steps", "observation"][..., :2].reshape(4, 8, 2).float())
    labels, success = task.strategies_and_success(batch)
    assert labels.shape == success.shape == (4,)
