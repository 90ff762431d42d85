"""A standard TorchRL agent (ProbabilisticActor) in GroupedCollector and both losses, without glue.

The README's "existing TorchRL agent" quickstart is executed from README.md itself, so it cannot drift.
The last section runs ``examples/torchrl_agent.py`` once (quick): a custom ``--settings`` method, the
per-seed metrics, the saved policies (loaded, they act on raw observations as the trained actor behind
the env's ObservationNorm), and the refusal of bad settings.
"""

import argparse
import copy
import functools
import json
import math
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import distributions as D
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal

import torchrl_tmpo.collectors
from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.data import LOG_PROB_REDUCTION_CODES, independent_groups
from torchrl_tmpo.envs import GymnasiumGroupEnv
from torchrl_tmpo.modules import DistributionActor

from conftest import argument_refusal, load_example

README = Path(__file__).resolve().parents[1] / "README.md"
QUICKSTART_HEADING = "## Quickstart: an existing TorchRL agent"
GROUPS, SLOTS, STEPS = 8, 4, 10
EVALUATION_SEED = 10_000  # evaluation starts: disjoint from the training seeds (0, 1, ...)


def _pendulum(num_envs=GROUPS * SLOTS):
    return GymnasiumGroupEnv(functools.partial(gymnasium.make, "Pendulum-v1"), num_envs)


def _actor(distribution_class=TanhNormal, seed=0, hidden=(32, 32), action_dim=1):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(MLP(in_features=3, out_features=2 * action_dim, num_cells=list(hidden)),
                              NormalParamExtractor())
    return ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                              distribution_class=distribution_class, return_log_prob=True)


def _deterministic_return(actor, starts=16):
    """Mean return of the actor's mode from fixed evaluation starts (the same for every call).

    Deterministic: a group's two slots are identical, so the batch holds ``starts`` distinct episodes.
    """
    collector = GroupedCollector(_pendulum(2 * starts), actor, groups_per_batch=starts, group_size=2, max_steps=STEPS,
                                 total_groups=starts, seed=EVALUATION_SEED, exploration_type=ExplorationType.DETERMINISTIC)
    return next(iter(collector))["trajectories", "episode_reward"].mean().item()


def _readme_quickstart() -> str:
    text = README.read_text()
    section = text.split(QUICKSTART_HEADING, 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match, f"no python block under {QUICKSTART_HEADING!r} in README.md"
    return match.group(1)


def _user_code_lines(code: str) -> list[str]:
    """Lines of a snippet other than imports, comments and blank lines."""
    return [line for line in code.splitlines()
            if line.strip() and not line.lstrip().startswith(("#", "import ", "from "))]


# ----------------------------------------------------------------------------- the README quickstart


def test_readme_quickstart_trains_a_probabilistic_actor(monkeypatch, capsys):
    code = _readme_quickstart()
    assert len(_user_code_lines(code)) <= 15
    untrained = []

    class RecordingCollector(GroupedCollector):  # keeps the actor as it was before training
        def __init__(self, env, policy, **kwargs):
            untrained.append(copy.deepcopy(policy))
            super().__init__(env, policy, **kwargs)

    monkeypatch.setattr(torchrl_tmpo.collectors, "GroupedCollector", RecordingCollector)
    torch.manual_seed(0)
    namespace = {}
    exec(compile(code, str(README), "exec"), namespace)
    assert "mean return of the last batch" in capsys.readouterr().out
    trained = namespace["actor"]
    assert isinstance(trained, ProbabilisticActor) and len(untrained) == 1
    before, after = _deterministic_return(untrained[0]), _deterministic_return(trained)
    assert after > before + 2.0, (before, after)


# ----------------------------------------------------------------------------- both losses train, no glue


@pytest.mark.parametrize("make_loss, loss_key, distribution_class", [
    (TrajectoryMatchingLoss, "loss_tm", IndependentNormal),
    (FlowGRPOLoss, "loss_objective", TanhNormal),
    (FlowGRPOLoss, "loss_objective", IndependentNormal),
], ids=["tm-independent_normal", "grpo-tanh_normal", "grpo-independent_normal"])
def test_both_losses_train_a_probabilistic_actor(make_loss, loss_key, distribution_class):
    actor = _actor(distribution_class)
    before = _deterministic_return(actor)
    # The user's code: the actor above, then these lines.
    loss_fn = make_loss(DistributionActor(actor))
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=1e-2)
    collector = GroupedCollector(_pendulum(), actor, groups_per_batch=GROUPS, group_size=SLOTS, max_steps=STEPS,
                                 total_groups=GROUPS * 10)
    for batch in collector:
        for _ in range(4):
            loss = loss_fn(batch)
            optimizer.zero_grad()
            loss[loss_key].backward()
            optimizer.step()
    after = _deterministic_return(actor)
    assert after > before + 2.0, (before, after)


