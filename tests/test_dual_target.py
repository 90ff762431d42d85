"""Dual-target placement tasks (Fetch and robosuite): shared resets, scripted controllers, blocking,
the reached goal, the reward, and examples/dual_target.py (quick runs and exact resume)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("gymnasium_robotics")

from torchrl_tmpo.tasks import (  # noqa: E402
    TARGET_LEFT,
    TARGET_NONE,
    TARGET_RIGHT,
    dual_target_fetch_env,
    dual_target_task,
    make_dual_target_fetch,
    reached_target,
    scripted_fetch_episode,
)
from torchrl_tmpo.tasks.dual_target.fetch import FETCH_BLOCK_START, FETCH_GOAL_OFFSETS  # noqa: E402

from conftest import argument_refusal, load_example  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KILLED_EXIT_CODE = 17  # ExperimentCheckpoint's simulated kill
HAS_ROBOSUITE = all(__import__("importlib").util.find_spec(name) for name in ("robosuite", "h5py"))
needs_robosuite = pytest.mark.skipif(not HAS_ROBOSUITE, reason="robosuite and h5py are not installed")
CONTROLLER_SEEDS = 20


def _goal(target: int, start=FETCH_BLOCK_START) -> np.ndarray:
    """The goal's (x, y), from the geometry constants (not from the env's own helpers)."""
    return np.asarray(start) + np.asarray(FETCH_GOAL_OFFSETS[target])


# ----------------------------------------------------------------------------------------- Fetch env
def test_fetch_slots_with_the_same_group_seed_start_bitwise_identical_and_match_a_single_env():
    env = dual_target_fetch_env(4)
    td = env.reset(TensorDict({env.group_seed_key: torch.tensor([5, 5, 6, 6])}, [4]))
    observation = td["observation"]
    single = make_dual_target_fetch()
    expected, _ = single.reset(seed=5)
    assert torch.equal(observation[0], observation[1])
    assert torch.equal(observation[2], observation[3])
    assert not torch.equal(observation[1], observation[2])
    assert torch.equal(observation[0], torch.from_numpy(expected))
    # The policy sees the robot and the block only: no goal and no reached-target entry.
    assert set(env.observation_spec.keys()) == {"observation", "success"}
    assert env.observation_spec["observation"].shape == (4, 25)
    env.close(), single.close()


def test_fetch_env_on_a_copy_of_the_cached_model_steps_bitwise_like_one_that_parses_its_xml(monkeypatch):
    import mujoco

    from torchrl_tmpo.tasks.dual_target import fetch as fetch_module

    def episode(env):
        observations = [env.reset(seed=7)[0]]
        actions = np.random.default_rng(0).uniform(-1.0, 1.0, size=(12, 4))
        observations += [env.step(action)[0] for action in actions]
        env.close()
        return np.stack(observations)

    cached_env, other_cached_env = make_dual_target_fetch(), make_dual_target_fetch()
    # Each env owns its model: a change to one copy reaches neither the other nor the cache.
    cached_env.unwrapped.model.opt.timestep *= 2.0
    assert other_cached_env.unwrapped.model.opt.timestep != cached_env.unwrapped.model.opt.timestep
    other_cached_env.close()
    cached_env.unwrapped.model.opt.timestep /= 2.0
    cached = episode(cached_env)
    monkeypatch.setattr(fetch_module, "_compiled_model", lambda path: mujoco.MjModel.from_xml_path(path))
    parsed = episode(make_dual_target_fetch())
    assert np.array_equal(cached, parsed) and not np.array_equal(cached[0], cached[-1])


@pytest.mark.parametrize("target", [TARGET_LEFT, TARGET_RIGHT])
def test_fetch_scripted_controller_places_the_block_on_each_goal_in_at_least_90_percent_of_20_seeds(target):
    env = make_dual_target_fetch(False, dual_target_task("fetch").max_steps)
    episodes = [scripted_fetch_episode(env, target, seed=seed) for seed in range(CONTROLLER_SEEDS)]
    env.close()
    placed = [e for e in episodes if e["success"]]
    assert len(placed) >= 0.9 * CONTROLLER_SEEDS
    for episode in placed:  # on the commanded goal, resting on the table (checked from the geometry)
        block = episode["next_observations"][-1][3:6]
        assert np.linalg.norm(block[:2] - _goal(target)) < 0.05
        assert episode["target"] == target
        assert episode["step_success"].sum() == 1 and episode["step_success"][-1]  # success ends the episode


def test_fetch_left_goal_is_closer_so_its_episodes_are_shorter():
    env = make_dual_target_fetch(False, 24)
    left = [scripted_fetch_episode(env, TARGET_LEFT, seed=s)["steps"] for s in range(5)]
    right = [scripted_fetch_episode(env, TARGET_RIGHT, seed=s)["steps"] for s in range(5)]
    env.close()
    assert np.linalg.norm(_goal(TARGET_LEFT) - FETCH_BLOCK_START) < np.linalg.norm(_goal(TARGET_RIGHT) - FETCH_BLOCK_START)
    assert max(left) < min(right)


def test_fetch_block_left_prevents_any_left_placement_but_not_the_right_one():
    env = make_dual_target_fetch(True, 40)
    left = [scripted_fetch_episode(env, TARGET_LEFT, seed=s) for s in range(5)]
    right = [scripted_fetch_episode(env, TARGET_RIGHT, seed=s) for s in range(5)]
    env.close()
    assert [e["success"] for e in left] == [False] * 5
    assert all(not e["step_success"].any() for e in left)
    assert sum(e["success"] for e in right) >= 4


def _drop_block_onto_left_goal(block_left: bool) -> tuple[bool, np.ndarray]:
    """Holds the block 10 cm above its resting height over the LEFT goal's centre, lets it fall and settle."""
    env = make_dual_target_fetch(block_left, 10)
    env.reset(seed=0)
    core = env.unwrapped
    qpos = core._utils.get_joint_qpos(core.model, core.data, "object0:joint").copy()
    qpos[:3] = [*_goal(TARGET_LEFT), core.height_offset + 0.1]
    core._utils.set_joint_qpos(core.model, core.data, "object0:joint", qpos)
    core._mujoco.mj_forward(core.model, core.data)
    success = False
    for _ in range(8):
        obs, _, terminated, _, info = env.step(np.array([0.0, 0.0, 0.0, 1.0]))
        success = success or bool(info["is_success"])
        if terminated:
            break
    env.close()
    return success, obs[3:6]


