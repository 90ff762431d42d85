"""The benchmark scripts run and print their JSON (slow: run with `make test-slow`; no timing asserted)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.parametrize("script, key", [("bench_loss.py", "ratio_one_pass_over_log_prob"),
                                         ("bench_tree.py", "speedup_batched_over_per_branch"),
                                         ("bench_grouped.py", "grouped_over_stock")])
def test_benchmark_prints_json_with_its_ratios(script, key):
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--rounds", "1"],
                            capture_output=True, text=True, check=True)
    report = json.loads(result.stdout)
    assert key in json.dumps(report)
