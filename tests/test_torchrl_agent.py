"""A standard TorchRL agent (ProbabilisticActor) in GroupedCollector and both losses, without glue.

The README's "existing TorchRL agent" quickstart is executed from README.md itself, so it cannot drift.
"""

import copy
import functools
import re
import warnings
from pathlib import Path

import gymnasium
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import distributions as D
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal

import torchrl_tmpo.collectors
from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.data import LOG_PROB_REDUCTION_CODES, independent_groups
from torchrl_tmpo.envs import GymnasiumGroupEnv
from torchrl_tmpo.modules import DistributionActor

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
