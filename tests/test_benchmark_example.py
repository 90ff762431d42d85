"""examples/benchmark.py --quick over the five tasks: valid files, exact record counts, loadable policies."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_tmpo.trainers import load_policy

from conftest import argument_refusal, load_example

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "benchmark.py"

# One worker runs every test of this module: its module-scoped fixtures are built once (make test: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("benchmark_quick_run")


def benchmark_module():
    return load_example(SCRIPT.name)


def run(*arguments: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *arguments], capture_output=True, text=True, check=True)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark_quick")
    result = run("--quick", "--out", str(out))
    return out, result.stdout


def test_quick_run_writes_one_record_per_run_of_every_task(quick_run):
    out, stdout = quick_run
    bench = benchmark_module()
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["tasks"]) == set(bench.TASKS)
    for task, spec in bench.TASKS.items():
        records = [r for r in metrics["records"] if r["task"] == task]
        tuning = [r for r in records if r["split"] == "tuning"]
        report = [r for r in records if r["split"] == "report"]
        # tuning seed: the start, reward-max, 2 coefficients at the first swept epoch count (quick)
        assert len(tuning) == 2 + 2, task
        assert {r["seed"] for r in tuning} == {bench.TUNING_SEED}
        # reported seed 0: every row once
        assert sorted(r["row"] for r in report) == sorted(bench.ROWS), task
        assert {r["seed"] for r in report} == {0}
        chosen = metrics["tasks"][task]["tuning"]["chosen"]
        assert chosen in {r["row"] for r in tuning} and chosen.startswith("reward_max_kl_coef")
        for record in report:
            assert record["reward"] is not None, (task, record["row"])
            if record["row"] != "start":
                assert record["seconds_per_update"] > 0, (task, record["row"])
                assert record["policy"] is not None and Path(record["policy"]).is_dir(), (task, record["row"])
            if task == "fetch":  # evaluated in the shifted scene too
                assert 0.0 <= record["shifted_success"] <= 1.0, record["row"]
        for row in bench.ONE_DEFAULT_ROWS:
            assert "against_tuned_baseline" in metrics["tasks"][task]["goals"][row]
    table = (out / "table.md").read_text()
    assert all(f"## {task}" in table for task in bench.TASKS)
    assert (out / "summary.png").stat().st_size > 5000
    assert "wrote" in stdout


def test_a_saved_policy_of_the_quick_run_loads_in_one_line(quick_run):
    out, _ = quick_run
    metrics = json.loads((out / "metrics.json").read_text())
    record = next(r for r in metrics["records"]
                  if r["task"] == "wall_detour" and r["split"] == "report" and r["row"] == "matching_kl_budget")
    policy = load_policy(record["policy"])
    assert policy.saved_metadata["seed"] == 0


def test_merge_from_reuses_finished_children_without_running_them(quick_run, tmp_path):
    source, _ = quick_run
    run("--quick", "--tasks", "wall_detour", "--out", str(tmp_path), "--merge-from", str(source))
    assert not list((tmp_path / "wall_detour").glob("*.log"))  # no child ran here
    merged = json.loads((tmp_path / "metrics.json").read_text())["records"]
    original = [r for r in json.loads((source / "metrics.json").read_text())["records"] if r["task"] == "wall_detour"]
    assert [(r["row"], r["seed"], r["reward"]) for r in merged] == [(r["row"], r["seed"], r["reward"]) for r in original]


def test_the_tuning_seed_cannot_be_reported(tmp_path, monkeypatch, capsys):
    assert "tuning seed" in argument_refusal(SCRIPT.name, ["--seeds", "100", "--out", str(tmp_path)], monkeypatch, capsys)


def test_merge_only_reports_the_finished_seeds_and_names_the_missing_ones(quick_run, tmp_path):
    source, _ = quick_run
    bench = benchmark_module()
    result = run("--quick", "--tasks", "five_modes", "wall_detour", "--seeds", "0", "1", "--merge-only",
                 "--out", str(tmp_path), "--merge-from", str(source))
    assert not list(tmp_path.rglob("*.log"))  # no child ran
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for task in ("five_modes", "wall_detour"):
        assert metrics["tasks"][task]["seeds"] == [0] and metrics["tasks"][task]["missing_seeds"] == [1]
        report = [r for r in metrics["records"] if r["task"] == task and r["split"] == "report"]
        assert sorted(r["row"] for r in report) == sorted(bench.ROWS)  # seed 0's rows, once each
    assert (tmp_path / "table.md").read_text().count("Reported seeds: 0 (missing: 1).") == 2
    assert "seeds [1] missing" in result.stdout


def test_merge_only_leaves_out_a_task_no_folder_tuned(quick_run, tmp_path):
    source, _ = quick_run
    partial = tmp_path / "partial"
    (partial / "wall_detour").mkdir(parents=True)
    for child in ("tuning_seed100", "seed0"):
        shutil.copytree(source / "wall_detour" / child, partial / "wall_detour" / child)
    result = run("--quick", "--tasks", "five_modes", "wall_detour", "--merge-only",
                 "--out", str(tmp_path / "merged"), "--merge-from", str(partial))
    metrics = json.loads((tmp_path / "merged" / "metrics.json").read_text())
    assert list(metrics["tasks"]) == ["wall_detour"] and metrics["left_out_tasks"] == ["five_modes"]
    assert "left out" in result.stdout and "five_modes" in result.stdout


def test_merge_only_needs_a_folder_to_merge(tmp_path, monkeypatch, capsys):
    message = argument_refusal(SCRIPT.name, ["--merge-only", "--out", str(tmp_path)], monkeypatch, capsys)
    assert "--merge-from" in message
