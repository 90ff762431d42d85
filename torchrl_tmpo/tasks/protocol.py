"""The protocol every two-strategy reproduction task follows, and how its results are named.

A *strategy task* is an env with two rewarded strategies, LEFT (the higher-reward one) and RIGHT,
and a shift that blocks LEFT: WallDetour's two routes around a wall, dual-target placement's two
goals. Each task bundles what the strategy-coverage experiment
(:mod:`torchrl_tmpo.experiments.strategy_coverage`) needs from it: the batched env with shared
resets, scripted demonstrations of both strategies, what the policy reads and the collector records,
the episode reward, which strategy each episode used (for evaluation only) and how to draw it.

Strategy labels are ``STRATEGY_NONE`` (0: failed, or neither), ``STRATEGY_LEFT`` (1) and
``STRATEGY_RIGHT`` (2), as :func:`~torchrl_tmpo.metrics.route_coverage` counts them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.envs import EnvBase

__all__ = ["DEFAULT_NOISE_LEVEL", "STRATEGY_LEFT", "STRATEGY_NONE", "STRATEGY_RIGHT", "StrategyNames", "StrategyTask",
           "TaskBudget"]

STRATEGY_NONE, STRATEGY_LEFT, STRATEGY_RIGHT = 0, 1, 2
# The Flow-SDE noise level a of a task that sets none (RL needs a > 0): the level every task ran at
# before robosuite's was chosen on its tuning seed.
DEFAULT_NOISE_LEVEL = 0.5


@dataclass(frozen=True)
class StrategyNames:
    """How metrics and plots name a task's strategies (``metrics.json`` keys stay those of each task).

    Attributes:
        strategy: what a strategy is (``"route"``, ``"target"``): ``<strategy>_entropy``, ``<strategy>_<share>``.
        share: what the fraction of successful episodes per strategy is called (``"mass"``, ``"share"``):
            ``left_<share>``, ``right_<share>``.
        paths_figure: file name of the rollouts figure.
        share_figure: file name of the strategy-share bar chart.

    Examples:
        >>> names = StrategyNames("route", "mass", "rollouts.png", "route_mass.png")
        >>> names.left, names.entropy, names.coverage
        ('left_mass', 'route_entropy', 'route_mass')
    """

    strategy: str
    share: str
    paths_figure: str
    share_figure: str

    left = property(lambda self: f"left_{self.share}", doc="The LEFT share's metric key.")
    right = property(lambda self: f"right_{self.share}", doc="The RIGHT share's metric key.")
    entropy = property(lambda self: f"{self.strategy}_entropy", doc="The strategy entropy's metric key.")
    coverage = property(lambda self: f"{self.strategy}_{self.share}", doc="The per-strategy shares' key.")


@dataclass(frozen=True)
class TaskBudget:
    """What every task variant sets first: its name and its default budget.

    Attributes:
        name: the variant (``"torch"``, ``"pointmaze"``, ``"fetch"``, ``"robosuite"``).
        max_steps: the default step budget L of an episode.
        horizon: the default chunk length H (actions per policy query).
        execute: the default executed prefix H' of a chunk.
        noise_level: the default Flow-SDE noise level a of the policy's transitions (keyword only;
            :data:`DEFAULT_NOISE_LEVEL` unless the task's SFT policy needs less noise to succeed).
        demonstrations_per_strategy: the default number of scripted episodes per strategy (route, target or
            training task type) the examples' SFT policy is fit on (keyword only; ``--demos`` overrides it).

    Examples:
        >>> TaskBudget("demo", max_steps=40, horizon=8, execute=4).noise_level == DEFAULT_NOISE_LEVEL
        True
    """

    name: str
    max_steps: int
    horizon: int
    execute: int
    noise_level: float = field(default=DEFAULT_NOISE_LEVEL, kw_only=True)
    demonstrations_per_strategy: int = field(default=100, kw_only=True)


@runtime_checkable
class StrategyTask(Protocol):
    """A two-strategy task with a Block-Left shift (see the module docstring).

    Attributes:
        name: the variant (``"torch"``, ``"pointmaze"``, ``"fetch"``, ``"robosuite"``).
        max_steps, horizon, execute: default step budget L, chunk length H and executed prefix H'.
        noise_level: the default Flow-SDE noise level a.
        demonstrations_per_strategy: the default number of scripted episodes per strategy.
        action_dim: the size of one action.
        observation_key: the entry the policy reads.
        record_keys: entries the collector records per step.
        normalize_observations: whether the SFT policy standardizes its observations (world-frame
            positions that vary by centimetres need it).
        names: how metrics and plots name the strategies.
    """

    name: str
    max_steps: int
    horizon: int
    execute: int
    noise_level: float
    demonstrations_per_strategy: int
    action_dim: int
    observation_key: NestedKey
    record_keys: tuple
    normalize_observations: bool
    names: StrategyNames

    def make_env(self, num_envs: int, *, block_left: bool = False, max_steps: int | None = None,
                 group_size: int = 8) -> EnvBase:
        """The batched env of ``num_envs`` slots (LEFT blocked if asked; groups of ``group_size`` share resets)."""

    def demonstrations(self, episodes_per_strategy: int, *, horizon: int, seed: int,
                       max_steps: int | None = None) -> TensorDict:
        """Scripted LEFT and RIGHT demonstrations (equal numbers) in the flow-matching BC layout."""

    def episode_reward(self) -> str | Callable:
        """What ``GroupedCollector(episode_reward=...)`` uses for this task."""

    def strategies_and_success(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-trajectory strategy labels (evaluation only) and success flags of a collected batch."""

    def drawn_paths(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Paths ``[N, L, 2]`` in the coordinates of :meth:`draw` and their valid steps ``[N, L]``."""

    def draw(self, axis, *, block_left: bool = False) -> None:
        """Draws the scene (walls or goals) on a matplotlib axis."""