# ----------------------------------------------------------------------------- the collected layout


def test_a_probabilistic_actor_is_collected_one_action_per_query():
    actor = _actor(D.Normal, hidden=(8,))
    collector = GroupedCollector(_pendulum(8), actor, groups_per_batch=2, group_size=4, max_steps=5, total_groups=2)
    assert isinstance(collector.chunk_policy, DistributionActor) and collector.chunk_policy.actor is actor
    batch = next(iter(collector))
    transitions = batch["transitions"]
    assert transitions.batch_size == (2, 4 * 5)  # U = K trajectories x T = 5 one-action queries
    assert batch["trajectories", "num_queries"].tolist() == [[5] * 4] * 2
    # The recorded log-density is the actor's own (a plain Normal: summed over the action dim).
    own = actor.get_dist(transitions.select("observation").clone()).log_prob(transitions["action"]).sum(-1)
    torch.testing.assert_close(transitions["log_prob"], own)
    assert (transitions["log_prob_reduction"] == LOG_PROB_REDUCTION_CODES["sum"]).all()
    torch.testing.assert_close(batch["trajectories", "path_weight"], torch.full((2, 4, 5), 1 / 5))


def test_the_recorded_action_is_the_executed_one():
    actor = _actor(TanhNormal, hidden=(8,))
    batch = next(iter(GroupedCollector(_pendulum(8), actor, groups_per_batch=2, group_size=4, max_steps=1, total_groups=2)))
    observation, action = batch["transitions", "observation"].double(), batch["transitions", "action"].double()
    # Pendulum-v1's reward of one step: -(theta^2 + 0.1 theta_dot^2 + 0.001 u^2), theta from the observation.
    theta = torch.atan2(observation[..., 1], observation[..., 0])
    cost = theta**2 + 0.1 * observation[..., 2] ** 2 + 0.001 * action[..., 0].clamp(-2, 2) ** 2
    torch.testing.assert_close(batch["trajectories", "episode_reward"].double(), -cost, rtol=1e-5, atol=1e-5)


def test_path_weights_are_length_normalized_by_default_and_exact_on_request():
    actor = _actor(hidden=(8,))
    batches = {score: next(iter(GroupedCollector(_pendulum(8), actor, groups_per_batch=2, group_size=4, max_steps=6,
                                                 total_groups=2, trajectory_score=score)))
               for score in ("length_normalized", "exact")}
    torch.testing.assert_close(batches["length_normalized"]["trajectories", "path_weight"], torch.full((2, 4, 6), 1 / 6))
    torch.testing.assert_close(batches["exact"]["trajectories", "path_weight"], torch.ones(2, 4, 6))
    with pytest.raises(ValueError, match=r"trajectory_score must be one of \('length_normalized', 'exact'\), got 'sum'"):
        GroupedCollector(_pendulum(8), actor, groups_per_batch=2, group_size=4, max_steps=6, trajectory_score="sum")


def test_a_policy_that_is_neither_a_chunk_policy_nor_stochastic_is_refused():
    with pytest.raises(TypeError, match=r"ActionChunkPolicy or a single-step TorchRL stochastic policy.*Linear"):
        GroupedCollector(_pendulum(4), torch.nn.Linear(3, 1), groups_per_batch=2, group_size=2, max_steps=3)


def test_on_policy_flow_grpo_ratio_is_one_and_a_step_changes_it():
    actor = _actor(hidden=(16,))
    policy = DistributionActor(actor)
    batch = next(iter(GroupedCollector(_pendulum(8), actor, groups_per_batch=2, group_size=4, max_steps=5, total_groups=2)))
    loss_fn = FlowGRPOLoss(policy)
    out = loss_fn(batch)
    torch.testing.assert_close(out["ratio_mean"], torch.tensor(1.0))
    out["loss_objective"].backward()
    torch.optim.SGD(loss_fn.parameters(), lr=0.5).step()
    assert (loss_fn(batch)["ratio_mean"] - 1).abs() > 1e-4


# ----------------------------------------------------------------------------- TorchRL's keys and modes