def test_fetch_obstacle_is_physical_a_block_dropped_on_the_left_goal_lands_on_it_and_does_not_count():
    free_success, free_block = _drop_block_onto_left_goal(block_left=False)
    blocked_success, block = _drop_block_onto_left_goal(block_left=True)
    assert free_success  # the positive control: the same drop succeeds without the obstacle
    assert free_block[2] < 0.43
    assert not blocked_success
    assert block[2] == pytest.approx(0.4 + 0.06 + 0.025, abs=0.005)  # resting on the 6 cm box


def _batch_from_episodes(episodes: list[dict], max_steps: int) -> TensorDict:
    """A collector-like batch [1 group, N] holding the episodes' recorded steps (for the task's readers)."""
    n, dim = len(episodes), episodes[0]["next_observations"].shape[-1]
    observation = torch.zeros(1, n, max_steps, dim, dtype=torch.float64)
    success = torch.zeros(1, n, max_steps, 1, dtype=torch.bool)
    valid = torch.zeros(1, n, max_steps, dtype=torch.bool)
    for i, episode in enumerate(episodes):
        steps = episode["steps"]
        observation[0, i, :steps] = torch.from_numpy(episode["next_observations"])
        success[0, i, :steps, 0] = torch.from_numpy(episode["step_success"])
        valid[0, i, :steps] = True
    return TensorDict({
        "steps": TensorDict({"observation": observation, "success": success, "valid": valid}, [1, n, max_steps]),
        "trajectories": TensorDict({"success": torch.tensor([[e["success"] for e in episodes]]).unsqueeze(-1)},
                                   [1, n]),
    }, [1])


