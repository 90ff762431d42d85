"""Checkpoints: atomic writes, weights-only loads, exact random states, run bookkeeping."""

import random
import subprocess
import sys

import numpy as np
import pytest
import torch
from torchrl.record.loggers.csv import CSVLogger

from torchrl_tmpo.experiments import ExperimentCheckpoint
from torchrl_tmpo.trainers import CheckpointError, load_checkpoint, random_state, save_checkpoint, set_random_state
from torchrl_tmpo.trainers import checkpoint as checkpoint_module

UNPICKLED = []


class _Payload:
    """An object whose unpickling would run code (appends to UNPICKLED)."""

    def __reduce__(self):
        return (UNPICKLED.append, ("ran",))


def test_round_trip_keeps_tensors_plain_data_and_generator_states_bitwise(tmp_path):
    generator = torch.Generator().manual_seed(3)
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(model.parameters())
    model(torch.randn(4, 3)).sum().backward()
    optimizer.step()
    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
             "curve": [{"reward": 0.5, "levels": [1, 2]}], "name": "tmpo", "none": None, "pair": (1, 2.0)}
    save_checkpoint(state, tmp_path / "a" / "run.pt")
    loaded = load_checkpoint(tmp_path / "a" / "run.pt")
    for key, value in model.state_dict().items():
        assert torch.equal(loaded["model"][key], value)
    assert torch.equal(loaded["generator"], generator.get_state())
    assert loaded["optimizer"]["state"][0]["step"] == optimizer.state_dict()["state"][0]["step"]
    assert loaded["curve"] == state["curve"] and loaded["name"] == "tmpo" and loaded["none"] is None
    assert tuple(loaded["pair"]) == (1, 2.0)
    restored = torch.Generator()
    restored.set_state(loaded["generator"])
    assert torch.equal(torch.rand(5, generator=restored), torch.rand(5, generator=generator))


def test_a_save_killed_midway_leaves_the_previous_checkpoint_and_no_temporary_file(tmp_path, monkeypatch):
    path = tmp_path / "run.pt"
    save_checkpoint({"iteration": 1}, path)

    def torch_save_that_dies(obj, file):
        file.write(b"half a checkpoint")
        raise KeyboardInterrupt  # what a kill during the write looks like to the writer

    monkeypatch.setattr(checkpoint_module.torch, "save", torch_save_that_dies)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint({"iteration": 2}, path)
    monkeypatch.undo()
    assert load_checkpoint(path)["iteration"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.pt"]


def test_loading_never_unpickles_arbitrary_objects(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"payload": _Payload()}, path)
    with pytest.raises(CheckpointError, match="evil.pt.*weights-only"):
        load_checkpoint(path)
    assert UNPICKLED == []


def test_truncated_and_missing_files_get_clear_errors(tmp_path):
    path = tmp_path / "run.pt"
    save_checkpoint({"weight": torch.ones(1000)}, path)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="run.pt"):
        load_checkpoint(path)
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        load_checkpoint(tmp_path / "nothing.pt")


def test_random_state_restores_torch_python_and_numpy_draws(tmp_path):
    torch.manual_seed(0), random.seed(0), np.random.seed(0)
    torch.rand(3), random.random(), np.random.rand(), np.random.randn()  # leave a cached gaussian around
    save_checkpoint({"random": random_state()}, tmp_path / "rng.pt")
    expected = (torch.rand(4), random.random(), np.random.rand(3), np.random.randn(2))
    torch.manual_seed(99), random.seed(99), np.random.seed(99)
    set_random_state(load_checkpoint(tmp_path / "rng.pt")["random"])
    drawn = (torch.rand(4), random.random(), np.random.rand(3), np.random.randn(2))
    assert torch.equal(drawn[0], expected[0]) and drawn[1] == expected[1]
    assert np.array_equal(drawn[2], expected[2]) and np.array_equal(drawn[3], expected[3])