def _torchrl_groups(actor, num_groups=3, group_size=4, steps=2, seed=0):
    """A trajectory-group batch built from TorchRL's own actor output (``action_log_prob``, no ``log_prob``)."""
    generator = torch.Generator().manual_seed(seed)
    observation = torch.randn(num_groups, 1, steps, 3, generator=generator).expand(num_groups, group_size, steps, 3)
    with torch.no_grad():
        td = actor(TensorDict({"observation": observation.clone()}, [num_groups, group_size, steps]))
    transitions = td.select("observation", "action", "action_log_prob")
    return independent_groups(transitions, torch.randn(num_groups, group_size, generator=generator))


@pytest.mark.parametrize("name", ["action_log_prob", "sample_log_prob"])
def test_the_losses_read_torchrls_recorded_log_prob_without_set_keys(name):
    actor = _actor(IndependentNormal, hidden=(16,))
    td = _torchrl_groups(actor)
    if name == "sample_log_prob":
        td["transitions"].rename_key_("action_log_prob", "sample_log_prob")
    policy = DistributionActor(actor)
    out = FlowGRPOLoss(policy)(td)
    torch.testing.assert_close(out["ratio_mean"], torch.tensor(1.0))  # read, and equal to the recomputed density
    reference = DistributionActor(copy.deepcopy(actor))
    anchored = TrajectoryMatchingLoss(policy, target="anchored", reference_actor=reference)(td)
    # On-policy, reference = actor: p is uniform and q the paper's target, so KL(q || p) = log K - H(q).
    group_size = td["trajectories", "episode_reward"].shape[-1]
    torch.testing.assert_close(anchored["loss_tm"], torch.log(torch.tensor(float(group_size))) - anchored["target_entropy"])


def test_the_configured_key_wins_over_torchrls():
    actor = _actor(IndependentNormal, hidden=(16,))
    td = _torchrl_groups(actor)
    td["transitions", "log_prob"] = td["transitions", "action_log_prob"] - 0.3  # a different recorded density
    out = FlowGRPOLoss(DistributionActor(actor), clip_epsilon=10.0)(td)
    torch.testing.assert_close(out["ratio_mean"], torch.tensor(0.3).exp())


def test_torchrls_joint_log_prob_is_refused_for_the_mean_reduction():
    actor = _actor(IndependentNormal, hidden=(16,))
    td = _torchrl_groups(actor)
    with pytest.raises(ValueError, match=r"score_reduction='mean'.*TorchRL's 'action_log_prob'.*joint log-density"):
        FlowGRPOLoss(DistributionActor(actor), score_reduction="mean")(td)


def test_a_plain_normals_per_dimension_torchrl_log_prob_is_named():
    actor = _actor(D.Normal, hidden=(16,), action_dim=2)
    td = _torchrl_groups(actor)
    with pytest.raises(ValueError, match=r"'action_log_prob' inside 'transitions' has shape \(3, 8, 2\).*"
                                         r"plain Normal.*IndependentNormal.*DistributionActor"):
        FlowGRPOLoss(DistributionActor(actor))(td)


def test_a_batch_without_any_recorded_log_prob_names_every_key_looked_for():
    actor = _actor(IndependentNormal, hidden=(16,))
    td = _torchrl_groups(actor)
    td["transitions"] = td["transitions"].exclude("action_log_prob")
    with pytest.raises(KeyError, match=r"at 'log_prob' inside 'transitions' \(or TorchRL's 'action_log_prob' / "
                                       r"'sample_log_prob'\), whose entries are: action, observation"):
        FlowGRPOLoss(DistributionActor(actor))(td)


def _identical_trajectory_warnings(record):
    return [w for w in record if issubclass(w.category, UserWarning) and "identical" in str(w.message)]


@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss], ids=["tm", "grpo"])
def test_a_deterministic_collection_warns_and_a_random_one_does_not(make_loss):
    actor = _actor(hidden=(16,))
    losses = {}
    for exploration in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        batch = next(iter(GroupedCollector(_pendulum(8), actor, groups_per_batch=2, group_size=4, max_steps=5,
                                           total_groups=2, exploration_type=exploration)))
        loss_fn = make_loss(DistributionActor(actor))
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            out = loss_fn(batch)
        losses[exploration] = (_identical_trajectory_warnings(record), out)
    found, out = losses[ExplorationType.DETERMINISTIC]
    assert len(found) == 1 and "ExplorationType.RANDOM" in str(found[0].message)
    assert out[next(key for key in out.keys() if key.startswith("loss_"))].item() == 0.0
    assert losses[ExplorationType.RANDOM][0] == []


