"""The rule that picks a baseline's hyperparameter on the tuning seeds, fixed before any reported seed runs.

A sweep's settings are compared by their mean reward and mean diversity on the tuning seeds. The
rule: among the settings whose reward reaches a floor set by reward maximization (its best reward
minus an absolute tolerance, or times a ratio), the most diverse; if none reaches it, the most
rewarded. A careful user tuning a KL coefficient by hand would do the same: keep what reward-max
reaches, then buy as much diversity as that allows.
"""

from __future__ import annotations

from collections.abc import Mapping

__all__ = ["SELECTION_RULE", "reward_floor", "select_setting"]

SELECTION_RULE = (
    "on the tuning seeds: the setting with the highest mean diversity among those whose mean reward is at "
    "least the floor (reward maximization's best mean reward minus the task's absolute tolerance, or times its "
    "ratio); if none reaches it, the highest mean reward. Ties: the higher reward, then the first listed."
)


def reward_floor(best_reward: float, tolerance: tuple[str, float]) -> float:
    """The reward a selected setting must reach: ``("minus", t)``: best - t; ``("times", r)``: best * r.

    Examples:
        >>> reward_floor(0.9, ("minus", 0.01)), reward_floor(400.0, ("times", 0.9))
        (0.89, 360.0)
    """
    kind, value = tolerance
    if kind == "minus":
        return best_reward - value
    if kind == "times":
        return best_reward * value
    raise ValueError(f"tolerance must be ('minus', t) or ('times', r), got {tolerance!r}.")


def select_setting(summaries: Mapping[str, Mapping[str, float]], floor: float) -> str:
    """The name chosen by :data:`SELECTION_RULE` among ``summaries`` (name -> {"reward", "diversity"} means).

    Args:
        summaries: per setting, its mean ``reward`` and mean ``diversity`` on the tuning seeds, in the
            order the sweep lists them. A diversity of None (a task without one) counts as equal for all.
        floor: the reward a setting must reach (:func:`reward_floor`).

    Raises:
        ValueError: ``summaries`` is empty.

    Examples:
        >>> sweep = {"c0.3": {"reward": 0.95, "diversity": 0.1}, "c3": {"reward": 0.93, "diversity": 0.8},
        ...          "c10": {"reward": 0.85, "diversity": 0.97}}
        >>> select_setting(sweep, floor=0.92), select_setting(sweep, floor=0.99)
        ('c3', 'c0.3')
    """
    if not summaries:
        raise ValueError("select_setting needs at least one setting.")
    names = list(summaries)

    def diversity(name: str) -> float:
        value = summaries[name].get("diversity")
        return 0.0 if value is None else value

    qualifying = [name for name in names if summaries[name]["reward"] >= floor]
    if qualifying:  # max keeps the first of equal keys: the order of the sweep breaks the last ties
        return max(qualifying, key=lambda name: (diversity(name), summaries[name]["reward"]))
    return max(names, key=lambda name: (summaries[name]["reward"], diversity(name)))
