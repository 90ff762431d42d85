"""Held-out MetaWorld tasks: train on some task types, evaluate on types that no stage ever saw.

The paper's VLA generalization protocol (MetaWorld ML45: train on 45 task types, test on 5
unseen ones) at laptop scale, on MetaWorld's ML10 split: 10 training types (reach, push,
pick-place, door-open, drawer-close, button-press-topdown, peg-insert-side, window-open, sweep,
basketball) and 5 held-out ones (drawer-open, door-close, shelf-place, sweep-into, lever-pull).
A :class:`HeldOutTasks` bundles what the held-out-task experiment
(:mod:`torchrl_tmpo.experiments.held_out_tasks`) needs: the batched env of either split (each
group of slots one task type, the group's slots sharing a cloned reset), scripted demonstrations
of the training types only, what the policy reads and the collector records, and which task type
each trajectory belongs to.

Observations are MetaWorld's 39 values with the goal position visible (its multi-task
benchmarks' convention: ML benchmarks hide the goal, which a meta-RL agent infers from rewards;
a state policy without rewards in its input cannot, and MetaWorld's scripted experts read it):
the hand position ``[0:3]``, the gripper opening ``[3]``, two objects' positions and
quaternions ``[4:18]``, the previous frame ``[18:36]`` and the goal ``[36:39]``. No task
identity is given: a policy must tell the types apart from the scene. Actions: MetaWorld's
``[-1, 1]^4``. Each reset seed picks a variant (object and goal positions) of the slot's type.
Episodes end at the first success (``terminate_on_success``) or after ``max_steps``.

Examples:
    >>> import pytest
    >>> _ = pytest.importorskip("metaworld")
    >>> task = metaworld_held_out_tasks("ml10")
    >>> len(task.train_tasks), task.held_out_tasks[0], task.observation_dim, task.action_dim
    (10, 'drawer-open-v3', 39, 4)
    >>> task.task_of_group(12, held_out=False), task.task_of_group(12, held_out=True)
    ('pick-place-v3', 'shelf-place-v3')
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_tmpo.rewards.success_efficiency import SuccessEfficiencyReward
from torchrl_tmpo.tasks.protocol import TaskBudget

__all__ = ["HELD_OUT_TASK_SPLITS", "HeldOutTasks", "metaworld_held_out_tasks"]

# MetaWorld 3.1's ML10 (metaworld.ML10().train_classes / test_classes), spelled out: building ML10
# itself samples every variant of every type (about 30 s here).
ML10_TRAIN_TASKS = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3",
                    "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "sweep-v3", "basketball-v3")
ML10_HELD_OUT_TASKS = ("drawer-open-v3", "door-close-v3", "shelf-place-v3", "sweep-into-v3", "lever-pull-v3")


@dataclass(frozen=True)
class HeldOutTasks(TaskBudget):
    """Training and held-out MetaWorld task types; the budget (``max_steps``, ``horizon``, ``execute``)
    is :class:`~torchrl_tmpo.tasks.TaskBudget`'s.

    Attributes:
        train_tasks: the types demonstrations and RL use.
        held_out_tasks: the types only the held-out evaluation uses.
        action_dim, observation_dim: the policy's action and observation sizes.
        observation_key: the entry the policy reads.
        record_keys: entries the collector records per step.
        normalize_observations: standardize the observations (world-frame positions).
        action_noise: the std of the Gaussian noise added to the executed actions of the
            demonstrations (the recorded labels are the expert's clean actions), so that BC sees
            the states it drifts into.
    """

    train_tasks: tuple[str, ...] = ML10_TRAIN_TASKS
    held_out_tasks: tuple[str, ...] = ML10_HELD_OUT_TASKS
    action_dim: int = 4
    observation_dim: int = 39
    observation_key: NestedKey = "observation"
    record_keys: tuple = ("observation", "success")
    normalize_observations: bool = True
    action_noise: float = 0.1

    def tasks(self, held_out: bool = False) -> tuple[str, ...]:
        """The types of one split."""
        return self.held_out_tasks if held_out else self.train_tasks

    def task_of_group(self, group: int, *, held_out: bool = False) -> str:
        """The type of the ``group``-th group of slots of an env of the split (groups cycle through the types)."""
        tasks = self.tasks(held_out)
        return tasks[group % len(tasks)]

    def make_env(self, num_envs: int, *, max_steps: int | None = None, group_size: int = 8,
                 held_out: bool = False, block_left: bool = False) -> EnvBase:
        """``num_envs`` slots in groups of ``group_size``, group ``g`` of type :meth:`task_of_group` ``(g)``.

        Raises:
            ValueError: if ``group_size`` does not divide ``num_envs``, or the groups do not cover
                every type of the split the same number of times; or for ``block_left`` (a
                two-strategy shift that MetaWorld's tasks do not have).
        """
        if block_left:
            raise ValueError("the held-out MetaWorld tasks have no Block-Left shift (block_left=True).")
        from torchrl_tmpo.envs.gymnasium_group_env import SHARE_CLONE, GymnasiumGroupEnv
        from torchrl_tmpo.envs.metaworld_env import (MetaWorldEnvFactory, get_metaworld_state,
                                                     metaworld_observation, set_metaworld_state)

        tasks = self.tasks(held_out)
        if num_envs % group_size or (num_envs // group_size) % len(tasks):
            raise ValueError(f"{num_envs} slots in groups of {group_size} must give a multiple of the "
                             f"{len(tasks)} {'held-out' if held_out else 'training'} task types "
                             "(each group is one type; every type the same number of times).")
        factories = {name: MetaWorldEnvFactory(name, max_episode_steps=max_steps or self.max_steps,
                                               terminate_on_success=True) for name in tasks}
        builders = [factories[self.task_of_group(slot // group_size, held_out=held_out)] for slot in range(num_envs)]
        return GymnasiumGroupEnv(builders, num_envs, share=SHARE_CLONE, get_state=get_metaworld_state,
                                 set_state=set_metaworld_state, get_observation=metaworld_observation)

    def episode_reward(self):
        """``0.9 * success + 0.1 * efficiency`` (:class:`~torchrl_tmpo.rewards.SuccessEfficiencyReward`)."""
        return SuccessEfficiencyReward()

    def demonstrations(self, episodes_per_task: int, *, horizon: int, seed: int,
                       max_steps: int | None = None) -> TensorDict:
        """Scripted episodes of every training type, cut into action chunks (the flow-matching BC layout).

        ``episodes_per_task`` episodes per type (reset seeds ``seed * 100_003 + i``), executed with
        :attr:`action_noise`; only successful ones are kept. Entries: ``"x"`` ``[M, horizon, 4]``
        (the expert's next ``horizon`` actions, zeros past the episode's end), ``("cond",
        "observation")`` ``[M, 39]``, ``"task"`` (the type's index in :attr:`train_tasks`) and
        ``"episode"`` ``[M]``.

        Raises:
            RuntimeError: if no episode of some type succeeded (the message names it).
        """
        from metaworld.policies import ENV_POLICY_MAP

        from torchrl_tmpo.envs.metaworld_env import MetaWorldEnvFactory

        rng = np.random.default_rng(seed)
        chunks, observations, task_index, episodes, next_episode = [], [], [], [], 0
        for index, name in enumerate(self.train_tasks):
            env = MetaWorldEnvFactory(name, max_episode_steps=max_steps or self.max_steps, terminate_on_success=True)()
            expert, kept = ENV_POLICY_MAP[name](), 0
            for episode in range(episodes_per_task):
                observation, _ = env.reset(seed=seed * 100_003 + episode)
                episode_observations, labels, success = [], [], False
                for _ in range(max_steps or self.max_steps):
                    # The experts write into the observation they read (door-open shifts its handle entry): a copy.
                    label = np.clip(expert.get_action(observation.copy()), -1.0, 1.0)
                    episode_observations.append(observation), labels.append(label)
                    action = np.clip(label + self.action_noise * rng.standard_normal(label.shape), -1.0, 1.0)
                    observation, _, terminated, truncated, info = env.step(action.astype(np.float32))
                    success = success or bool(info.get("success", 0.0))
                    if terminated or truncated:
                        break
                if not success:
                    continue
                kept += 1
                padded = np.concatenate([np.stack(labels), np.zeros((horizon, self.action_dim))])
                for step, step_observation in enumerate(episode_observations):
                    chunks.append(padded[step: step + horizon]), observations.append(step_observation)
                    task_index.append(index), episodes.append(next_episode)
                next_episode += 1
            env.close()
            if not kept:
                raise RuntimeError(f"no scripted {name} episode succeeded in {max_steps or self.max_steps} steps "
                                   f"({episodes_per_task} tried); raise max_steps.")
        count = len(chunks)
        return TensorDict({
            "x": torch.as_tensor(np.stack(chunks), dtype=torch.float32),
            "cond": {"observation": torch.as_tensor(np.stack(observations), dtype=torch.float32)},
            "task": torch.as_tensor(task_index), "episode": torch.as_tensor(episodes)}, [count])

    def group_tasks(self, batch: TensorDictBase, *, held_out: bool = False) -> list[str]:
        """The type of each group of a collected batch ``[G, K]`` (from the collector's env layout)."""
        return [self.task_of_group(group, held_out=held_out) for group in range(batch.batch_size[0])]

    def success(self, batch: TensorDictBase) -> torch.Tensor:
        """Per-trajectory success ``[G, K]`` (bool) of a collected batch."""
        return batch["trajectories", "success"].reshape(batch.batch_size[0], -1).bool()


HELD_OUT_TASK_SPLITS = {
    "ml10": HeldOutTasks("ml10", max_steps=200, horizon=8, execute=4, demonstrations_per_strategy=20),
}


def metaworld_held_out_tasks(name: str = "ml10") -> HeldOutTasks:
    """The held-out-task split called ``name`` (``"ml10"``).

    Raises:
        ValueError: for an unknown name (the message lists the known ones).
    """
    if name not in HELD_OUT_TASK_SPLITS:
        raise ValueError(f"unknown held-out task split {name!r}; known: {sorted(HELD_OUT_TASK_SPLITS)}.")
    return HELD_OUT_TASK_SPLITS[name]