# ----------------------------------------------------------------------------- the example: settings, policies


EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "torchrl_agent.py"
CUSTOM = {"loss": "reward_max", "kl_to_ref_coeff": 0.1, "epochs": 1, "minibatches": 2,
          "replay": {"capacity": 8, "groups": 2}}


def _example(out, *extra):
    command = [sys.executable, str(EXAMPLE), "--out", str(out), *extra]
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run(command, capture_output=True, text=True, env=environment)


# The tests that read this one run are kept on one worker (make test: --dist loadgroup): it runs once.
EXAMPLE_RUN_GROUP = pytest.mark.xdist_group("torchrl_agent_example_run")


@pytest.fixture(scope="module")
def example_run(tmp_path_factory):
    """One quick run of the example: a built-in loss and a custom setting (KL term, own epochs, replay)."""
    out = tmp_path_factory.mktemp("torchrl_agent")
    result = _example(out, "--quick", "--iterations", "2", "--losses", "flow_grpo", "custom",
                      "--settings", json.dumps({"custom": CUSTOM}))
    assert result.returncode == 0, result.stderr[-3000:]
    return out, json.loads((out / "metrics.json").read_text())


@EXAMPLE_RUN_GROUP
def test_a_custom_setting_runs_and_is_reported_per_seed(example_run):
    _, metrics = example_run
    losses = metrics["losses"]
    assert list(losses) == ["flow_grpo", "custom"]
    assert losses["custom"]["setting"] == CUSTOM and losses["flow_grpo"]["setting"] == {"loss": "reward_max"}
    for summary in losses.values():
        per_seed = summary["per_seed"]
        assert sorted(per_seed) == ["kl_to_start", "policy_entropy", "seconds_per_iteration", "stochastic_return_after"]
        assert all(len(values) == 1 for values in per_seed.values())
        assert per_seed["stochastic_return_after"] == summary["stochastic"]["after"]["per_seed"]
        assert summary["return_after"] == summary["stochastic"]["after"]
        assert per_seed["kl_to_start"][0] > 0 and math.isfinite(per_seed["policy_entropy"][0])
    start = metrics["pretrained"]
    assert start["per_seed"]["kl_to_start"] == [0.0] and start["kl_to_start"]["mean"] == 0.0
    assert start["per_seed"]["stochastic_return"] == losses["custom"]["stochastic"]["before"]["per_seed"]
    assert start["return_after"] == start["stochastic"] and start["policy_entropy"]["per_seed"][0] > 0
    assert metrics["config"]["settings"] == {"custom": CUSTOM}


@EXAMPLE_RUN_GROUP
def test_the_policies_folder_holds_every_loss_and_the_pretrained_policy_per_seed(example_run):
    out, metrics = example_run
    folders = sorted(path.name for path in (out / "policies").iterdir())
    assert folders == sorted(f"{name}_seed{seed}" for name in [*metrics["losses"], "pretrained"]
                             for seed in metrics["seeds"])
    document = json.loads((out / "policies" / "custom_seed0" / "policy.json").read_text())
    assert document["builder"] == "torchrl_tmpo.modules:tanh_normal_mlp_actor"
    assert sorted(document["metadata"]) == ["method", "metrics", "seed", "setting"]
    assert document["metadata"]["setting"] == CUSTOM and document["metadata"]["seed"] == 0
    metrics_saved = document["metadata"]["metrics"]
    assert metrics_saved["kl_to_start"] == metrics["losses"]["custom"]["kl_to_start"]["per_seed"][0]


