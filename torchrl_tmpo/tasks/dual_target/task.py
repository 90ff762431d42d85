"""The dual-target placement experiment's simulators behind one interface.

A :class:`DualTargetTask` bundles what a dual-target experiment needs from one simulator: the
batched env with shared resets (in distribution or with LEFT blocked), scripted
demonstrations of both targets, the observation the policy reads, what the collector records
and how it scores an episode (``0.9 * success + 0.1 * efficiency``,
:class:`~torchrl_tmpo.rewards.SuccessEfficiencyReward`), which target each episode reached
(evaluation only), the end-effector paths seen from above, and how the table is drawn. Two
simulators:

* ``"fetch"``: gymnasium-robotics Fetch (:mod:`torchrl_tmpo.tasks.dual_target.fetch`), a
  :class:`~torchrl_tmpo.envs.GymnasiumGroupEnv`; ~1k steps/s, episodes of 15-20 steps;
* ``"robosuite"``: robosuite Panda (:mod:`torchrl_tmpo.tasks.dual_target.robosuite`), a
  ``SerialEnv`` of robosuite envs; ~100-150 steps/s, episodes of 50-60 steps.

Both follow :class:`~torchrl_tmpo.tasks.StrategyTask` (the strategies are the goals).

Examples:
    >>> task = dual_target_task("fetch")
    >>> env = task.make_env(4)
    >>> task.observation_key, task.record_keys, tuple(env.batch_size), task.action_dim
    ('observation', ('observation', 'success'), (4,), 4)
    >>> env.close()
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_tmpo.tasks.dual_target import fetch
from torchrl_tmpo.tasks.dual_target import robosuite
from torchrl_tmpo.rewards.success_efficiency import SuccessEfficiencyReward
from torchrl_tmpo.tasks.dual_target.fetch import TARGET_LEFT, TARGET_RIGHT, reached_target
from torchrl_tmpo.tasks.protocol import StrategyNames, TaskBudget

__all__ = ["DUAL_TARGET_TASKS", "DualTargetTask", "dual_target_task"]


@dataclass(frozen=True)
class DualTargetTask(TaskBudget):
    """One dual-target simulator: env, demonstrations, recording, target labels, paths, drawing.

    ``name`` is ``"fetch"`` or ``"robosuite"``; the budget (``max_steps``,
    ``horizon``, ``execute``) is :class:`~torchrl_tmpo.tasks.TaskBudget`'s.

    Attributes:
        action_dim, observation_dim: the policy's action and observation sizes.
        observation_key: the entry the policy reads.
        record_keys: entries the collector records per step.
        block_position, effector_position: ``(start, stop)`` of the block and the end-effector position in
            the observation.
        normalize_observations: True: world-frame positions that vary by centimetres (standardized, the
            SFT policy's ID success on Fetch goes from 0.30 to 0.80 on tuning seed 100).
        names: targets, their share; figures ``paths.png`` and ``target_choice.png``.
        scene_shift: what the shifted scene changes (scene OOD: ``make_env(shifted=True)``), in words;
            None where the simulator has none.
    """

    action_dim: int
    observation_dim: int
    # No default layout: each simulator orders its observation differently (Fetch: effector first).
    block_position: tuple[int, int]
    effector_position: tuple[int, int]
    observation_key: NestedKey = "observation"
    record_keys: tuple = ("observation", "success")
    normalize_observations: bool = True
    names: StrategyNames = StrategyNames("target", "share", "paths.png", "target_choice.png")
    scene_shift: str | None = None

    def make_env(self, num_envs: int, *, block_left: bool = False, max_steps: int | None = None,
                 group_size: int = 8, shifted: bool = False) -> EnvBase:
        """The batched env of ``num_envs`` slots (LEFT blocked if asked, the shifted scene if asked);
        ``group_size`` for robosuite."""
        max_steps = max_steps or self.max_steps
        self._check_shift(shifted)
        if self.name == "robosuite":
            return robosuite.dual_target_robosuite_env(num_envs, block_left=block_left, max_episode_steps=max_steps,
                                                       group_size=group_size)
        return fetch.dual_target_fetch_env(num_envs, block_left=block_left, max_episode_steps=max_steps,
                                           start_range=fetch.FETCH_SHIFTED_START_RANGE if shifted
                                           else fetch.FETCH_START_RANGE)

    def _check_shift(self, shifted: bool) -> None:
        if shifted and self.scene_shift is None:
            raise ValueError(f"the {self.name!r} dual-target task has no shifted scene (shifted=True); "
                             "only 'fetch' has one.")

    def demonstrations(self, episodes_per_target: int, *, horizon: int, seed: int,
                       max_steps: int | None = None) -> TensorDict:
        """Scripted LEFT and RIGHT pick-and-place demonstrations (equal numbers) in the BC layout."""
        max_steps = max_steps or self.max_steps
        if self.name == "robosuite":
            return robosuite.dual_target_robosuite_demonstrations(episodes_per_target, horizon=horizon, seed=seed,
                                                                  max_episode_steps=max_steps)
        return fetch.dual_target_fetch_demonstrations(episodes_per_target, horizon=horizon, seed=seed,
                                                      max_episode_steps=max_steps)

    def scripted_episode(self, env, target: int, *, seed: int) -> dict:
        """One noiseless scripted episode to ``target`` in a single env (:meth:`make_single_env`)."""
        if self.name == "robosuite":
            return robosuite.scripted_robosuite_episode(env, target, seed=seed)
        return fetch.scripted_fetch_episode(env, target, seed=seed)

    def make_single_env(self, *, block_left: bool = False, max_steps: int | None = None, shifted: bool = False):
        """One unbatched env, as the scripted controller drives it."""
        max_steps = max_steps or self.max_steps
        self._check_shift(shifted)
        if self.name == "robosuite":
            return robosuite.make_dual_target_robosuite(block_left, max_steps)
        return fetch.make_dual_target_fetch(block_left, max_steps, start_range=fetch.FETCH_SHIFTED_START_RANGE
                                            if shifted else fetch.FETCH_START_RANGE)

    def episode_reward(self):
        """What ``GroupedCollector(episode_reward=...)`` uses: ``0.9 * success + 0.1 * efficiency``."""
        return SuccessEfficiencyReward()

    def goal_positions(self) -> dict[int, np.ndarray]:
        """The LEFT and RIGHT goals' world ``(x, y)``."""
        return robosuite.robosuite_goal_positions() if self.name == "robosuite" else fetch.goal_positions()

    def strategies_and_success(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-trajectory reached target (evaluation only; 0 = none) and success of a collected batch."""
        valid = batch["steps", "valid"]
        length = valid.shape[-1]
        observation = batch["steps", "observation"].reshape(-1, length, self.observation_dim)
        success = batch["steps", "success"].reshape(-1, length)
        valid = valid.reshape(-1, length)
        goals = self.goal_positions()
        labels = reached_target(observation[..., slice(*self.block_position)], success, valid, goals=goals)
        return labels, batch["trajectories", "success"].reshape(-1).bool()

    def effector_paths(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """End-effector ``(x, y)`` paths ``[N, L, 2]`` seen from above and their valid steps ``[N, L]``."""
        valid = batch["steps", "valid"]
        length = valid.shape[-1]
        observation = batch["steps", "observation"].reshape(-1, length, self.observation_dim)
        return observation[..., slice(*self.effector_position)][..., :2].float(), valid.reshape(-1, length)

    targets_and_success = strategies_and_success  # the name before the StrategyTask protocol

    def drawn_paths(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """End-effector paths as :meth:`draw` shows them (``(y, x)``: seen from behind the robot) and valid steps."""
        paths, valid = self.effector_paths(batch)
        return paths.flip(-1), valid

    def draw(self, axis, *, block_left: bool = False, shifted: bool = False) -> None:
        """Draws the table from above: the two goals (green), the block's start (red), blocked the obstacle
        (grey), shifted the square the block's start is drawn from (dashed)."""
        from matplotlib.patches import Circle, Rectangle

        goals = self.goal_positions()
        for target, (x, y) in goals.items():
            axis.add_patch(Circle((y, x), 0.05, color="tab:green", alpha=0.35))
            axis.annotate("LEFT" if target == TARGET_LEFT else "RIGHT", (y, x), fontsize=6, ha="center")
        if block_left:
            x, y = goals[TARGET_LEFT]
            axis.add_patch(Rectangle((y - 0.05, x - 0.05), 0.1, 0.1, color="0.3"))
        start = fetch.FETCH_BLOCK_START if self.name == "fetch" else robosuite.ROBOSUITE_BLOCK_START
        axis.add_patch(Rectangle((start[1] - 0.025, start[0] - 0.025), 0.05, 0.05, color="tab:red", alpha=0.5))
        if shifted:
            self._check_shift(shifted)
            half = fetch.FETCH_SHIFTED_START_RANGE
            axis.add_patch(Rectangle((start[1] - half, start[0] - half), 2 * half, 2 * half, fill=False,
                                     linestyle="--", edgecolor="tab:red"))
        # Seen from behind the robot: its left (+y) is drawn on the left (x axis = -y).
        axis.set_xlim(start[1] + 0.3, start[1] - 0.35), axis.set_ylim(start[0] - 0.25, start[0] + 0.25)
        axis.set_aspect("equal"), axis.set_xticks([]), axis.set_yticks([])


DUAL_TARGET_TASKS = {
    "fetch": DualTargetTask("fetch", max_steps=24, horizon=8, execute=4, action_dim=4, observation_dim=25,
                            block_position=(3, 6), effector_position=(0, 3),
                            scene_shift="the block starts within 5 cm of its nominal start (2 cm in training)"),
    # H' and a chosen on tuning seed 100 by examples/sft_execution_sweep.py (H' 1 2 4 x a 0.1 0.3 0.5): the
    # largest noise whose SFT policy succeeds in >= 70 % of ID episodes (0.3), then its best H' (2: 0.75).
    "robosuite": DualTargetTask("robosuite", max_steps=70, horizon=8, execute=2, action_dim=7, observation_dim=11,
                                block_position=(0, 3), effector_position=(3, 6), noise_level=0.3,
                                demonstrations_per_strategy=60),
}


def dual_target_task(name: str) -> DualTargetTask:
    """The dual-target simulator called ``name`` (``"fetch"`` or ``"robosuite"``).

    Raises:
        ValueError: for an unknown name (the message lists the known ones).

    Examples:
        >>> dual_target_task("robosuite").action_dim
        7
    """
    if name not in DUAL_TARGET_TASKS:
        raise ValueError(f"unknown dual-target task {name!r}; known: {sorted(DUAL_TARGET_TASKS)}.")
    return DUAL_TARGET_TASKS[name]
