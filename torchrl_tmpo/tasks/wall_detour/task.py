"""The WallDetour experiment's env variants behind one interface.

A :class:`WallDetourTask` bundles what a WallDetour experiment needs from one variant of the
env: how to build it (in distribution or with LEFT blocked), its scripted demonstrations, the
observation the policy reads, what the collector records and how it scores an episode, how
routes are labelled (for evaluation only) and how its geometry is drawn. Two variants:

* ``"torch"``: :class:`~torchrl_tmpo.tasks.WallDetourEnv` (pure torch, batched), which pays
  ``0.9 * success + 0.1 * path efficiency`` itself and labels routes;
* ``"pointmaze"``: the gymnasium-robotics PointMaze variant
  (:mod:`torchrl_tmpo.tasks.wall_detour.maze`), which reports success only: the episode reward is
  :class:`~torchrl_tmpo.rewards.SuccessEfficiencyReward` and routes are labelled from the
  recorded positions with :func:`~torchrl_tmpo.metrics.label_routes`.

Both follow :class:`~torchrl_tmpo.tasks.StrategyTask` (the strategies are the routes).

Examples:
    >>> task = wall_detour_task("torch")
    >>> env = task.make_env(4, max_steps=task.max_steps)
    >>> task.observation_key, task.record_keys, tuple(env.batch_size)
    ('observation', ('observation', 'success', 'route'), (4,))
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_tmpo.tasks.wall_detour.env import WallDetourEnv
from torchrl_tmpo.tasks.wall_detour.demonstrations import wall_detour_demonstrations
from torchrl_tmpo.tasks.wall_detour.maze import (
    MAZE_ROUTE_BOUNDARY,
    POLICY_OBSERVATION_KEY,
    wall_detour_maze_demonstrations,
    wall_detour_maze_env,
    wall_detour_maze_map,
)
from torchrl_tmpo.metrics.route_coverage import label_routes
from torchrl_tmpo.rewards.success_efficiency import SuccessEfficiencyReward
from torchrl_tmpo.tasks.protocol import StrategyNames, TaskBudget

__all__ = ["WALL_DETOUR_TASKS", "WallDetourTask", "wall_detour_task"]


@dataclass(frozen=True)
class WallDetourTask(TaskBudget):
    """One WallDetour variant (``"torch"`` or ``"pointmaze"``, with its default budget: see
    :class:`~torchrl_tmpo.tasks.TaskBudget`): env, demonstrations, recording, route labels, drawing.

    Attributes:
        observation_key: the entry the policy reads.
        record_keys: entries the collector records per step (positions come first).
        action_dim: a 2-D velocity.
        normalize_observations: False (positions and velocities are already of order one).
        names: routes, their mass; figures ``rollouts.png`` and ``route_mass.png``.
    """

    observation_key: NestedKey
    record_keys: tuple
    action_dim: int = 2
    normalize_observations: bool = False
    names: StrategyNames = StrategyNames("route", "mass", "rollouts.png", "route_mass.png")

    def make_env(self, num_envs: int, *, block_left: bool = False, max_steps: int | None = None,
                 group_size: int = 8) -> EnvBase:
        """The batched env of ``num_envs`` slots (LEFT blocked if asked).

        ``group_size`` is accepted for :class:`~torchrl_tmpo.tasks.StrategyTask`; both variants reset
        each slot on request, so a group is any ``group_size`` slots the collector resets alike.
        """
        max_steps = max_steps or self.max_steps
        if self.name == "pointmaze":
            return wall_detour_maze_env(num_envs, block_left=block_left, max_episode_steps=max_steps)
        return WallDetourEnv(num_envs, block_left=block_left, max_steps=max_steps)

    def demonstrations(self, episodes_per_route: int, *, horizon: int, seed: int,
                       max_steps: int | None = None) -> TensorDict:
        """Scripted LEFT and RIGHT demonstrations in the flow-matching BC layout."""
        max_steps = max_steps or self.max_steps
        if self.name == "pointmaze":
            return wall_detour_maze_demonstrations(episodes_per_route, horizon=horizon, seed=seed,
                                                   max_episode_steps=max_steps)
        return wall_detour_demonstrations(episodes_per_route, horizon=horizon, seed=seed, max_steps=max_steps)

    def episode_reward(self) -> str | Callable:
        """What ``GroupedCollector(episode_reward=...)`` should use for this variant."""
        if self.name == "pointmaze":
            return SuccessEfficiencyReward()
        return "sum"  # WallDetourEnv pays 0.9 * success + 0.1 * efficiency itself

    def strategies_and_success(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-trajectory route labels (evaluation only) and success flags of a collected batch."""
        success = batch["trajectories", "success"].reshape(-1)
        if self.name == "pointmaze":
            length = batch["steps", "valid"].shape[-1]
            positions = batch["steps", "observation"][..., :2].reshape(-1, length, 2).float()
            valid = batch["steps", "valid"].reshape(-1, length)
            return label_routes(positions, valid, **MAZE_ROUTE_BOUNDARY), success
        return batch["trajectories", "route"].reshape(-1), success

    routes_and_success = strategies_and_success  # the name before the StrategyTask protocol

    def drawn_paths(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The agent's ``(x, y)`` paths ``[N, L, 2]`` (world coordinates, as drawn) and their valid steps ``[N, L]``."""
        valid = batch["steps", "valid"]
        length = valid.shape[-1]
        return batch["steps", "observation"][..., :2].reshape(-1, length, 2).float(), valid.reshape(-1, length)

    def draw(self, axis, *, block_left: bool = False) -> None:
        """Draws the walls and the target on a matplotlib axis (world coordinates)."""
        from matplotlib.patches import Circle, Rectangle

        if self.name == "pointmaze":  # cells of size 1 centred on the maze's middle
            maze = wall_detour_maze_map(block_left)
            rows, columns = len(maze), len(maze[0])
            for i, row in enumerate(maze):
                for j, cell in enumerate(row):
                    x, y = j - (columns - 1) / 2, (rows - 1) / 2 - i
                    if cell == 1:
                        axis.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, color="0.3"))
                    elif cell == "g":
                        axis.add_patch(Circle((x, y), 0.45, color="tab:green", alpha=0.4))
            axis.set_xlim(-columns / 2, columns / 2), axis.set_ylim(-rows / 2, rows / 2)
        else:
            env = WallDetourEnv(1, block_left=block_left)
            for x0, x1, y0, y1 in env.walls.tolist():
                axis.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.3"))
            axis.add_patch(Circle(env.target.tolist(), env.success_radius, color="tab:green", alpha=0.4))
            axis.set_xlim(-1, 1), axis.set_ylim(-1, 1)
        axis.set_aspect("equal"), axis.set_xticks([]), axis.set_yticks([])


WALL_DETOUR_TASKS = {
    "torch": WallDetourTask("torch", max_steps=40, horizon=8, execute=4, observation_key="observation",
                            record_keys=("observation", "success", "route")),
    "pointmaze": WallDetourTask("pointmaze", max_steps=250, horizon=16, execute=8,
                                observation_key=POLICY_OBSERVATION_KEY, record_keys=("observation", "success")),
}


def wall_detour_task(name: str) -> WallDetourTask:
    """The WallDetour variant called ``name`` (``"torch"`` or ``"pointmaze"``).

    Raises:
        ValueError: for an unknown name (the message lists the known ones).
    """
    if name not in WALL_DETOUR_TASKS:
        raise ValueError(f"unknown WallDetour task {name!r}; known: {sorted(WALL_DETOUR_TASKS)}.")
    return WALL_DETOUR_TASKS[name]