@pytest.mark.parametrize("run, record", [("pretrained_seed0", "pretrain/seed0"), ("custom_seed0", "custom/seed0")])
@EXAMPLE_RUN_GROUP
def test_a_loaded_policy_acts_on_raw_observations_as_the_trained_actor_behind_the_env(example_run, run, record):
    from safetensors.torch import load_file
    from torchrl.envs import ObservationNorm

    from torchrl_tmpo.modules import tanh_normal_mlp_actor
    from torchrl_tmpo.trainers import load_checkpoint, load_policy

    out, _ = example_run
    loaded = load_policy(out / "policies" / run)
    saved = load_file(out / "policies" / run / "model.safetensors")
    assert loaded.state_dict().keys() == saved.keys()
    assert all(torch.equal(loaded.state_dict()[key], saved[key]) for key in saved)
    # The in-process actor: the checkpoint's weights, behind the env's ObservationNorm.
    state = load_checkpoint(out / "checkpoint.pt")
    stats = state["cache"]["pretrain/seed0"]["observation_stats"]
    weights = state["cache"][record]["actor"] if record.startswith("pretrain/") else state["finished"][record]["actor"]
    actor = tanh_normal_mlp_actor(17, 6)
    actor.load_state_dict(weights)
    raw = torch.as_tensor(gymnasium.make("HalfCheetah-v5").observation_space.sample(), dtype=torch.float32)
    raw = raw + torch.randn(32, 17, generator=torch.Generator().manual_seed(0))  # a fixed batch of raw observations
    norm = ObservationNorm(loc=stats["loc"], scale=stats["scale"], in_keys=["observation"], standard_normal=True)
    normalized = norm(TensorDict({"observation": raw.clone()}, [32]))["observation"]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        mode = loaded(TensorDict({"observation": raw}, [32]))["action"]
        expected = actor(TensorDict({"observation": normalized}, [32]))["action"]
    assert torch.equal(mode, expected)
    assert mode.shape == (32, 6) and bool(torch.isfinite(mode).all()) and bool((mode.abs() <= 1).all())
    with set_exploration_type(ExplorationType.RANDOM):
        sample = loaded(TensorDict({"observation": raw}, [32]))["action"]
    assert sample.shape == (32, 6) and bool((sample.abs() <= 1).all())


def test_an_unknown_setting_key_is_refused_naming_it_before_anything_runs(tmp_path, monkeypatch, capsys):
    settings = {"typo": {"loss": "reward_max", "kl_to_ref_coef": 1.0}}
    error = argument_refusal("torchrl_agent.py", ["--out", str(tmp_path), "--quick", "--settings", json.dumps(settings)],
                             monkeypatch, capsys)
    assert "setting 'typo': unknown setting key 'kl_to_ref_coef'" in error, error
    assert not list(tmp_path.iterdir())  # refused before anything was written


def _example_module():
    return load_example(EXAMPLE.name)


@pytest.mark.parametrize("settings, losses, message", [
    ({"ppo2": {"loss": "ppo", "beta": 1.0}}, None, r"setting 'ppo2': key 'beta' does not apply to loss 'ppo'"),
    ({"fast": {"loss": "reward_max", "epochs": 0}}, None, r"setting 'fast': 'epochs' must be an integer >= 1, got 0"),
    ({"slow": {"loss": "reward_max", "epochs": 2, "num_epochs": 2}}, None, r"both 'epochs' and 'num_epochs'"),
    ({"r": {"loss": "tmpo_recommended", "replay": {"size": 8}}}, None, r"setting 'r': setting key 'replay' must be"),
    ({"ppo": {"loss": "ppo"}}, None, r"--settings name 'ppo' is taken"),
    ({"odd": {"loss": "sgd"}}, None, r"setting 'odd': unknown loss 'sgd'.*'loss': 'ppo'"),
    ({"tm": {"loss": "tmpo", "beta": 1.0}}, None, r"setting 'tm': loss 'tmpo' needs setting key\(s\) \['standardize'\]"),
    (None, ["flow_grpo", "nope"], r"--losses: unknown loss 'nope'"),
], ids=["ppo-key", "bad-epochs", "both-epochs", "bad-replay", "taken-name", "unknown-loss", "missing-key",
        "unknown-name"])
def test_bad_settings_and_names_are_refused_naming_the_key(settings, losses, message):
    example = _example_module()
    args = argparse.Namespace(losses=losses, beta=0.1, kl_budget=0.03, trust_region=0.01, kl_coeff=0.04)
    with pytest.raises((ValueError, TypeError), match=message):
        example.resolve_settings(args, None if settings is None else json.dumps(settings))


def test_settings_resolve_to_the_named_losses_and_the_custom_ones():
    example = _example_module()
    args = argparse.Namespace(losses=None, beta=0.1, kl_budget=0.03, trust_region=0.01, kl_coeff=0.5)
    assert list(example.resolve_settings(args, None)) == ["matching", "flow_grpo", "ppo"]
    args.losses = None
    resolved = example.resolve_settings(args, json.dumps({"custom": CUSTOM}))
    assert resolved == {"custom": CUSTOM} and args.losses == ["custom"]
    args.losses = ["flow_grpo_kl", "custom", "ppo"]
    resolved = example.resolve_settings(args, json.dumps({"custom": CUSTOM}))
    assert resolved == {"flow_grpo_kl": {"loss": "reward_max", "kl_to_ref_coeff": 0.5}, "custom": CUSTOM,
                        "ppo": {"loss": "ppo"}}
