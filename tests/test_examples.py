"""Examples run end to end and write their metrics and plots (numbers asserted only in slow tests)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import argument_refusal

ROOT = Path(__file__).resolve().parents[1]


def test_five_peaks_example_writes_metrics_and_plots(tmp_path):
    command = [sys.executable, str(ROOT / "examples" / "five_peaks.py"), "--out", str(tmp_path), "--steps", "20"]
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "tmpo" in result.stdout and "reward_max" in result.stdout
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for method in ("tmpo", "reward_max"):
        mass = metrics[method]["mode_mass"]
        assert len(mass) == 5 and all(0.0 <= m <= 1.0 for m in mass) and sum(mass) <= 1.0 + 1e-6
        assert 0.0 <= metrics[method]["mode_entropy"] <= 1.0
    assert abs(sum(metrics["target_fixed_point"]["mode_mass"]) - 1.0) < 0.2
    for name in ("densities.png", "mode_mass.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_readme_quickstart_runs_and_keeps_the_modes_it_claims():
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("## Quickstart") :]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    masses = json.loads(result.stdout.strip().splitlines()[-1].split(":", 1)[1])
    assert len(masses) == 5 and min(masses) >= 0.08, result.stdout


@pytest.mark.slow  # ~40 s; five_modes_flow.py's settings runs stay in make test, here and in the benchmark's quick run
def test_five_modes_flow_example_writes_metrics_and_plots(tmp_path):
    command = [sys.executable, str(ROOT / "examples" / "five_modes_flow.py"), "--out", str(tmp_path),
               "--updates", "6", "--pretrain-updates", "20", "--eval-samples", "200", "--eval-every", "3",
               "--reference-noises", "4", "--completions-per-noise", "100"]
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "reward_max" in result.stdout
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for method in ("tmpo", "tmpo_anchored", "reward_max"):
        assert len(metrics[method]["mode_mass"]) == 5
        assert 0.0 <= metrics[method]["mode_entropy"] <= 1.0
        assert metrics[method]["history"]["update"][-1] == 6
        assert metrics[method]["name"] == method and metrics[method]["seed"] == 0
        assert metrics[method]["seconds_per_update"] > 0 and metrics[method]["kl_to_start"] is not None
    for name in ("samples.png", "mode_mass.png", "reward_vs_entropy.png"):
        assert (tmp_path / name).stat().st_size > 1000
    # One saved policy per run plus the pre-trained start; a loaded one has the saved weights and samples.
    import torch
    from safetensors.torch import load_file

    from torchrl_tmpo.trainers import load_policy

    policies = tmp_path / "policies"
    methods = ["tmpo", "tmpo_anchored", "tmpo_recommended", "reward_max", "reward_max_kl"]
    assert sorted(p.name for p in policies.iterdir()) == sorted(f"{m}_seed0" for m in [*methods, "start"])
    policy = load_policy(policies / "tmpo_seed0")
    saved = load_file(policies / "tmpo_seed0" / "model.safetensors")
    assert saved.keys() == policy.state_dict().keys()
    assert all(torch.equal(saved[key], value) for key, value in policy.state_dict().items())
    assert policy.saved_metadata["metrics"]["reward"] == metrics["tmpo"]["reward"]
    assert policy.sample(batch_size=4)[0].shape == (4, 2)


def test_five_modes_flow_runs_given_settings_including_the_outcome_density_policy(tmp_path):
    settings = '[{"loss": "tmpo", "target": "anchored", "kernel": "outcome_density"}, {"loss": "reward_max"}]'
    command = [sys.executable, str(ROOT / "examples" / "five_modes_flow.py"), "--out", str(tmp_path),
               "--settings", settings, "--updates", "2", "--pretrain-updates", "10", "--steps", "4",
               "--eval-samples", "100", "--eval-every", "1"]
    subprocess.run(command, capture_output=True, text=True, check=True)
    rows = json.loads((tmp_path / "sweep.json").read_text())["rows"]
    assert [row["setting"]["loss"] for row in rows] == ["tmpo", "reward_max"]
    assert all(len(row["mode_mass"]) == 5 for row in rows)
    assert [row["name"] for row in rows] == ["sweep_0", "sweep_1"] and {row["seed"] for row in rows} == {0}
    assert sorted(p.name for p in (tmp_path / "policies").iterdir()) == ["start_seed0", "sweep_0_seed0",
                                                                          "sweep_1_seed0"]


def test_five_modes_flow_runs_settings_named_by_a_json_object_and_saves_their_policies(tmp_path):
    from torchrl_tmpo.modules import FlowSampler
    from torchrl_tmpo.trainers import load_policy

    settings = json.dumps({"rm_noise": {"loss": "reward_max", "kernel": "flow_noise"},
                           "anchored": {"loss": "tmpo", "target": "anchored"}})
    command = [sys.executable, str(ROOT / "examples" / "five_modes_flow.py"), "--out", str(tmp_path), "--seed", "3",
               "--settings", settings, "--updates", "2", "--pretrain-updates", "10", "--steps", "4",
               "--eval-samples", "100", "--eval-every", "1"]
    subprocess.run(command, capture_output=True, text=True, check=True)
    rows = json.loads((tmp_path / "sweep.json").read_text())["rows"]
    assert [(row["name"], row["seed"]) for row in rows] == [("rm_noise", 3), ("anchored", 3)]
    for row in rows:
        for key in ("reward", "mode_entropy", "modes_kept", "kl_to_start", "seconds", "seconds_per_update"):
            assert row[key] is not None, key
    policies = tmp_path / "policies"
    assert sorted(p.name for p in policies.iterdir()) == ["anchored_seed3", "rm_noise_seed3", "start_seed3"]
    policy = load_policy(policies / "rm_noise_seed3")  # Flow-Noise: its noise head was trained and saved
    assert isinstance(policy, FlowSampler) and policy.saved_metadata["method"] == "rm_noise"
    assert policy.saved_metadata["metrics"]["mode_entropy"] == rows[0]["mode_entropy"]
    assert policy.sample(batch_size=5)[0].shape == (5, 2)


def test_five_modes_flow_refuses_a_settings_name_that_cannot_name_a_folder(tmp_path, monkeypatch, capsys):
    error = argument_refusal("five_modes_flow.py", ["--out", str(tmp_path), "--settings", '{"a/b": {"loss": "reward_max"}}'],
                     monkeypatch, capsys)
    assert "the run name 'a/b'" in error


def test_tree_toy_example_writes_metrics_and_branch_plot(tmp_path):
    command = [sys.executable, str(ROOT / "examples" / "tree_toy.py"), "--out", str(tmp_path), "--iterations", "4",
               "--pretrain-updates", "10", "--eval-every", "2", "--eval-samples", "100"]
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "coarse_to_fine" in result.stdout
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for name in ("coarse_to_fine", "random_window"):
        history = metrics[name]["history"]
        assert len(history["branch_levels"]) == 4 and all(len(levels) == 3 for levels in history["branch_levels"])
        assert metrics[name]["mean_nfe_per_iteration"] <= metrics[name]["independent_nfe_per_iteration"]
    for name in ("branch_levels.png", "curves.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_wall_detour_quick_run_writes_valid_metrics_and_plots(tmp_path):
    command = [sys.executable, str(ROOT / "examples" / "wall_detour.py"), "--quick", "--out", str(tmp_path)]
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "Block-Left" in result.stdout
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    methods = metrics["methods"]
    assert {"sft", "tmpo", "reward_max_flow_sde", "reward_max_flow_noise"} <= set(methods)
    for summary in methods.values():
        for name in ("id_success", "left_mass", "right_mass", "route_entropy", "block_left_success"):
            assert 0.0 <= summary[name]["mean"] <= 1.0 and summary[name]["std"] >= 0.0
        left, right = summary["left_mass"]["mean"], summary["right_mass"]["mean"]
        assert left + right == 0.0 or abs(left + right - 1.0) < 1e-6
    for name in ("rollouts.png", "route_mass.png", "training_curves.png"):
        assert (tmp_path / name).stat().st_size > 1000
    assert list(tmp_path.glob("**/scalars/**/*.csv"))  # TorchRL's CSV logger wrote the curves
    assert metrics["seeds"] == [0] and all(len(value) == 1 for value in metrics["seconds_per_update"].values())
    # One saved policy per method and seed plus the SFT start; a loaded one has the saved weights and acts.
    import torch
    from safetensors.torch import load_file
    from tensordict import TensorDict

    from torchrl_tmpo.trainers import load_policy

    policies = tmp_path / "policies"
    assert sorted(p.name for p in policies.iterdir()) == sorted(f"{method}_seed0" for method in methods)
    policy = load_policy(policies / "reward_max_flow_noise_seed0")  # with the Flow-Noise head's parameters
    saved = load_file(policies / "reward_max_flow_noise_seed0" / "model.safetensors")
    assert saved.keys() == policy.state_dict().keys()
    assert all(torch.equal(saved[key], value) for key, value in policy.state_dict().items())
    recorded = policy.saved_metadata["metrics"]
    assert recorded["id_success"] == methods["reward_max_flow_noise"]["id_success"]["per_seed"][0]
    td = policy(TensorDict({"observation": torch.zeros(3, 2)}, [3]))
    assert td["action"].shape == (3, 4, 2) and td["vla_action", "chunk"].shape == (3, 8, 2)


def test_readme_grouped_rollout_snippet_runs():
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("## Grouped action-chunk rollouts") :]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert "coverage" in result.stdout and "route_mass" in result.stdout


@pytest.mark.slow
def test_wall_detour_reward_max_collapses_and_anchored_raw_keeps_both_routes(tmp_path):
    """The measured finding of docs/findings.md section 6, on one seed and half the budget."""
    command = [sys.executable, str(ROOT / "examples" / "wall_detour.py"), "--out", str(tmp_path), "--seeds", "1",
               "--iterations", "150", "--methods", "tmpo_anchored_raw", "reward_max_flow_sde"]
    subprocess.run(command, capture_output=True, text=True, check=True)
    methods = json.loads((tmp_path / "metrics.json").read_text())["methods"]
    reward_max, anchored = methods["reward_max_flow_sde"], methods["tmpo_anchored_raw"]
    assert reward_max["left_mass"]["mean"] >= 0.9 and reward_max["block_left_success"]["mean"] <= 0.1
    assert anchored["route_entropy"]["mean"] >= 0.7 and anchored["block_left_success"]["mean"] >= 0.2
    assert anchored["id_success"]["mean"] >= 0.8


def _frontier_families_run(tmp_path, families):
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import frontier
    finally:
        sys.path.remove(str(ROOT / "examples"))
    command = [sys.executable, str(ROOT / "examples" / "frontier.py"), "--quick", "--out", str(tmp_path),
               "--families", *families]
    subprocess.run(command, capture_output=True, text=True, check=True)
    return frontier, json.loads((tmp_path / "metrics.json").read_text())


@pytest.mark.slow  # ~40 s (make test-slow); the selection rule itself is tested in test_benchmark_rules.py
def test_frontier_quick_run_of_some_families_sweeps_those_and_predicts_the_budget_fixed_points(tmp_path):
    families = ["reward_max", "matching_anchored", "matching_kl_budget"]
    frontier, metrics = _frontier_families_run(tmp_path, families)
    for task in frontier.TASKS:
        result = metrics["tasks"][task]
        # reward_max (1 setting) + two values of each swept family, each with 1 and 4 epochs.
        assert len(result["settings"]) == 2 * (1 + 2 + 2)
        assert len(result["records"]) == 2 * len(result["settings"])
        assert set(result["chosen"]) == set(families)
    budget = [r for r in metrics["tasks"]["five_modes"]["records"] if r["family"] == "matching_kl_budget"]
    assert len(budget) == 2 * 2 * 2  # two budgets x two epoch counts x two seeds
    for record in budget:  # the population tilt whose KL to the reference samples is the budget
        predicted = record["predicted_fixed_point"]
        assert predicted["marginal_tilt"]["kl_to_reference"] == pytest.approx(record["value"], rel=1e-4)


@pytest.mark.slow
def test_frontier_quick_run_writes_one_record_per_setting_and_seed(tmp_path):
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import frontier
    finally:
        sys.path.remove(str(ROOT / "examples"))
    command = [sys.executable, str(ROOT / "examples" / "frontier.py"), "--quick", "--out", str(tmp_path)]
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "chosen on seeds [100], reported on seeds [0]" in result.stdout
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["tuning_seeds"] == [100] and metrics["report_seeds"] == [0]
    for task, spec in frontier.TASKS.items():
        result = metrics["tasks"][task]
        # --quick: the two reference points and two values of each swept family, each with 1 and 4 epochs.
        swept = sum(1 for parameter, _, _ in spec["families"].values() if parameter)
        expected_settings = 2 * (len(spec["families"]) - swept) + 2 * 2 * swept
        assert len(result["settings"]) == expected_settings
        assert len(result["records"]) == 2 * expected_settings  # one per setting and seed (a tuning, a reported)
        assert {r["split"] for r in result["records"]} == {"tuning", "report"}
        assert set(result["chosen"]) == set(spec["families"])
        for family, name in result["chosen"].items():
            assert result["settings"][name]["family"] == family
        for entry in result["report"].values():
            assert entry["reward"]["std"] >= 0.0 and 0.0 <= entry["diversity"]["mean"] <= 1.0
        assert len(result["group_size"]) == 1 + len(spec["other_group_sizes"])
        assert (tmp_path / f"frontier_{task}.png").stat().st_size > 1000
        assert (tmp_path / f"group_size_{task}.png").stat().st_size > 1000
    convergence = metrics["tasks"]["five_modes"]["fixed_point_convergence"]
    # The settings with a predicted fixed point (anchored, KL in the reward, the three KL-budget families), reported seed.
    assert len(convergence) == 5 * 2 * 2
    assert (tmp_path / "fixed_point_five_modes.png").stat().st_size > 1000
    # The toy's anchored settings carry their predicted fixed point pi_ref exp(beta R) (beta = 1 / c in reward).
    anchored = [r for r in metrics["tasks"]["five_modes"]["records"]
                if r["family"] in ("matching_anchored", "reward_max_kl_reward")]
    assert len(anchored) == 2 * 2 * 2 * 2  # two families x two values x two epochs x two seeds
    for record in anchored:
        predicted = record["predicted_fixed_point"]
        beta = record["value"] if record["family"] == "matching_anchored" else 1.0 / record["value"]
        assert predicted["beta"] == pytest.approx(beta)
        assert all(m >= 0.0 for m in predicted["mode_mass"]) and sum(predicted["mode_mass"]) <= 1.0 + 1e-5


def _t2i_rows():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import t2i_digits
    finally:
        sys.path.remove(str(ROOT / "examples"))
    return t2i_digits.ROWS, t2i_digits.COLUMNS


def _check_t2i_outputs(out: Path, rows: list[str], seeds: int):
    import math

    _, columns = _t2i_rows()
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics["rows"]) == rows
    for name, row in metrics["rows"].items():
        assert set(columns) <= set(row)
        for column in columns:
            assert len(row[column]["per_seed"]) == seeds, (name, column)
        for column in ("task_reward", "other_reward", "correctness", "stroke", "near_duplicate_rate"):
            assert all(0.0 <= value <= 1.0 for value in row[column]["per_seed"]), (name, column)
        assert all(value >= 0.0 for value in row["latent_diversity"]["per_seed"] + row["feature_diversity"]["per_seed"])
        trained = name != "base"
        for column in ("time_per_iteration_s", "time_per_iteration_cpu_s"):
            assert (row[column]["mean"] is not None) == trained
            if trained:
                assert all(value > 0.0 for value in row[column]["per_seed"]) and row[column]["std"] >= 0.0
        # The matching losses report the entropy of the policy's distribution over a group (0 ... log K).
        matching = trained and row["setting"]["loss"] in ("tmpo", "tmpo_recommended")
        if not trained or matching or row["setting"]["loss"] == "reward_max":
            assert (row["policy_entropy"]["mean"] is not None) == matching, name
        if matching:
            assert 0.0 <= row["policy_entropy"]["mean"] <= math.log(metrics["config"]["group_size"]) + 1e-6
        # The path KL to the pre-trained model, on the evaluation samples: 0 for base itself.
        assert all(math.isfinite(value) for value in row["kl_to_start"]["per_seed"]), name
        if not trained:
            assert row["kl_to_start"]["per_seed"] == [0.0] * seeds
    table = (out / "table.md").read_text().splitlines()
    assert [line.split("|")[1].strip() for line in table if line.startswith("| ") and "Method" not in line] == rows
    assert (out / "samples.png").stat().st_size > 1000 and (out / "curves.png").stat().st_size > 1000
    assert list(out.glob("**/scalars/**/*.csv"))  # TorchRL's CSV logger wrote the curves
    _check_t2i_policies(out, metrics, seeds)
    return metrics


def _check_t2i_policies(out: Path, metrics: dict, seeds: int):
    """One saved policy per trained run (none for base), with its metadata; peft adapters with --lora."""
    first = metrics["config"]["first_seed"]
    trained = [name for name, row in metrics["rows"].items() if row["setting"] is not None]
    expected = {f"{name}_seed{seed}" for name in trained for seed in range(first, first + seeds)}
    folders = {path.name for path in (out / "policies").iterdir()} if (out / "policies").exists() else set()
    assert folders == expected
    for folder in folders:
        saved = json.loads((out / "policies" / folder / "policy.json").read_text())
        assert saved["builder"] == "torchrl_tmpo.experiments.t2i_digits:digit_flow_policy"
        assert saved["config"]["lora_rank"] == metrics["config"]["lora"]
        name = saved["metadata"]["method"]
        assert folder == f"{name}_seed{saved['metadata']['seed']}"
        assert saved["metadata"]["setting"] == metrics["rows"][name]["setting"]
        assert saved["metadata"]["metrics"]["task_reward"] in metrics["rows"][name]["task_reward"]["per_seed"]
        assert (out / "policies" / folder / "model.safetensors").is_file()
        adapter = out / "policies" / folder / "adapter"
        if metrics["config"]["lora"] is None:
            assert not adapter.exists()
        else:
            assert {path.name for path in adapter.iterdir()} == {"adapter_config.json", "adapter_model.safetensors"}
            assert json.loads((adapter / "adapter_config.json").read_text())["r"] == metrics["config"]["lora"]


@pytest.mark.slow  # ~65 s; make test runs t2i_digits.py --quick (flux-tiny) through the benchmark's quick run
def test_t2i_digits_quick_run_writes_every_row_and_valid_files(tmp_path):
    rows, _ = _t2i_rows()
    command = [sys.executable, str(ROOT / "examples" / "t2i_digits.py"), "--quick", "--out", str(tmp_path)]
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "tmpo_recommended" in result.stdout
    metrics = _check_t2i_outputs(tmp_path, list(rows), seeds=1)
    assert metrics["config"]["model"] == "flux-tiny" and metrics["config"]["lora"] is None
    assert set(metrics["time_per_iteration_vs_flow_grpo"]) == set(rows) - {"base"}
    assert metrics["time_per_iteration_vs_flow_grpo"]["flow_grpo"] == 1.0
    assert set(metrics["time_per_iteration_cpu_vs_flow_grpo"]) == set(rows) - {"base"}


@pytest.mark.slow
def test_t2i_digits_runs_the_sd3_transformer_with_lora_and_the_reward_mix(tmp_path):
    rows = ["base", "flow_grpo_kl", "tmpo_recommended", "tmpo"]
    command = [sys.executable, str(ROOT / "examples" / "t2i_digits.py"), "--quick", "--out", str(tmp_path),
               "--model", "sd3-tiny", "--lora", "2", "--reward", "mix", "--rows", *rows]
    subprocess.run(command, capture_output=True, text=True, check=True)
    metrics = _check_t2i_outputs(tmp_path, rows, seeds=1)
    assert metrics["config"]["lora"] == 2 and metrics["config"]["reward"] == "mix"


T2I_CUSTOM = {"collector": "coarse_to_fine", "loss": "trajectory_balance", "kl_budget": 0.03,
              "replay": {"capacity": 20, "groups": 5}}


def test_t2i_digits_runs_settings_rows_and_saves_policies_that_load_and_sample_alike(tmp_path):
    import torch
    from safetensors.torch import load_file

    from torchrl_tmpo.trainers import load_checkpoint, load_policy

    rows = ["base", "custom", "matching_kl_budget_trust_region"]
    command = [sys.executable, str(ROOT / "examples" / "t2i_digits.py"), "--quick", "--model", "mlp",
               "--out", str(tmp_path), "--rows", *rows, "--settings", json.dumps({"custom": T2I_CUSTOM})]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = _check_t2i_outputs(tmp_path, rows, seeds=1)
    assert metrics["rows"]["custom"]["setting"] == T2I_CUSTOM
    assert metrics["rows"]["matching_kl_budget_trust_region"]["setting"]["trust_region"] == 0.01
    for name in ("custom", "matching_kl_budget_trust_region"):
        assert len(metrics["rows"][name]["kl_to_start"]["per_seed"]) == 1
    # The saved policy is the trained one: its weights, and its evaluation samples again.
    folder = tmp_path / "policies" / "custom_seed0"
    policy = load_policy(folder)
    weights = load_file(folder / "model.safetensors")
    assert weights.keys() == policy.state_dict().keys()
    assert all(torch.equal(weights[name], value) for name, value in policy.state_dict().items())
    assert policy.saved_metadata["setting"] == T2I_CUSTOM and policy.saved_metadata["seed"] == 0
    config = metrics["config"]
    prompts = torch.arange(10).repeat_interleave(config["eval_samples"])
    images, _ = policy.sample(prompts, generator=torch.Generator().manual_seed(10_000))  # the seed's eval noise
    assert images.shape == (len(prompts), 1, 8, 8) and torch.isfinite(images).all()
    shown = images.reshape(10, config["eval_samples"], 1, 8, 8)[[2, 5, 8], :3]  # what samples.png shows
    evaluated = torch.tensor(load_checkpoint(tmp_path / "checkpoint.pt")["finished"]["custom/seed0"]["samples"])
    torch.testing.assert_close(shown, evaluated, rtol=0, atol=1e-5)


def test_t2i_digits_refuses_a_setting_key_the_loss_does_not_know(tmp_path, monkeypatch, capsys):
    bad = {**T2I_CUSTOM, "kl_budjet": 0.1}
    error = argument_refusal("t2i_digits.py", ["--quick", "--model", "mlp", "--out", str(tmp_path), "--rows", "custom",
                                       "--settings", json.dumps({"custom": bad})], monkeypatch, capsys)
    assert "kl_budjet" in error and "'custom'" in error, error
    assert not list(tmp_path.iterdir())  # refused before anything was written


@pytest.mark.slow  # ~40 s; the peft save format itself is checked in tests/test_t2i_policy_builder.py
def test_t2i_digits_with_lora_saves_the_peft_adapters(tmp_path):
    rows = ["base", "tmpo_recommended"]
    command = [sys.executable, str(ROOT / "examples" / "t2i_digits.py"), "--quick", "--lora", "2",
               "--out", str(tmp_path), "--rows", *rows]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = _check_t2i_outputs(tmp_path, rows, seeds=1)  # checks the adapter folder too
    assert metrics["rows"]["tmpo_recommended"]["kl_to_start"]["per_seed"][0] > -1.0


@pytest.mark.slow  # ~35 s; torchrl_agent.py's --quick runs in make test through the benchmark's quick run and tests/test_torchrl_agent.py
def test_torchrl_agent_quick_run_writes_valid_metrics_curves_and_logs(tmp_path):
    command = [sys.executable, str(ROOT / "examples" / "torchrl_agent.py"), "--quick", "--seeds", "2",
               "--out", str(tmp_path)]
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "return before" in result.stdout and "s / iteration" in result.stdout
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    config, losses = metrics["config"], metrics["losses"]
    assert metrics["seeds"] == [0, 1]
    assert list(losses) == ["matching", "flow_grpo", "ppo"]
    batch_steps = config["groups"] * config["group_size"] * config["max_steps"]
    for summary in losses.values():
        for mode in ("stochastic", "deterministic"):
            for when in ("before", "after", "gain"):
                entry = summary[mode][when]
                assert len(entry["per_seed"]) == 2 and entry["std"] >= 0.0
            # Every loss starts from the same pre-trained checkpoint of each seed.
            assert summary[mode]["before"] == losses["ppo"][mode]["before"]
        assert summary["env_steps"] == [config["iterations"] * batch_steps] * 2  # the same env steps for every loss
        assert [len(curve) for curve in summary["curves"]] == [config["iterations"]] * 2
        assert len(summary["seconds_per_iteration"]["per_seed"]) == 2
        assert all(seconds > 0 for seconds in summary["seconds_per_iteration"]["per_seed"])
    assert (tmp_path / "return_curves.png").stat().st_size > 1000
    scalars = tmp_path / "torchrl_agent" / "scalars"
    logged = sorted(path.relative_to(scalars).as_posix() for path in scalars.glob("**/*.csv"))
    assert logged == sorted([f"pretrain/seed{seed}/return.csv" for seed in (0, 1)]
                            + [f"{name}/seed{seed}/{key}.csv" for name in losses for seed in (0, 1)
                               for key in ("return", "loss")])
    rows = (scalars / "ppo" / "seed1" / "return.csv").read_text().splitlines()
    assert len(rows) == config["iterations"]