def test_fetch_task_labels_the_reached_goal_and_scores_episodes_with_the_paper_reward():
    task = dual_target_task("fetch")
    env = make_dual_target_fetch(False, task.max_steps)
    commanded = [TARGET_LEFT, TARGET_RIGHT, TARGET_LEFT, TARGET_RIGHT]
    episodes = [scripted_fetch_episode(env, target, seed=10 + i) for i, target in enumerate(commanded)]
    failed_env = make_dual_target_fetch(True, task.max_steps)
    episodes.append(scripted_fetch_episode(failed_env, TARGET_LEFT, seed=0))  # blocked: fails
    env.close(), failed_env.close()
    batch = _batch_from_episodes(episodes, task.max_steps)
    labels, success = task.targets_and_success(batch)
    assert labels.tolist() == [*commanded, TARGET_NONE]
    assert success.tolist() == [True, True, True, True, False]
    # 0.9 * success + 0.1 * (1 - t_success / L), with t_success the episode's own step count.
    steps = batch["steps"].reshape(-1, task.max_steps)
    rewards = task.episode_reward()(torch.zeros(5, task.max_steps), steps["valid"], steps)
    expected = [0.9 + 0.1 * (1 - e["steps"] / task.max_steps) if e["success"] else 0.0 for e in episodes]
    torch.testing.assert_close(rewards.double(), torch.tensor(expected, dtype=torch.float64), rtol=0, atol=1e-6)
    paths, valid = task.effector_paths(batch)
    assert paths.shape == (5, task.max_steps, 2) and torch.equal(valid, steps["valid"])
    torch.testing.assert_close(paths[0, 0].double(), torch.from_numpy(episodes[0]["next_observations"][0][:2]))


def test_reached_target_names_the_bad_shapes():
    with pytest.raises(ValueError, match=r"\[N, L, 3\].*\(2, 4\)"):
        reached_target(torch.zeros(2, 4), torch.zeros(2, 4, dtype=torch.bool), torch.ones(2, 4, dtype=torch.bool))


def test_unknown_task_and_bad_controller_target_are_refused_with_the_known_values():
    with pytest.raises(ValueError, match="'mujoco'.*fetch.*robosuite"):
        dual_target_task("mujoco")
    env = make_dual_target_fetch()
    with pytest.raises(ValueError, match="TARGET_LEFT.*got 3"):
        scripted_fetch_episode(env, 3, seed=0)
    env.close()


@pytest.mark.parametrize("sim", ["fetch", "robosuite"])
def test_the_examples_take_each_tasks_execute_and_noise_level_unless_given(sim):
    import argparse

    from torchrl_tmpo.experiments import strategy_coverage as coverage

    def parse(*argv):
        parser = argparse.ArgumentParser()
        defaults = {"methods": [], "seeds": 1, "iterations": 1, "groups": 1, "group_size": 2, "demos": 1,
                    "eval_batches": 1}
        coverage.add_coverage_arguments(parser, methods=[], defaults=defaults, checkpoint_every=1)
        return coverage.resolve_coverage_arguments(parser, parser.parse_args(list(argv)), task, {})

    task = dual_target_task(sim)
    args = parse()
    assert (args.execute, args.noise_level, args.horizon) == (task.execute, task.noise_level, task.horizon)
    args = parse("--noise-level", "0.25", "--execute", "3")
    assert (args.execute, args.noise_level) == (3, 0.25)