@pytest.mark.parametrize(("every", "error"), [(0, ValueError), (-1, ValueError), (1.5, TypeError), (True, TypeError)])
def test_bad_checkpoint_interval_is_refused_by_name(tmp_path, every, error):
    # The checks module's convention: a wrong type is a TypeError, a value out of range a ValueError.
    with pytest.raises(error, match=f"every must be an integer.*got {every!r}"):
        ExperimentCheckpoint(tmp_path, every=every)


def test_experiment_checkpoint_saves_every_n_iterations_and_resumes_runs(tmp_path):
    checkpoint = ExperimentCheckpoint(tmp_path, every=3)
    saved = [checkpoint.save_progress("a", i, {"iteration": i}) for i in range(1, 8)]
    assert saved == [False, False, True, False, False, True, False]
    resumed = ExperimentCheckpoint(tmp_path, resume=True)
    assert resumed.resumed and resumed.progress("a")["iteration"] == 6 and resumed.progress("b") is None
    resumed.finish("a", {"reward": 1.0})
    again = ExperimentCheckpoint(tmp_path, resume=True)
    assert again.finished("a") == {"reward": 1.0} and again.progress("a") is None
    assert ExperimentCheckpoint(tmp_path).finished("a") is None  # without resume: a fresh start
    assert ExperimentCheckpoint(tmp_path / "empty", resume=True).resumed is False


def test_cache_computes_once_per_experiment(tmp_path):
    calls = []
    ExperimentCheckpoint(tmp_path).cache("sft", lambda: calls.append(1) or torch.ones(2))
    value = ExperimentCheckpoint(tmp_path, resume=True).cache("sft", lambda: calls.append(1) or torch.zeros(2))
    assert calls == [1] and torch.equal(value, torch.ones(2))


def test_random_state_of_a_run_is_restored_after_its_objects_are_rebuilt(tmp_path):
    checkpoint = ExperimentCheckpoint(tmp_path, every=1)
    torch.manual_seed(5)
    checkpoint.save_progress("run", 1, {})
    expected = torch.rand(3)
    resumed = ExperimentCheckpoint(tmp_path, resume=True)
    torch.nn.Linear(10, 10)  # rebuilding modules draws from the global generator
    resumed.restore_random_state("run")
    assert torch.equal(torch.rand(3), expected)


def test_csv_logger_position_is_cut_back_to_the_checkpoint(tmp_path):
    logger = CSVLogger(exp_name="exp", log_dir=str(tmp_path))
    checkpoint = ExperimentCheckpoint(tmp_path, every=2, logger=logger)
    for step in range(5):
        logger.log_scalar("run/reward", float(step), step=step)
        if step == 2:
            logger.log_scalar("other/loss", 1.0, step=step)
        checkpoint.save_progress("run", step + 1, {})  # saved after steps 1 and 3 (iterations 2 and 4)
    logger.log_scalar("late/metric", 1.0, step=9)  # logged after the last checkpoint, then a kill
    resumed_logger = CSVLogger(exp_name="exp", log_dir=str(tmp_path))
    ExperimentCheckpoint(tmp_path, resume=True, logger=resumed_logger)
    scalars = tmp_path / "exp" / "scalars"
    assert (scalars / "run" / "reward.csv").read_text().splitlines() == [f"{s},{float(s)}" for s in range(4)]
    assert (scalars / "other" / "loss.csv").read_text().splitlines() == ["2,1.0"]
    assert not (scalars / "late" / "metric.csv").exists()
    resumed_logger.log_scalar("run/reward", 4.0, step=4)
    assert (scalars / "run" / "reward.csv").read_text().splitlines()[-1] == "4,4.0"


