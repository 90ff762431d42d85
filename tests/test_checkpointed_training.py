"""train_with_checkpoints: a run killed after a checkpoint and resumed ends as an uninterrupted one."""

import random

import numpy as np
import pytest
import torch
from torchrl.record.loggers.csv import CSVLogger

from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.tasks import WallDetourEnv
from torchrl_tmpo.metrics import route_coverage
from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE
from torchrl_tmpo.experiments import ExperimentCheckpoint, method_loss, method_replay_buffer, train_with_checkpoints

ITERATIONS, GROUPS, GROUP_SIZE, MAX_STEPS = 5, 2, 2, 8
RUN = "tmpo/seed0"


class _Killed(Exception):
    """Stands for a kill: raised from inside the loop, after some checkpoints and before others."""


def _mean_x(rewards, mask, steps):
    """An episode reward that differs between the slots of a group (WallDetour's pays success only, rare
    for an untrained policy), so that every update moves the parameters."""
    return (steps.get("observation")[..., 0] * mask).sum(-1) / mask.sum(-1)


def _build(setting=None):
    """A small WallDetour setup (the example's structure), seeded so that every build is the same."""
    torch.manual_seed(0), random.seed(0), np.random.seed(0)
    net = ChunkVelocity(4, 2, observation_dim=2, hidden=16, num_blocks=1)
    # No generator of its own: the action noise comes from torch's global generator, so that the run
    # resumes exactly only if the global random state is restored too.
    policy = ActionChunkPolicy(FlowSampler(net, FlowSDE(0.5), event_shape=(4, 2), num_steps=2), execute_horizon=2)
    loss = method_loss(setting or {"loss": "tmpo", "beta": 1.0, "standardize": True, "kl_to_ref_coeff": 0.1}, policy,
                       script_keys=["replay"])
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    collector = GroupedCollector(WallDetourEnv(GROUPS * GROUP_SIZE, max_steps=MAX_STEPS), policy, groups_per_batch=GROUPS,
                                 group_size=GROUP_SIZE, max_steps=MAX_STEPS, total_groups=ITERATIONS * GROUPS, seed=17,
                                 record_keys=["observation", "success", "route"], episode_reward=_mean_x)
    return loss, optimizer, collector


def _metrics(kill_at=None):
    updates = []

    def batch_metrics(batch, losses):
        if len(updates) == kill_at:
            raise _Killed
        updates.append(None)
        coverage = route_coverage(batch["trajectories", "route"], batch["trajectories", "success"])
        return {"reward": batch["trajectories", "episode_reward"].float().mean().item(),
                "left_mass": coverage["route_mass"][0], "loss": losses["loss"].item()}

    return batch_metrics


def _train(folder, *, resume=False, kill_at=None, every=2, setting=None):
    logger = CSVLogger(exp_name="exp", log_dir=str(folder))
    checkpoint = ExperimentCheckpoint(folder, resume=resume, every=every, logger=logger)
    loss, optimizer, collector = _build(setting)
    replay_buffer = None if setting is None else method_replay_buffer(setting, seed=3)
    curve = train_with_checkpoints(RUN, loss, optimizer, collector, iterations=ITERATIONS, checkpoint=checkpoint,
                                   batch_metrics=_metrics(kill_at), logger=logger, replay_buffer=replay_buffer)
    return curve, loss, checkpoint


def _csv_logs(folder):
    return {path.relative_to(folder).as_posix(): path.read_text() for path in folder.glob("**/scalars/**/*.csv")}


def test_a_run_killed_after_a_checkpoint_and_resumed_ends_with_the_parameters_curve_and_logs_of_one_run(tmp_path):
    curve, loss, _ = _train(tmp_path / "uninterrupted")
    assert len(curve) == ITERATIONS and list(curve[0]) == ["reward", "left_mass", "loss"]
    # Saves after updates 2 and 4 (every=2); killed during update 4 (0-based 3): resumes from update 2.
    with pytest.raises(_Killed):
        _train(tmp_path / "resumed", kill_at=3)
    saved = ExperimentCheckpoint(tmp_path / "resumed", resume=True).progress(RUN)
    assert saved["iteration"] == 2 and set(saved["state"]) == {"loss", "optimizer", "collector", "curve"}
    assert saved["state"]["curve"] == curve[:2]
    resumed_curve, resumed_loss, checkpoint = _train(tmp_path / "resumed", resume=True)
    assert checkpoint.resumed and resumed_curve == curve
    expected, actual = loss.state_dict(), resumed_loss.state_dict()
    assert expected.keys() == actual.keys()
    assert all(torch.equal(expected[key], actual[key]) for key in expected), "parameters differ"
    logs = _csv_logs(tmp_path / "uninterrupted")
    assert sorted(logs) == [f"exp/scalars/{RUN}/{key}.csv" for key in ("left_mass", "loss", "reward")]
    assert _csv_logs(tmp_path / "resumed") == logs  # every row once, none of the killed run's extra ones


def test_the_curve_is_logged_per_update_and_the_progress_postfix_gets_each_row_and_its_seconds(tmp_path):
    shown = []
    logger = CSVLogger(exp_name="exp", log_dir=str(tmp_path))
    loss, optimizer, collector = _build()
    curve = train_with_checkpoints(
        RUN, loss, optimizer, collector, iterations=ITERATIONS, num_epochs=2,
        checkpoint=ExperimentCheckpoint(tmp_path, every=ITERATIONS), logger=logger, description="tmpo seed 0",
        batch_metrics=lambda batch, losses: {"loss": losses["loss"].item()},
        progress_postfix=lambda row, seconds: shown.append((row, seconds)) or {"loss": f"{row['loss']:.2f}"})
    assert [row for row, _ in shown] == curve and all(seconds > 0 for _, seconds in shown)
    rows = (tmp_path / "exp" / "scalars" / RUN / "loss.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in rows] == [str(step) for step in range(ITERATIONS)]
    assert ExperimentCheckpoint(tmp_path, resume=True).progress(RUN)["iteration"] == ITERATIONS


def test_a_run_with_replay_resumes_with_the_buffer_it_had(tmp_path):
    """The replayed groups are part of the run's state: a resumed run replays the groups the killed one stored."""
    setting = {"loss": "trajectory_balance", "beta": 1.0, "replay": {"capacity": 4, "groups": 2}}
    curve, loss, _ = _train(tmp_path / "uninterrupted", setting=setting)
    with pytest.raises(_Killed):
        _train(tmp_path / "resumed", kill_at=3, setting=setting)
    saved = ExperimentCheckpoint(tmp_path / "resumed", resume=True).progress(RUN)
    assert set(saved["state"]) == {"loss", "optimizer", "collector", "curve", "replay_buffer"}
    resumed_curve, resumed_loss, _ = _train(tmp_path / "resumed", resume=True, setting=setting)
    assert resumed_curve == curve
    expected, actual = loss.state_dict(), resumed_loss.state_dict()
    assert all(torch.equal(expected[key], actual[key]) for key in expected), "parameters differ"
    # Without the buffer's state the resumed run would replay nothing at update 3: another curve.
    fresh_curve, _, _ = _train(tmp_path / "no_replay", setting={**setting, "replay": None})
    assert fresh_curve[2:] != curve[2:]