def test_the_default_budgets_are_the_documented_ones_and_an_explicit_budget_wins():
    example = load_example("dual_target.py")
    fetch = example.parse_args(["--sim", "fetch", "--device", "cpu"])
    assert (fetch.iterations, fetch.groups, fetch.group_size) == (100, 8, 8)
    robosuite = example.parse_args(["--sim", "robosuite", "--device", "cpu"])  # sized to about 1 hour per seed
    assert (robosuite.iterations, robosuite.groups, robosuite.group_size) == (12, 4, 8)
    explicit = example.parse_args(["--sim", "robosuite", "--device", "cpu", "--iterations", "40"])
    assert explicit.iterations == 40


def test_the_demonstration_counts_are_the_tasks_own_and_an_explicit_count_wins():
    # robosuite: 60 per region, chosen on tuning seeds 101-103 (SFT ID success 0.80 on average, 0.71 with 30).
    assert (dual_target_task("fetch").demonstrations_per_strategy,
            dual_target_task("robosuite").demonstrations_per_strategy) == (100, 60)
    for name in ("dual_target.py", "sft_execution_sweep.py"):
        example = load_example(name)
        for sim in ("fetch", "robosuite"):
            args = example.parse_args(["--sim", sim, "--device", "cpu"])
            assert args.demos == dual_target_task(sim).demonstrations_per_strategy
        assert example.parse_args(["--sim", "robosuite", "--device", "cpu", "--demos", "7"]).demos == 7


@pytest.mark.parametrize("sim", ["fetch", "robosuite"])
def test_dual_target_collects_with_two_workers_by_default_and_in_process_for_quick_runs(sim):
    example = load_example("dual_target.py")
    assert example.parse_args(["--sim", sim, "--device", "cpu"]).workers == 2
    assert example.parse_args(["--sim", sim, "--device", "cpu", "--quick"]).workers == 1
    assert example.parse_args(["--sim", sim, "--device", "cpu", "--workers", "1"]).workers == 1


def test_fetch_demonstrations_hold_both_goals_in_equal_numbers_of_episodes():
    data = dual_target_task("fetch").demonstrations(3, horizon=8, seed=0)
    assert data["x"].shape[1:] == (8, 4) and data["cond", "observation"].shape[1:] == (25,)
    for target in (TARGET_LEFT, TARGET_RIGHT):
        assert len(set(data["episode"][data["target"] == target].tolist())) == 3
    # One sample per executed step of each episode, and each episode's last chunk is padded with zeros.
    env = make_dual_target_fetch(False, dual_target_task("fetch").max_steps)
    rng = np.random.default_rng(0)
    first = scripted_fetch_episode(env, TARGET_LEFT, seed=0, rng=rng, action_noise=0.1, goal_jitter=0.02)
    env.close()
    assert int((data["episode"] == 0).sum()) == first["steps"]
    torch.testing.assert_close(data["x"][0], torch.tensor(first["actions"][:8], dtype=torch.float32))


# ------------------------------------------------------------------------------------- robosuite env
def _robosuite_controller_successes(target: int, seeds: int, block_left: bool = False) -> list[dict]:
    from torchrl_tmpo.tasks import make_dual_target_robosuite, scripted_robosuite_episode

    env = make_dual_target_robosuite(block_left, dual_target_task("robosuite").max_steps)
    episodes = [scripted_robosuite_episode(env, target, seed=seed) for seed in range(seeds)]
    env.close()
    return episodes


def _check_robosuite_placements(episodes: list[dict], target: int) -> None:
    from torchrl_tmpo.tasks.dual_target.robosuite import ROBOSUITE_BLOCK_START, ROBOSUITE_GOAL_OFFSETS

    goal = np.asarray(ROBOSUITE_BLOCK_START) + np.asarray(ROBOSUITE_GOAL_OFFSETS[target])
    for episode in (e for e in episodes if e["success"]):
        assert np.linalg.norm(episode["next_observations"][-1][:2] - goal) < 0.05
        assert episode["target"] == target


