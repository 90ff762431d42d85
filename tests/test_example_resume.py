"""Every example resumes exactly: killed after a checkpoint and resumed, it writes the same metrics.json.

A run is interrupted with ``--stop-after-checkpoints k`` (the process exits with ``os._exit``
right after its k-th checkpoint, as a kill would), resumed with ``--resume`` in the same
``--out``, and compared with an uninterrupted run of the same configuration. Wall-clock
times and the output folder are the only entries allowed to differ.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
KILLED_EXIT_CODE = 17  # ExperimentCheckpoint's simulated kill

QUICK_CONFIGS = {
    "five_peaks.py": ["--steps", "12", "--eval-every", "4", "--checkpoint-every", "5"],
    "five_modes_flow.py": ["--updates", "6", "--pretrain-updates", "20", "--eval-samples", "200",
                           "--eval-every", "3", "--checkpoint-every", "2", "--reference-noises", "4",
                           "--completions-per-noise", "100"],
    "tree_toy.py": ["--iterations", "6", "--pretrain-updates", "10", "--eval-every", "2", "--eval-samples", "100",
                    "--checkpoint-every", "2"],
    "wall_detour.py": ["--quick", "--iterations", "4", "--checkpoint-every", "2"],
    "t2i_digits.py": ["--quick", "--model", "mlp", "--checkpoint-every", "1"],
}
# Checkpoints to let through before the kill: inside a later run, so that finished runs,
# cached pre-training and an interrupted run are all restored.
STOP_AFTER = {"five_peaks.py": 3, "five_modes_flow.py": 4, "tree_toy.py": 4, "wall_detour.py": 3}
STOP_AFTER["t2i_digits.py"] = 5  # inside tree_grpo, after flow_grpo and flow_grpo_kl finished
QUICK_CONFIGS["torchrl_agent.py"] = ["--quick", "--iterations", "4", "--checkpoint-every", "2"]
STOP_AFTER["torchrl_agent.py"] = 5  # inside ppo (its first checkpoint), after matching and flow_grpo finished


def _without_run_specifics(value, key=None):
    """Drops wall-clock times and the output folder: they differ between any two runs."""
    if isinstance(value, dict):
        return {k: _without_run_specifics(v, k) for k, v in value.items()
                if k != "out" and "seconds" not in k and not k.startswith("time_per_iteration")}
    if isinstance(value, list):
        return [_without_run_specifics(v) for v in value]
    return value


def _run(script: str, out: Path, *extra: str) -> subprocess.CompletedProcess:
    command = [sys.executable, str(ROOT / "examples" / script), "--out", str(out), *QUICK_CONFIGS[script], *extra]
    return subprocess.run(command, capture_output=True, text=True, cwd=ROOT)


# The longest kill-and-resume runs are in `make test-slow` (make test keeps five_peaks: the checkpoint
# mechanics every example shares).
SLOW_RESUME = {"wall_detour.py", "torchrl_agent.py", "tree_toy.py", "five_modes_flow.py", "t2i_digits.py"}


@pytest.mark.parametrize("script", [pytest.param(name, marks=pytest.mark.slow) if name in SLOW_RESUME else name
                                    for name in sorted(QUICK_CONFIGS)])
def test_killed_and_resumed_run_ends_with_the_metrics_of_an_uninterrupted_run(tmp_path, script):
    uninterrupted = _run(script, tmp_path / "uninterrupted")
    assert uninterrupted.returncode == 0, uninterrupted.stderr[-3000:]
    killed = _run(script, tmp_path / "resumed", "--stop-after-checkpoints", str(STOP_AFTER[script]))
    assert killed.returncode == KILLED_EXIT_CODE, killed.stderr[-3000:]
    assert not (tmp_path / "resumed" / "metrics.json").exists()
    assert (tmp_path / "resumed" / "checkpoint.pt").is_file()
    resumed = _run(script, tmp_path / "resumed", "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    expected = json.loads((tmp_path / "uninterrupted" / "metrics.json").read_text())
    actual = json.loads((tmp_path / "resumed" / "metrics.json").read_text())
    assert _without_run_specifics(actual) == _without_run_specifics(expected)
    # The logger's position is restored too: the CSV curves hold every row exactly once.
    logs = {run: {path.relative_to(tmp_path / run).as_posix(): path.read_text()
                  for path in (tmp_path / run).glob("**/scalars/**/*.csv")} for run in ("uninterrupted", "resumed")}
    assert logs["resumed"] == logs["uninterrupted"]
    if script in SAVES_POLICIES:  # every finished run's policy is there, with the uninterrupted run's weights
        weights = {run: _saved_weights(tmp_path / run) for run in ("uninterrupted", "resumed")}
        assert weights["resumed"] == weights["uninterrupted"] and weights["resumed"]


SAVES_POLICIES = ("five_modes_flow.py", "wall_detour.py")


def _saved_weights(out: Path) -> dict[str, bytes]:
    """``policies/<run>/model.safetensors`` of an example's --out, by run folder."""
    return {path.parent.name: path.read_bytes() for path in (out / "policies").glob("*/model.safetensors")}


@pytest.mark.slow
def test_seeds_run_as_separate_processes_and_merged_end_with_the_metrics_of_one_run(tmp_path):
    config = ["--iterations", "3", "--sft-updates", "50", "--demos", "10", "--eval-batches", "1",
              "--methods", "tmpo_recommended", "reward_max_flow_sde", "--checkpoint-every", "1"]

    def run(out: str, *extra: str) -> subprocess.CompletedProcess:
        command = [sys.executable, str(ROOT / "examples" / "wall_detour.py"), "--out", str(tmp_path / out),
                   *config, *extra]
        return subprocess.run(command, capture_output=True, text=True, cwd=ROOT)

    for out, extra in (("together", ["--seeds", "2"]), ("seed0", ["--seeds", "1"]),
                       ("seed1", ["--seeds", "1", "--first-seed", "1"])):
        result = run(out, *extra)
        assert result.returncode == 0, result.stderr[-3000:]
    # With every run finished in the merged folders, nothing is trained: a single progress
    # checkpoint would stop the process (exit code 17).
    merged = run("merged", "--seeds", "2", "--merge-from", str(tmp_path / "seed0"), str(tmp_path / "seed1"),
                 "--stop-after-checkpoints", "1")
    assert merged.returncode == 0, merged.stderr[-3000:]
    expected = json.loads((tmp_path / "together" / "metrics.json").read_text())
    actual = json.loads((tmp_path / "merged" / "metrics.json").read_text())
    assert len(actual["methods"]["tmpo_recommended"]["id_success"]["per_seed"]) == 2
    assert _without_run_specifics(actual) == _without_run_specifics(expected)
    # The merged runs' policies are copied from the folders they ran in: 3 runs (SFT included) x 2 seeds.
    merged_weights = _saved_weights(tmp_path / "merged")
    assert sorted(merged_weights) == sorted(f"{name}_seed{seed}" for name in ("sft", "tmpo_recommended",
                                                                            "reward_max_flow_sde") for seed in (0, 1))
    assert merged_weights == _saved_weights(tmp_path / "together")
