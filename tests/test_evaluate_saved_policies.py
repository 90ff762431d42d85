"""examples/evaluate_saved_policies.py: every saved policy of a run evaluated once per split, resumable."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # a quick run of an example (~20 s): make test-slow
def test_saved_policies_of_a_quick_run_are_evaluated_per_split_and_method_and_the_resume_reuses_them(tmp_path):
    train = [sys.executable, str(ROOT / "examples" / "wall_detour.py"), "--quick", "--methods", "tmpo_recommended",
             "reward_max_flow_sde", "--out", str(tmp_path / "run")]
    trained = subprocess.run(train, capture_output=True, text=True, cwd=ROOT)
    assert trained.returncode == 0, trained.stderr[-3000:]
    command = [sys.executable, str(ROOT / "examples" / "evaluate_saved_policies.py"), "--sim", "torch",
               "--policies", str(tmp_path / "run" / "policies"), "--groups", "2", "--group-size", "2",
               "--eval-batches", "1", "--out", str(tmp_path / "eval")]
    first = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    assert first.returncode == 0, first.stderr[-3000:]
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert sorted(metrics["methods"]) == ["reward_max_flow_sde", "sft", "tmpo_recommended"]
    assert metrics["splits"] == ["id", "block_left"] and metrics["scene_shift"] is None  # WallDetour has no shift
    assert metrics["episodes_per_split"] == 4
    for summary in metrics["methods"].values():
        assert summary["seeds"] == [0]
        assert 0.0 <= summary["id_success"]["mean"] <= 1.0 and 0.0 <= summary["block_left_success"]["mean"] <= 1.0
    assert metrics["methods"]["sft"]["kl_to_start"]["mean"] == 0.0
    assert first.stdout.count("(evaluated)") == 3
    again = subprocess.run([*command, "--resume"], capture_output=True, text=True, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("(from the checkpoint)") == 3 and "(evaluated)" not in again.stdout
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["methods"] == metrics["methods"]
    assert (tmp_path / "eval" / "splits.png").stat().st_size > 2000