@needs_robosuite
# Each region takes ~40 s on 2 cores: in make test-slow (make test builds and steps the robosuite env in
# tests/test_robosuite_env.py).
@pytest.mark.slow
@pytest.mark.parametrize("target", [TARGET_LEFT, TARGET_RIGHT])
def test_robosuite_scripted_controller_places_the_cube_on_each_region_fast_check(target):
    episodes = _robosuite_controller_successes(target, seeds=2)
    assert [e["success"] for e in episodes] == [True, True]
    _check_robosuite_placements(episodes, target)


@needs_robosuite
@pytest.mark.slow
@pytest.mark.parametrize("target", [TARGET_LEFT, TARGET_RIGHT])
def test_robosuite_scripted_controller_succeeds_in_at_least_90_percent_of_20_seeds(target):
    episodes = _robosuite_controller_successes(target, seeds=CONTROLLER_SEEDS)
    assert sum(e["success"] for e in episodes) >= 0.9 * CONTROLLER_SEEDS
    _check_robosuite_placements(episodes, target)


@needs_robosuite
def test_robosuite_observation_is_cube_effector_fingers_and_their_offset_read_off_the_simulator():
    from torchrl_tmpo.tasks import make_dual_target_robosuite

    env = make_dual_target_robosuite(max_episode_steps=5)
    lift = env._env.env.env  # the robosuite MujocoEnv under the wrappers
    td = env.reset(seed=1)
    for _ in range(2):  # at the reset and after a step that moves the arm
        observation = td["observation"].double().numpy()
        assert observation.shape == (dual_target_task("robosuite").observation_dim,) == (11,)
        cube = lift.sim.data.body_xpos[lift.cube_body_id]
        effector = lift.sim.data.site_xpos[lift.robots[0].eef_site_id["right"]]
        np.testing.assert_allclose(observation[0:3], cube, atol=1e-6)
        np.testing.assert_allclose(observation[3:6], effector, atol=1e-6)
        np.testing.assert_allclose(observation[8:11], cube - effector, atol=1e-6)
        td = env.step(td.set("action", torch.tensor([0.5, -0.5, 0.3, 0, 0, 0, -1.0])))["next"]
    env.close()


@needs_robosuite
def test_robosuite_block_left_prevents_the_left_placement_and_the_task_labels_and_scores_it():
    task = dual_target_task("robosuite")
    blocked = _robosuite_controller_successes(TARGET_LEFT, seeds=1, block_left=True)
    assert not blocked[0]["success"] and not blocked[0]["step_success"].any()
    free = _robosuite_controller_successes(TARGET_RIGHT, seeds=1)
    batch = _batch_from_episodes([*free, *blocked], task.max_steps)
    labels, success = task.targets_and_success(batch)
    assert labels.tolist() == [TARGET_RIGHT, TARGET_NONE] and success.tolist() == [True, False]
    steps = batch["steps"].reshape(-1, task.max_steps)
    rewards = task.episode_reward()(torch.zeros(2, task.max_steps), steps["valid"], steps)
    expected = torch.tensor([0.9 + 0.1 * (1 - free[0]["steps"] / task.max_steps), 0.0])
    torch.testing.assert_close(rewards, expected, rtol=0, atol=1e-6)


@needs_robosuite
@pytest.mark.slow
def test_robosuite_slots_of_a_group_share_their_reset():
    env = dual_target_task("robosuite").make_env(4, group_size=2, max_steps=5)
    td = env.reset(list_of_kwargs=[{"seed": s} for s in (3, 3, 4, 4)])
    observation = td["observation"]
    assert torch.equal(observation[0], observation[1]) and torch.equal(observation[2], observation[3])
    assert not torch.equal(observation[1], observation[2])
    env.close()


