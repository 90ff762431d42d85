"""Held-out MetaWorld tasks (ML10): the env layout per task type, the demonstrations, and a quick run of
examples/metaworld_ood.py (valid files, exact counts, loadable policies)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("metaworld")

from torchrl_tmpo.envs.metaworld_env import MetaWorldEnvFactory  # noqa: E402
from torchrl_tmpo.tasks.metaworld_ood import ML10_HELD_OUT_TASKS, ML10_TRAIN_TASKS, metaworld_held_out_tasks  # noqa: E402

from conftest import load_example  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_ml10_split_is_metaworlds_own():
    from metaworld.env_dict import ML10_V3  # what metaworld.ML10 builds its train / test classes from

    assert ML10_TRAIN_TASKS == tuple(ML10_V3["train"]) and ML10_HELD_OUT_TASKS == tuple(ML10_V3["test"])
    assert not set(ML10_TRAIN_TASKS) & set(ML10_HELD_OUT_TASKS)


def test_each_group_is_one_task_type_and_its_slots_share_the_reset_of_that_types_own_env():
    task = metaworld_held_out_tasks("ml10")
    env = task.make_env(2 * 5 * 2, group_size=2, held_out=True, max_steps=20)  # 10 groups: the 5 types twice
    seeds = torch.arange(10).repeat_interleave(2)
    observation = env.reset(TensorDict({env.group_seed_key: seeds}, [20]))["observation"]
    for group in range(10):
        name = ML10_HELD_OUT_TASKS[group % 5]
        assert task.task_of_group(group, held_out=True) == name
        assert torch.equal(observation[2 * group], observation[2 * group + 1])
        single = MetaWorldEnvFactory(name, max_episode_steps=20, terminate_on_success=True)()
        expected, _ = single.reset(seed=group)
        assert torch.equal(observation[2 * group], torch.as_tensor(expected, dtype=observation.dtype)), name
        single.close()
    env.close()
    with pytest.raises(ValueError, match="multiple of the 10 training task types"):
        task.make_env(2 * 4, group_size=2)
    with pytest.raises(ValueError, match="no Block-Left"):
        task.make_env(2 * 10, group_size=2, block_left=True)


def test_demonstrations_cover_every_training_type_with_expert_chunks():
    task = metaworld_held_out_tasks("ml10")
    data = task.demonstrations(1, horizon=4, seed=0)
    assert sorted(set(data["task"].tolist())) == list(range(len(ML10_TRAIN_TASKS)))
    assert data["x"].shape[1:] == (4, 4) and data["cond", "observation"].shape[1:] == (39,)
    assert data["x"].abs().max() <= 1.0
    # One episode per type (reset seed 0): its first chunk starts from that type's own reset observation.
    assert len(set(data["episode"].tolist())) == len(ML10_TRAIN_TASKS)
    starts = torch.cat([torch.tensor([True]), data["episode"][1:] != data["episode"][:-1]])
    for observation, index in zip(data["cond", "observation"][starts], data["task"][starts]):
        single = MetaWorldEnvFactory(ML10_TRAIN_TASKS[index], max_episode_steps=200, terminate_on_success=True)()
        expected, _ = single.reset(seed=0)
        assert torch.equal(observation, torch.as_tensor(expected, dtype=torch.float32))
        single.close()


def test_quick_run_writes_every_split_per_type_and_saves_loadable_policies(tmp_path):
    command = [sys.executable, str(ROOT / "examples" / "metaworld_ood.py"), "--quick", "--out", str(tmp_path),
               "--methods", "tmpo_recommended"]
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert list(metrics["methods"]) == ["sft", "tmpo_recommended"]
    assert metrics["held_out_tasks"] == list(ML10_HELD_OUT_TASKS)
    for summary in metrics["methods"].values():
        for split in ("train", "held_out"):
            assert len(summary[f"{split}_success"]["per_seed"]) == 1
            assert 0.0 <= summary[f"{split}_success"]["mean"] <= 1.0
        assert list(summary["held_out_success_per_task"]) == list(ML10_HELD_OUT_TASKS)
        assert list(summary["train_success_per_task"]) == list(ML10_TRAIN_TASKS)
    assert len(metrics["curves"]["tmpo_recommended"][0]) == 2  # --quick: 2 updates
    table = (tmp_path / "table.md").read_text().splitlines()
    assert len(table) == 2 + 2 and "drawer-open" in table[0]
    assert (tmp_path / "held_out_success.png").stat().st_size > 5000
    from torchrl_tmpo.trainers import load_policy

    assert sorted(p.name for p in (tmp_path / "policies").iterdir()) == ["sft_seed0", "tmpo_recommended_seed0"]
    policy = load_policy(tmp_path / "policies" / "tmpo_recommended_seed0")
    assert policy(TensorDict({"observation": torch.zeros(3, 39)}, [3]))["action"].shape == (3, 4, 4)


def test_the_expert_policy_module_leaves_the_observations_it_reads_unchanged():
    """MetaWorld's door-open expert writes into the observation array it reads; the TensorDict module
    (whose numpy view shares the tensor's memory on the CPU) must hand it a copy."""
    from torchrl_tmpo.envs.metaworld_env import metaworld_expert_policy

    env = MetaWorldEnvFactory("door-open-v3", max_episode_steps=20)()
    observation, _ = env.reset(seed=0)
    env.close()
    td = TensorDict({"observation": torch.as_tensor(observation).repeat(2, 1)}, [2])
    before = td["observation"].clone()
    metaworld_expert_policy("door-open-v3")(td)
    assert torch.equal(td["observation"], before) and td["action"].shape == (2, 4)


@pytest.mark.slow  # three quick runs, ~2 min
def test_a_killed_and_resumed_quick_run_ends_with_the_metrics_of_an_uninterrupted_run(tmp_path):
    def run(out: Path, *extra: str) -> subprocess.CompletedProcess:
        command = [sys.executable, str(ROOT / "examples" / "metaworld_ood.py"), "--quick", "--out", str(out),
                   "--methods", "reward_max", "--checkpoint-every", "1", *extra]
        return subprocess.run(command, capture_output=True, text=True, cwd=ROOT)

    whole = run(tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr[-3000:]
    # The first progress checkpoint is reward_max's first update: killed inside the RL run, with the SFT
    # weights cached and the SFT evaluation finished.
    killed = run(tmp_path / "killed", "--stop-after-checkpoints", "1")
    assert killed.returncode == 17, killed.stderr[-3000:]  # ExperimentCheckpoint's simulated kill
    assert not (tmp_path / "killed" / "metrics.json").exists()
    resumed = run(tmp_path / "killed", "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    expected = json.loads((tmp_path / "whole" / "metrics.json").read_text())["methods"]
    assert json.loads((tmp_path / "killed" / "metrics.json").read_text())["methods"] == expected


def test_the_default_run_collects_two_groups_of_every_type_from_two_workers_and_quick_runs_in_process():
    example = load_example("metaworld_ood.py")
    args = example.parse_args(["--device", "cpu"])
    assert (args.workers, args.groups, args.group_size) == (2, 20, 4)
    quick = example.parse_args(["--device", "cpu", "--quick"])
    assert (quick.workers, quick.groups, quick.group_size) == (1, len(ML10_TRAIN_TASKS), 2)
    assert example.parse_args(["--device", "cpu", "--workers", "1"]).workers == 1


def test_workers_that_do_not_split_every_type_evenly_are_refused_by_name(capsys):
    example = load_example("metaworld_ood.py")
    with pytest.raises(SystemExit):
        example.parse_args(["--device", "cpu", "--workers", "3"])
    assert "--workers (3)" in capsys.readouterr().err


def test_the_default_demonstration_count_is_the_tasks_and_an_explicit_count_wins():
    # 20 scripted episodes per training type: the count the reported ML10 runs used.
    example = load_example("metaworld_ood.py")
    assert metaworld_held_out_tasks("ml10").demonstrations_per_strategy == 20
    assert example.parse_args(["--device", "cpu"]).demos == 20
    assert example.parse_args(["--device", "cpu", "--demos", "5"]).demos == 5
