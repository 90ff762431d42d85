"""The benchmark harness (benchmarks/timing.py) and smoke runs of the scripts (no timing asserted).

The harness tests use a fake clock; the script runs (slow: ``make test-slow``) use ``--smoke``
configurations and check only the shape of the JSON they print.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import timing


class FakeClock:
    """A clock that moves only when a candidate says how long it took."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


def test_rounds_interleave_candidates_after_the_warm_up():
    calls = []
    clock = FakeClock()

    def candidate(name):
        return lambda: (calls.append(name), clock.advance(1.0))

    timing.measure({"a": candidate("a"), "b": candidate("b"), "c": candidate("c")}, 3, warmup=1,
                   min_seconds=0.0, clock=clock)
    assert calls == ["a", "b", "c"] * 4  # one warm-up round, then 3 timed rounds A, B, C, A, B, C, ...


def test_ratios_are_computed_within_each_round():
    clock = FakeClock()
    load = iter([1, 1] + [1, 1, 5, 5, 1, 1, 9, 9, 1, 1])  # warm-up, then a load that drifts round by round
    a = lambda: clock.advance(1.0 * next(load))
    b = lambda: clock.advance(2.0 * next(load))
    report = timing.measure({"a": a, "b": b}, 5, ratios={"b_over_a": ("b", "a"), "sum": (("a", "b"), "a")},
                            min_seconds=0.0, clock=clock)
    assert report["seconds_per_call"]["a"] == {"median": 1.0, "q1": 1.0, "q3": 5.0, "iqr": 4.0}
    ratio = report["ratios"]["b_over_a"]
    assert ratio["per_round"] == [2.0] * 5 and ratio["median"] == 2.0 and ratio["iqr"] == 0.0
    assert report["ratios"]["sum"]["median"] == 3.0 and report["ratios"]["sum"]["of"] == "(a + b) / (a)"


def test_short_candidates_are_repeated_per_sample_and_timed_per_call():
    clock = FakeClock()
    report = timing.measure({"fast": lambda: clock.advance(0.0625), "slow": lambda: clock.advance(1.0)}, 2,
                            min_seconds=0.25, clock=clock)
    assert report["calls_per_sample"] == {"fast": 4, "slow": 1}
    assert report["seconds_per_call"]["fast"]["median"] == 0.0625


def test_setup_runs_untimed_before_every_call():
    clock = FakeClock()
    setups = []
    report = timing.measure({"a": lambda: clock.advance(1.0)}, 3, setup={"a": lambda: (setups.append(1),
                                                                                       clock.advance(100.0))},
                            min_seconds=0.0, clock=clock)
    assert len(setups) == 4 and report["seconds_per_call"]["a"]["median"] == 1.0


def test_targets_judge_the_median_and_say_whether_the_iqr_is_clear():
    ratio = timing.summarize([1.0, 1.05, 1.08, 1.2, 1.3])
    assert timing.target(ratio, "<=", 1.10) == {"target": "<= 1.1", "measured_median": 1.08,
                                                 "measured_iqr": [1.05, 1.2], "met": True, "iqr_clear": False}
    assert timing.target(ratio, ">=", 1.0)["iqr_clear"] is True
    assert timing.summarize([3.0]) == {"median": 3.0, "q1": 3.0, "q3": 3.0, "iqr": 0.0}


@pytest.mark.slow
@pytest.mark.parametrize("script, ratio_path", [
    ("bench_loss.py", ("chunk_small", "ratios", "anchored_over_log_prob_plus_reference")),
    ("bench_tree.py", ("mlp", "ratios", "speedup_tree_over_independent")),
    ("bench_grouped.py", ("worker_scaling", "ratios", "collector_scaling_over_raw_gym_scaling")),
    ("bench_dual_target_workers.py", ("ratios", "end_to_end_update_speedup")),
])
def test_benchmark_prints_one_json_document_with_its_ratios(script, ratio_path, tmp_path):
    if script in ("bench_grouped.py", "bench_dual_target_workers.py"):
        pytest.importorskip("gymnasium_robotics")
    out = tmp_path / "report.json"
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--smoke", "--rounds", "2",
                             "--threads", "1", "--out", str(out)], capture_output=True, text=True, check=True)
    report = json.loads(result.stdout)
    assert json.loads(out.read_text()) == report
    assert report["machine"]["torch_threads"] == 1 and report["machine"]["rounds"] == 2
    ratio = report
    for key in ratio_path:
        ratio = ratio[key]
    assert {"median", "q1", "q3", "iqr", "per_round"} <= set(ratio) and len(ratio["per_round"]) == 2
    for value in report["targets"].values():
        if isinstance(value, dict):
            assert isinstance(value["met"], bool) and isinstance(value["measured_median"], float)
    assert all(isinstance(met, bool) for met in report["targets_met"].values()) and report["targets_met"]