# ------------------------------------------------------------------------------------------ example
def _run_example(out: Path, *extra: str) -> subprocess.CompletedProcess:
    command = [sys.executable, str(ROOT / "examples" / "dual_target.py"), "--out", str(out), *extra]
    return subprocess.run(command, capture_output=True, text=True, cwd=ROOT)


def _check_metrics(out: Path, methods: list[str]) -> dict:
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics["methods"]) == ["sft", *methods]
    for summary in metrics["methods"].values():
        for key in ("id_success", "left_share", "right_share", "target_entropy", "block_left_success"):
            assert len(summary[key]["per_seed"]) == 1
            assert 0.0 <= summary[key]["mean"] <= 1.0
        total = summary["left_share"]["mean"] + summary["right_share"]["mean"]
        assert total == pytest.approx(1.0) or (total == 0.0 and summary["id_success"]["mean"] == 0.0)
    for name in ("paths.png", "target_choice.png", "training_curves.png"):
        assert (out / name).stat().st_size > 0
    return metrics


@pytest.mark.slow  # ~50 s; make test runs the Fetch quick run through examples/benchmark.py --quick
def test_fetch_quick_run_writes_valid_metrics_plots_and_logs(tmp_path):
    result = _run_example(tmp_path, "--sim", "fetch", "--quick")
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = _check_metrics(tmp_path, ["reward_max", "reward_max_kl", "tmpo", "tmpo_recommended"])
    assert metrics["config"]["sim"] == "fetch" and metrics["config"]["iterations"] == 3
    logged = {str(path.relative_to(tmp_path)) for path in tmp_path.glob("**/scalars/**/*.csv")}
    for method in ("reward_max", "reward_max_kl", "tmpo", "tmpo_recommended"):
        assert any(f"{method}/seed0/reward.csv" in path for path in logged), sorted(logged)
    # One saved policy per method and seed plus the SFT start; a loaded one has the saved weights and acts.
    from safetensors.torch import load_file
    from tensordict import TensorDict

    from torchrl_tmpo.trainers import load_policy

    policies = tmp_path / "policies"
    assert sorted(p.name for p in policies.iterdir()) == sorted(f"{m}_seed0" for m in metrics["methods"])
    policy = load_policy(policies / "tmpo_recommended_seed0")
    saved = load_file(policies / "tmpo_recommended_seed0" / "model.safetensors")
    assert all(torch.equal(saved[key], value) for key, value in policy.state_dict().items())
    assert saved.keys() == policy.state_dict().keys()
    net = policy.sampler.velocity_net  # the observation normalization fitted on the demonstrations came along
    assert not torch.equal(net.observation_scale, torch.ones_like(net.observation_scale))
    assert policy.saved_metadata["metrics"]["id_target_entropy"] == \
        metrics["methods"]["tmpo_recommended"]["target_entropy"]["per_seed"][0]
    td = policy(TensorDict({"observation": torch.zeros(3, 25)}, [3]))
    assert td["action"].shape == (3, 4, 4) and td["vla_action", "chunk"].shape == (3, 8, 4)


@pytest.mark.slow
def test_fetch_quick_run_with_two_collector_workers_trains_and_records_them(tmp_path):
    # The default Fetch run collects with 2 MultiSyncGroupedCollector workers; --quick with 1 group
    # per worker exercises that path end to end.
    result = _run_example(tmp_path, "--sim", "fetch", "--quick", "--workers", "2", "--methods", "tmpo_recommended")
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = _check_metrics(tmp_path, ["tmpo_recommended"])
    assert metrics["config"]["workers"] == 2
    assert len(json.loads((tmp_path / "metrics.json").read_text())["seconds_per_update"]["tmpo_recommended"]) == 1


def test_workers_that_do_not_divide_the_groups_are_refused_by_name(tmp_path, monkeypatch, capsys):
    error = argument_refusal("dual_target.py", ["--out", str(tmp_path), "--sim", "fetch", "--quick", "--workers", "3"],
                             monkeypatch, capsys)
    assert "--workers (3) must divide --groups (2)" in error


