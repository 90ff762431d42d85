"""examples/sft_execution_sweep.py: one SFT fit, every execution setting evaluated once, resumable."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "sft_execution_sweep.py"


def run(out: Path, *extra: str) -> subprocess.CompletedProcess:
    command = [sys.executable, str(SCRIPT), "--sim", "torch", "--quick", "--execute", "1", "4",
               "--noise-level", "0.1", "0.5", "--flow-steps", "2", "--out", str(out), *extra]
    return subprocess.run(command, capture_output=True, text=True, cwd=ROOT)


@pytest.mark.slow  # a quick run of an example (~20 s): make test-slow
def test_quick_sweep_evaluates_each_setting_of_the_product_once_and_resumes_without_refitting(tmp_path):
    first = run(tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    settings = [(row["execute"], row["noise_level"], row["flow_steps"]) for row in metrics["settings"]]
    assert settings == [(1, 0.1, 2), (1, 0.5, 2), (4, 0.1, 2), (4, 0.5, 2)]
    assert all(0.0 <= row["id_success"] <= 1.0 for row in metrics["settings"])
    assert metrics["episodes_per_setting"] == 1 * 1 * 2  # --quick: 1 batch of 1 group of 2
    assert (tmp_path / "sft_execution_sweep.png").stat().st_size > 2000
    assert "SFT policy: fitted" in first.stdout and first.stdout.count("(evaluated)") == 4
    again = run(tmp_path, "--resume")  # everything cached: the same numbers, nothing refitted or re-evaluated
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads((tmp_path / "metrics.json").read_text())["settings"] == metrics["settings"]
    assert "SFT policy: from the checkpoint" in again.stdout
    assert again.stdout.count("(from the checkpoint)") == 4 and "(evaluated)" not in again.stdout
