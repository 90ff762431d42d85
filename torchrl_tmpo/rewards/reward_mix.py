"""A weighted sum of reward modules whose weights move linearly over training (the paper's multi-reward run)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["ScheduledRewardMix"]


class ScheduledRewardMix(TensorDictModuleBase):
    """``sum_j w_j(progress) R_j``: reward modules combined with weights interpolated over training.

    The weights move linearly from ``start_weights`` to ``end_weights`` as
    ``progress = iteration / (total_iterations - 1)`` goes from 0 to 1 (clamped; the last
    iteration uses ``end_weights``) and are normalized to sum to 1, so a mix of rewards in
    ``[0, 1]`` stays in ``[0, 1]``. The default 3:1 -> 1:3 is the paper's multi-reward schedule
    (task reward : preference reward). The training loop sets the iteration
    (:meth:`set_iteration`, e.g. from the collector's ``iteration``) before scoring a batch.

    Every component writes its own ``out_key`` (kept in the output, so both rewards can be
    logged), then the mix is written under ``out_key``.

    Args:
        rewards: the component TensorDictModules, each writing a distinct ``out_keys[0]``.
        start_weights: the weights at iteration 0 (``>= 0``, not all 0), one per reward.
        end_weights: the weights at the last iteration.
        total_iterations: length of the schedule (``>= 1``; with 1 the end weights apply).
        out_key: where the mixed reward is written.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_tmpo.envs import StrokeReward
        >>> mix = ScheduledRewardMix([StrokeReward("thickness", out_key="thick"), StrokeReward("contrast", out_key="crisp")],
        ...                          start_weights=(3.0, 1.0), end_weights=(1.0, 3.0), total_iterations=5)
        >>> mix.weights().tolist()
        [0.75, 0.25]
        >>> mix.set_iteration(2)
        >>> mix.weights().tolist()
        [0.5, 0.5]
        >>> td = mix(TensorDict(sample=torch.zeros(4, 1, 8, 8), batch_size=[4]))
        >>> torch.allclose(td["reward"], 0.5 * td["thick"] + 0.5 * td["crisp"])
        True
    """

    def __init__(self, rewards: Sequence[TensorDictModuleBase], *, start_weights: Sequence[float] = (3.0, 1.0),
                 end_weights: Sequence[float] = (1.0, 3.0), total_iterations: int, out_key: NestedKey = "reward") -> None:
        super().__init__()
        rewards = list(rewards)
        if not rewards or not all(isinstance(reward, TensorDictModuleBase) for reward in rewards):
            raise TypeError("ScheduledRewardMix needs a non-empty sequence of TensorDictModules (one per reward).")
        component_keys = [reward.out_keys[0] for reward in rewards]
        if len(set(map(str, component_keys))) != len(component_keys) or str(out_key) in map(str, component_keys):
            raise ValueError(
                f"the rewards' out_keys {component_keys} and the mix's out_key {out_key!r} must all differ: each "
                "component keeps its own entry."
            )
        self.start_weights = self._checked_weights(start_weights, "start_weights", len(rewards))
        self.end_weights = self._checked_weights(end_weights, "end_weights", len(rewards))
        if isinstance(total_iterations, bool) or not isinstance(total_iterations, int) or total_iterations < 1:
            raise ValueError(f"total_iterations must be a positive int; got {total_iterations!r}.")
        self.rewards = nn.ModuleList(rewards)
        self.total_iterations, self.iteration = total_iterations, 0
        self.component_keys, self.out_key = component_keys, out_key
        in_keys = []
        for reward in rewards:
            in_keys += [key for key in reward.in_keys if key not in in_keys]
        self.in_keys = in_keys
        self.out_keys = [out_key, *component_keys]

    @staticmethod
    def _checked_weights(weights: Sequence[float], name: str, count: int) -> torch.Tensor:
        values = torch.as_tensor(weights, dtype=torch.float64)
        if values.shape != (count,):
            raise ValueError(f"{name} must hold one weight per reward ({count}); got {list(weights)}.")
        if not torch.isfinite(values).all() or (values < 0).any() or values.sum() <= 0:
            raise ValueError(f"{name} must be finite, >= 0 and not all 0; got {list(weights)}.")
        return values

    @property
    def progress(self) -> float:
        """Where the schedule is, in ``[0, 1]``."""
        if self.total_iterations == 1:
            return 1.0
        return min(max(self.iteration / (self.total_iterations - 1), 0.0), 1.0)

    def set_iteration(self, iteration: int) -> None:
        """Moves the schedule to ``iteration`` (0-based; past the end the end weights hold)."""
        if isinstance(iteration, bool) or not isinstance(iteration, int) or iteration < 0:
            raise ValueError(f"iteration must be a non-negative int; got {iteration!r}.")
        self.iteration = iteration

    def weights(self) -> torch.Tensor:
        """The normalized weights ``[num_rewards]`` (float64) at the current iteration."""
        weights = (1.0 - self.progress) * self.start_weights + self.progress * self.end_weights
        return weights / weights.sum()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        total = None
        for weight, reward, key in zip(self.weights().tolist(), self.rewards, self.component_keys):
            value = reward(tensordict).get(key)
            total = weight * value if total is None else total + weight * value
        tensordict.set(self.out_key, total)
        return tensordict
