"""run_method_grid: the start once per seed, each method's run once, finished runs read back on resume."""

import pytest

from torchrl_tmpo.experiments import ExperimentCheckpoint, run_method_grid


class _Recorder:
    """The three callbacks of an experiment, recording each call in order."""

    def __init__(self, fail_on=None):
        self.calls, self.fail_on = [], fail_on

    def prepare_seed(self, seed):
        self.calls.append(("prepare", seed))
        return {"weights": 100 * seed}

    def evaluate_start(self, seed, prepared):
        self.calls.append(("start", seed))
        return {"success": prepared["weights"], "curve": []}

    def train_and_evaluate(self, name, seed, prepared):
        self.calls.append((name, seed))
        if (name, seed) == self.fail_on:
            raise KeyboardInterrupt  # a kill inside this run
        return {"success": prepared["weights"] + len(name), "curve": [1.0, 2.0]}

    def callbacks(self):
        return {"prepare_seed": self.prepare_seed, "evaluate_start": self.evaluate_start,
                "train_and_evaluate": self.train_and_evaluate}


def test_runs_go_seed_by_seed_start_first_and_methods_in_order_with_their_seconds(tmp_path):
    recorder = _Recorder()
    runs = run_method_grid(ExperimentCheckpoint(tmp_path), [3, 4], ["tmpo", "reward_max"], **recorder.callbacks())
    assert recorder.calls == [("prepare", 3), ("start", 3), ("tmpo", 3), ("reward_max", 3),
                              ("prepare", 4), ("start", 4), ("tmpo", 4), ("reward_max", 4)]
    assert list(runs) == ["sft", "tmpo", "reward_max"]
    assert runs["sft"] == [{"success": 300, "curve": []}, {"success": 400, "curve": []}]  # no seconds for the start
    assert [run["success"] for run in runs["reward_max"]] == [310, 410]
    assert all(list(run) == ["success", "curve", "seconds"] and run["seconds"] >= 0
               for name in ("tmpo", "reward_max") for run in runs[name])
    stored = ExperimentCheckpoint(tmp_path, resume=True)
    assert stored.finished("tmpo/seed4") == runs["tmpo"][1] and stored.finished("sft/seed3") == runs["sft"][0]


def test_a_resumed_grid_reads_the_finished_runs_back_and_runs_only_the_rest(tmp_path):
    killed = _Recorder(fail_on=("reward_max", 4))
    with pytest.raises(KeyboardInterrupt):
        run_method_grid(ExperimentCheckpoint(tmp_path), [3, 4], ["tmpo", "reward_max"], **killed.callbacks())
    resumed = _Recorder()
    runs = run_method_grid(ExperimentCheckpoint(tmp_path, resume=True), [3, 4], ["tmpo", "reward_max"],
                           **resumed.callbacks())
    # prepare_seed runs every time (it caches through the checkpoint itself); nothing finished is recomputed.
    assert resumed.calls == [("prepare", 3), ("prepare", 4), ("reward_max", 4)]
    assert [r["success"] for r in runs["sft"]] == [300, 400]
    assert [r["success"] for r in runs["reward_max"]] == [310, 410]
    again = _Recorder()
    assert run_method_grid(ExperimentCheckpoint(tmp_path, resume=True), [3, 4], ["tmpo", "reward_max"],
                           **again.callbacks()) == runs
    assert again.calls == [("prepare", 3), ("prepare", 4)]


def test_the_start_is_recorded_under_its_name(tmp_path):
    recorder = _Recorder()
    runs = run_method_grid(ExperimentCheckpoint(tmp_path), [0], ["tmpo"], start_name="base", **recorder.callbacks())
    assert list(runs) == ["base", "tmpo"] and ExperimentCheckpoint(tmp_path, resume=True).finished("base/seed0")
