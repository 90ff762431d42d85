"""The benchmark's goals as pure functions of per-method summaries (mean and spread over seeds).

A summary is ``{"reward": {"mean": m, "std": s}, "diversity": {"mean": m, "std": s}}``, the form
:func:`~torchrl_tmpo.experiments.seed_statistics` writes. The goals compare a one-default method
with the tuned baseline (reward-max + KL, its coefficient chosen on the tuning seeds):

* on or above the baseline's frontier: reward within the baseline's seed spread (or above it) at a
  diversity at least the baseline's;
* beats it by more than the spread: on or above, and its reward or its diversity above the
  baseline's mean plus the baseline's spread;
* a ratio goal (HalfCheetah: return within 10 % of PPO's; T2I: task reward within 5 % of
  Flow-GRPO's).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["frontier_goal", "ratio_goal"]


def _mean_std(summary: Mapping[str, Any], key: str) -> tuple[float | None, float]:
    entry = summary.get(key) or {}
    return entry.get("mean"), entry.get("std") or 0.0


def frontier_goal(candidate: Mapping[str, Any], baseline: Mapping[str, Any]) -> dict[str, Any]:
    """Whether ``candidate`` lands on or above ``baseline``'s frontier, and beats it by more than its spread.

    A task without a diversity measure (None) compares rewards only.

    Args:
        candidate: the one-default method's summary.
        baseline: the tuned baseline's summary (reported seeds).

    Returns:
        ``{"on_or_above_frontier", "beats_by_more_than_spread", "reward_gap", "diversity_gap"}``: the
        gaps are candidate minus baseline means (None where a mean is missing).

    Examples:
        >>> base = {"reward": {"mean": 0.89, "std": 0.02}, "diversity": {"mean": 0.97, "std": 0.01}}
        >>> goal = frontier_goal({"reward": {"mean": 0.88, "std": 0.0}, "diversity": {"mean": 0.99, "std": 0.0}}, base)
        >>> goal["on_or_above_frontier"], goal["beats_by_more_than_spread"], round(goal["reward_gap"], 2)
        (True, True, -0.01)
        >>> frontier_goal({"reward": {"mean": 0.80, "std": 0.0}, "diversity": {"mean": 1.0, "std": 0.0}},
        ...               base)["on_or_above_frontier"]
        False
    """
    reward, _ = _mean_std(candidate, "reward")
    base_reward, base_reward_std = _mean_std(baseline, "reward")
    diversity, _ = _mean_std(candidate, "diversity")
    base_diversity, base_diversity_std = _mean_std(baseline, "diversity")
    if reward is None or base_reward is None:
        return {"on_or_above_frontier": None, "beats_by_more_than_spread": None, "reward_gap": None,
                "diversity_gap": None}
    has_diversity = diversity is not None and base_diversity is not None
    reward_ok = reward >= base_reward - base_reward_std
    diversity_ok = diversity >= base_diversity if has_diversity else True
    on_or_above = reward_ok and diversity_ok
    better_reward = reward > base_reward + base_reward_std
    better_diversity = has_diversity and diversity > base_diversity + base_diversity_std
    return {"on_or_above_frontier": on_or_above,
            "beats_by_more_than_spread": on_or_above and (better_reward or better_diversity),
            "reward_gap": reward - base_reward,
            "diversity_gap": diversity - base_diversity if has_diversity else None}


def ratio_goal(value: float | None, reference: float | None, ratio: float) -> dict[str, Any]:
    """Whether ``value`` is within ``1 - ratio`` of ``reference`` from below (a return within 10 % of PPO's: 0.9).

    The bound is ``reference - (1 - ratio) * |reference|``, which is ``ratio * reference`` for a positive
    reference and stays a "within 10 %" bound for a negative one; ``ratio`` in the result is
    ``value / reference`` (None where the reference is not positive).

    Examples:
        >>> ratio_goal(285.6, 421.6, 0.9)["met"], round(ratio_goal(285.6, 421.6, 0.9)["ratio"], 3)
        (False, 0.677)
    """
    if value is None or reference is None:
        return {"met": None, "ratio": None, "required_ratio": ratio}
    return {"met": value >= reference - (1.0 - ratio) * abs(reference),
            "ratio": value / reference if reference > 0 else None, "required_ratio": ratio}
