"""Episode rewards computed from a trajectory's executed steps (for the GroupedCollector)."""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase

__all__ = ["SuccessEfficiencyReward"]


class SuccessEfficiencyReward:
    """``success_weight * success + efficiency_weight * success * (1 - t_success / L)``.

    ``success`` is 1 when the recorded success flag is set at some executed step, and
    ``t_success`` is the number of steps taken until the first one (a time-based path
    efficiency: reaching the goal in fewer of the budget's L steps scores higher; a failed
    trajectory scores 0). Pass it as ``GroupedCollector(episode_reward=..., record_keys=[key])``.

    Args:
        success_key: the recorded per-step success entry (bool, ``[N, L]`` or ``[N, L, 1]``).
        success_weight, efficiency_weight: the mix (the paper's 0.9 and 0.1).

    Examples:
        >>> from tensordict import TensorDict
        >>> reward = SuccessEfficiencyReward()
        >>> success = torch.tensor([[False, True, False, False], [False] * 4])
        >>> mask = torch.ones(2, 4, dtype=torch.bool)
        >>> reward(torch.zeros(2, 4), mask, TensorDict({"success": success}, [2, 4])).double().round(decimals=3).tolist()
        [0.95, 0.0]
    """

    def __init__(
        self, success_key: NestedKey = "success", success_weight: float = 0.9, efficiency_weight: float = 0.1
    ) -> None:
        self.success_key, self.success_weight, self.efficiency_weight = success_key, success_weight, efficiency_weight

    def __call__(self, rewards: torch.Tensor, mask: torch.Tensor, steps: TensorDictBase) -> torch.Tensor:
        if self.success_key not in steps.keys(True):
            raise KeyError(
                f"SuccessEfficiencyReward reads {self.success_key!r} from the recorded steps; add it to the "
                f"collector's record_keys (recorded: {sorted(map(str, steps.keys(True, True)))})."
            )
        success = steps.get(self.success_key).reshape(mask.shape).bool() & mask
        succeeded = success.any(-1)
        first = torch.where(succeeded, success.long().argmax(-1) + 1, mask.shape[-1])
        efficiency = 1.0 - first.float() / mask.shape[-1]
        return succeeded.float() * (self.success_weight + self.efficiency_weight * efficiency)