@needs_robosuite
@pytest.mark.slow  # 1-4 min on 2 cores (make test-slow)
def test_robosuite_quick_run_writes_valid_metrics_and_plots(tmp_path):
    result = _run_example(tmp_path, "--sim", "robosuite", "--quick", "--methods", "reward_max", "tmpo")
    assert result.returncode == 0, result.stderr[-3000:]
    _check_metrics(tmp_path, ["reward_max", "tmpo"])


def _without_run_specifics(value, key=None):
    if isinstance(value, dict):
        return {k: _without_run_specifics(v, k) for k, v in value.items() if k != "out" and "seconds" not in k}
    if isinstance(value, list):
        return [_without_run_specifics(v) for v in value]
    return value


@pytest.mark.slow
def test_fetch_killed_and_resumed_quick_run_ends_with_the_metrics_of_an_uninterrupted_run(tmp_path):
    config = ["--sim", "fetch", "--quick", "--iterations", "4", "--checkpoint-every", "2",
              "--methods", "reward_max", "tmpo"]
    uninterrupted = _run_example(tmp_path / "uninterrupted", *config)
    assert uninterrupted.returncode == 0, uninterrupted.stderr[-3000:]
    # Progress checkpoints: reward_max at updates 2 and 4, then tmpo at 2: killed inside tmpo, with the
    # cached SFT weights and a finished run to restore.
    killed = _run_example(tmp_path / "resumed", *config, "--stop-after-checkpoints", "3")
    assert killed.returncode == KILLED_EXIT_CODE, killed.stderr[-3000:]
    assert not (tmp_path / "resumed" / "metrics.json").exists()
    resumed = _run_example(tmp_path / "resumed", *config, "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    expected = json.loads((tmp_path / "uninterrupted" / "metrics.json").read_text())
    actual = json.loads((tmp_path / "resumed" / "metrics.json").read_text())
    assert _without_run_specifics(actual) == _without_run_specifics(expected)
    saved = {run: sorted(p.name for p in (tmp_path / run / "policies").iterdir())
             for run in ("uninterrupted", "resumed")}
    assert saved["resumed"] == saved["uninterrupted"] == ["reward_max_seed0", "sft_seed0", "tmpo_seed0"]


def test_fetch_shifted_scene_draws_wider_block_starts_that_the_scripted_controller_still_solves():
    """The scene OOD split: the block starts within 5 cm of its nominal start (2 cm in training), the same
    seed reproduces it, and the scripted controller still places the block (the shift is solvable)."""
    from torchrl_tmpo.tasks.dual_target.fetch import FETCH_SHIFTED_START_RANGE, FETCH_START_RANGE

    task = dual_target_task("fetch")
    offsets = {}
    for shifted, limit in ((False, FETCH_START_RANGE), (True, FETCH_SHIFTED_START_RANGE)):
        env = task.make_single_env(shifted=shifted)
        starts = np.stack([env.reset(seed=seed)[0][3:5] for seed in range(40)]) - np.asarray(FETCH_BLOCK_START)
        assert np.abs(starts).max() <= limit + 1e-6
        offsets[shifted] = np.abs(starts).max(-1)
        again, _ = env.reset(seed=7)
        assert np.array_equal(again[3:5] - np.asarray(FETCH_BLOCK_START), starts[7])
        env.close()
    assert (offsets[True] > FETCH_START_RANGE).mean() > 0.4  # most shifted starts lie outside the training square
    env = task.make_single_env(shifted=True)
    episodes = [scripted_fetch_episode(env, target, seed=seed) for seed in range(6) for target in (TARGET_LEFT, TARGET_RIGHT)]
    assert sum(episode["success"] for episode in episodes) >= 10, [episode["success"] for episode in episodes]
    env.close()
    with pytest.raises(ValueError, match="no shifted scene"):
        dual_target_task("robosuite").make_env(2, shifted=True)