def test_stop_after_saves_exits_like_a_kill_after_the_checkpoint_is_on_disk(tmp_path):
    code = (
        "import torch, sys\n"
        "from torchrl_tmpo.experiments import ExperimentCheckpoint\n"
        f"checkpoint = ExperimentCheckpoint({str(tmp_path)!r}, every=2, stop_after_saves=2)\n"
        "for i in range(1, 10):\n"
        "    checkpoint.save_progress('run', i, {'i': i})\n"
        "print('not reached')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 17 and "not reached" not in result.stdout
    assert ExperimentCheckpoint(tmp_path, resume=True).progress("run")["iteration"] == 4


def test_merge_adds_the_other_experiments_finished_runs_and_caches_and_keeps_its_own(tmp_path):
    first, second = ExperimentCheckpoint(tmp_path / "seed0"), ExperimentCheckpoint(tmp_path / "seed1")
    first.cache("sft/seed0", lambda: torch.zeros(2))
    first.finish("tmpo/seed0", {"success": 0.5})
    second.cache("sft/seed1", lambda: torch.ones(2))
    second.cache("shared", lambda: torch.full((2,), 7.0))
    first.cache("shared", lambda: torch.full((2,), 3.0))
    second.finish("tmpo/seed1", {"success": 0.7, "curve": [1.0, 2.0]})
    second.finish("tmpo/seed0", {"success": 0.5})  # the same result in both: not a conflict
    second.save_progress("reward_max/seed1", 10, {"weight": torch.ones(1)})  # unfinished: not merged

    merged = ExperimentCheckpoint(tmp_path / "merged")
    assert merged.merge(tmp_path / "seed0") == ["tmpo/seed0"]
    assert merged.merge(tmp_path / "seed1") == ["tmpo/seed1"]
    reloaded = ExperimentCheckpoint(tmp_path / "merged", resume=True)  # the merge was saved
    assert reloaded.finished("tmpo/seed1") == {"success": 0.7, "curve": [1.0, 2.0]}
    assert reloaded.finished("tmpo/seed0") == {"success": 0.5}
    assert reloaded.progress("reward_max/seed1") is None
    calls = []
    assert torch.equal(reloaded.cache("sft/seed1", lambda: calls.append(1)), torch.ones(2)) and not calls
    assert torch.equal(reloaded.cache("shared", lambda: calls.append(1)), torch.full((2,), 3.0))  # the first kept


def test_merge_refuses_a_run_finished_differently_in_both_and_a_folder_without_checkpoint(tmp_path):
    ExperimentCheckpoint(tmp_path / "a").finish("tmpo/seed0", {"success": 0.5, "weights": torch.zeros(2)})
    ExperimentCheckpoint(tmp_path / "b").finish("tmpo/seed0", {"success": 0.5, "weights": torch.ones(2)})
    merged = ExperimentCheckpoint(tmp_path / "a", resume=True)
    with pytest.raises(ValueError, match="run 'tmpo/seed0' is finished both here"):
        merged.merge(tmp_path / "b")
    assert torch.equal(ExperimentCheckpoint(tmp_path / "a", resume=True).finished("tmpo/seed0")["weights"],
                       torch.zeros(2))  # nothing was lost
    with pytest.raises(FileNotFoundError, match="holds no checkpoint.pt"):
        merged.merge(tmp_path / "nowhere")


def test_merge_from_argument_merges_each_folder_into_the_scripts_checkpoint(tmp_path):
    import argparse

    ExperimentCheckpoint(tmp_path / "seed0").finish("run/seed0", 1.0)
    ExperimentCheckpoint(tmp_path / "seed1").finish("run/seed1", 2.0)
    parser = argparse.ArgumentParser()
    ExperimentCheckpoint.add_arguments(parser)
    args = parser.parse_args(["--merge-from", str(tmp_path / "seed0"), str(tmp_path / "seed1")])
    checkpoint = ExperimentCheckpoint.from_args(args, tmp_path / "all")
    assert (checkpoint.finished("run/seed0"), checkpoint.finished("run/seed1")) == (1.0, 2.0)


def test_save_progress_builds_a_state_given_as_a_function_only_when_it_saves(tmp_path):
    checkpoint = ExperimentCheckpoint(tmp_path, every=3)
    built = []

    def state():
        built.append(len(built))
        return {"weight": torch.full((1,), float(len(built)))}

    saved = [checkpoint.save_progress("run", i, state) for i in range(1, 8)]
    assert saved == [False, False, True, False, False, True, False] and built == [0, 1]
    resumed = ExperimentCheckpoint(tmp_path, resume=True).progress("run")
    assert resumed["iteration"] == 6 and torch.equal(resumed["state"]["weight"], torch.full((1,), 2.0))
