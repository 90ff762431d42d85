"""The benchmark's selection rule and goals: brute-force truth and invariances."""

import itertools

from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_tmpo.experiments.benchmark_goals import frontier_goal, ratio_goal
from torchrl_tmpo.experiments.selection_rule import reward_floor, select_setting

values = st.floats(min_value=-10, max_value=10, allow_nan=False, allow_infinity=False)
sweeps = st.lists(st.tuples(values, values), min_size=1, max_size=6)


def brute_force(sweep: dict, floor: float) -> str:
    """The rule read literally: qualifying settings first, then diversity, then reward, then order."""
    names = list(sweep)
    qualifying = [n for n in names if sweep[n]["reward"] >= floor]
    pool = qualifying or names
    key = (lambda n: (sweep[n]["diversity"], sweep[n]["reward"])) if qualifying else \
        (lambda n: (sweep[n]["reward"], sweep[n]["diversity"]))
    best = max(key(n) for n in pool)
    return next(n for n in pool if key(n) == best)


@settings(max_examples=200, deadline=None)
@given(sweeps, values)
def test_selection_matches_the_rule_read_literally(points, floor):
    sweep = {f"s{i}": {"reward": r, "diversity": d} for i, (r, d) in enumerate(points)}
    assert select_setting(sweep, floor) == brute_force(sweep, floor)


integers = st.integers(min_value=-20, max_value=20)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(integers, integers), min_size=1, max_size=6), integers,
       st.sampled_from([0.25, 0.5, 2.0, 4.0]), integers)
def test_selection_does_not_depend_on_the_reward_scale(points, floor, scale, shift):
    """Rescaling every reward and the floor by one positive affine map picks the same setting (values
    chosen so that the map is exact in floating point)."""
    sweep = {f"s{i}": {"reward": float(r), "diversity": float(d)} for i, (r, d) in enumerate(points)}
    moved = {n: {"reward": e["reward"] * scale + shift, "diversity": e["diversity"]} for n, e in sweep.items()}
    assert select_setting(moved, floor * scale + shift) == select_setting(sweep, float(floor))


def test_floor_kinds():
    assert reward_floor(0.9, ("minus", 0.01)) == 0.9 - 0.01
    assert reward_floor(400.0, ("times", 0.9)) == 400.0 * 0.9


def summary(reward, reward_std, diversity, diversity_std):
    return {"reward": {"mean": reward, "std": reward_std}, "diversity": {"mean": diversity, "std": diversity_std}}


def test_frontier_goal_on_a_grid_of_cases():
    base = summary(0.9, 0.02, 0.8, 0.05)
    for reward, diversity in itertools.product([0.85, 0.88, 0.9, 0.95], [0.7, 0.8, 0.9]):
        goal = frontier_goal(summary(reward, 0.0, diversity, 0.0), base)
        on = reward >= 0.9 - 0.02 and diversity >= 0.8
        beats = on and (reward > 0.92 or diversity > 0.85)
        assert goal["on_or_above_frontier"] == on, (reward, diversity)
        assert goal["beats_by_more_than_spread"] == beats, (reward, diversity)
        assert abs(goal["reward_gap"] - (reward - 0.9)) < 1e-12


def test_goals_without_diversity_or_reference():
    goal = frontier_goal({"reward": {"mean": 1.0, "std": 0.0}}, {"reward": {"mean": 0.5, "std": 0.1}})
    assert goal["on_or_above_frontier"] and goal["beats_by_more_than_spread"] and goal["diversity_gap"] is None
    assert ratio_goal(None, 1.0, 0.9)["met"] is None
    assert ratio_goal(91.0, 100.0, 0.9)["met"] and not ratio_goal(89.0, 100.0, 0.9)["met"]
    # a negative reference: within 10 % below it, not "0.9 x" (which would sit above it)
    assert ratio_goal(-10.5, -10.0, 0.9)["met"] and not ratio_goal(-11.5, -10.0, 0.9)["met"]
    assert ratio_goal(-10.5, -10.0, 0.9)["ratio"] is None
