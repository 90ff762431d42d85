"""IndependentGroupCollector builds the groups that policies used to build themselves; the toys
only sample and score (issue 11); the deprecated testing.random_groups is gone (0.8)."""

import importlib

import pytest
import torch
from tensordict.nn import TensorDictModule

import torchrl_tmpo.modules
from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors import FixedScheduler, IndependentGroupCollector, TreeCollector
from torchrl_tmpo.data import LOG_PROB_REDUCTION_CODES, check_layout
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity, OutcomeDensityFlow
from torchrl_tmpo.toys import GaussianStepActor, HistogramPolicy


def _sampler(cond_dim=0, seed=0):
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return FlowSampler(MLPVelocity(2, hidden=16, cond_dim=cond_dim), FlowSDE(0.7), event_shape=(2,), num_steps=3)


def _assert_bitwise_equal(actual, expected):
    assert set(actual.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        assert torch.equal(actual[key], expected[key]), key


def test_a_batch_is_k_plain_samples_per_context_in_the_group_layout():
    sampler = _sampler(cond_dim=3)
    contexts = torch.randn(4, 3)
    collector = IndependentGroupCollector(sampler, lambda x: x[..., 0], group_size=5, contexts=contexts,
                                          generator=torch.Generator().manual_seed(1))
    td = next(iter(collector))
    transitions, reward, path_index, path_weight = check_layout(td)
    assert transitions.batch_size == (4, 15) and path_index.shape == (4, 5, 3)
    assert torch.equal(td["context"], contexts)
    # The same draws as one plain sampler call on the repeated contexts.
    final, expected = sampler.sample(contexts.repeat_interleave(5, 0), generator=torch.Generator().manual_seed(1))
    assert torch.equal(td["trajectories", "sample"], final.reshape(4, 5, 2))
    assert (transitions == expected.reshape(4, 15)).all()
    assert torch.equal(reward, final.reshape(4, 5, 2)[..., 0]) and (path_weight == 1).all()


def test_fewer_groups_than_contexts_draws_a_subset_and_rewards_may_be_tensordict_modules():
    sampler = _sampler(cond_dim=3)
    contexts = torch.arange(18.0).reshape(6, 3)
    reward = TensorDictModule(lambda x: x.sum(-1), in_keys=["sample"], out_keys=["reward"])
    collector = IndependentGroupCollector(sampler, reward, 2, 3, contexts=contexts, total_groups=8, seed=0)
    batches = list(collector)
    assert len(batches) == len(collector) == 4 and collector.iteration == 4
    picked = {tuple(row.tolist()) for td in batches for row in td["context"]}
    assert len(picked) > 2 and picked <= {tuple(row.tolist()) for row in contexts}
    for td in batches:
        torch.testing.assert_close(td["transitions", "cond"], td["context"].unsqueeze(1).expand(2, 9, 3))
        torch.testing.assert_close(td["trajectories", "episode_reward"], td["trajectories", "sample"].sum(-1))
    collector.shutdown()


def test_restored_collector_continues_bitwise_like_an_uninterrupted_run(tmp_path):
    def make(seed):
        return IndependentGroupCollector(_sampler(cond_dim=3), lambda x: -x.norm(dim=-1), 2, 3,
                                         contexts=torch.arange(12.0).reshape(4, 3), total_groups=6, seed=seed)

    uninterrupted = list(make(5))
    interrupted = make(5)
    _assert_bitwise_equal(next(iter(interrupted)), uninterrupted[0])
    torch.save(interrupted.state_dict(), tmp_path / "collector.pt")
    restored = make(99)  # another seed: the loaded state must override it
    restored.load_state_dict(torch.load(tmp_path / "collector.pt", weights_only=True))
    assert restored.iteration == 1
    resumed = list(restored)
    assert len(resumed) == 2
    _assert_bitwise_equal(resumed[0], uninterrupted[1])
    _assert_bitwise_equal(resumed[1], uninterrupted[2])
    assert list(restored) == []
    assert restored.set_seed(5) == 6  # restarts the stream (returns the next free seed); the counter stays
    restored.iteration = 0
    _assert_bitwise_equal(next(iter(restored)), uninterrupted[0])


def test_the_global_rng_seeds_an_unseeded_collector():
    torch.manual_seed(3)
    first = next(iter(IndependentGroupCollector(_sampler(), lambda x: x[..., 0], 2, 4)))
    torch.manual_seed(3)
    second = next(iter(IndependentGroupCollector(_sampler(), lambda x: x[..., 0], 2, 4)))
    _assert_bitwise_equal(first, second)


@pytest.mark.parametrize("kwargs, error, pattern", [
    ({"groups_per_batch": None}, ValueError, "IndependentGroupCollector without contexts needs groups_per_batch"),
    ({"group_size": None}, TypeError, "needs group_size"),
    ({"group_size": 1}, ValueError, r"group_size must be an integer >= 2, got 1"),
    ({"groups_per_batch": 2.0}, TypeError, r"groups_per_batch must be an integer or None, got 2.0"),
    ({"total_groups": 0}, ValueError, r"total_groups must be a positive multiple of groups_per_batch=2 .*got 0"),
    ({"total_groups": 3}, ValueError, r"total_groups must be a positive multiple of groups_per_batch=2 .*got 3"),
    ({"total_groups": 4.0}, TypeError, r"total_groups must be an integer, got 4.0 \(float\)"),
    ({"seed": 1, "generator": torch.Generator()}, ValueError, "either generator= or seed="),
    ({"generator": 3}, TypeError, "generator must be a torch.Generator"),
])
def test_bad_arguments_are_refused_naming_them(kwargs, error, pattern):
    arguments = {"groups_per_batch": 2, "group_size": 3, **kwargs}
    with pytest.raises(error, match=pattern):
        IndependentGroupCollector(_sampler(), lambda x: x[..., 0], arguments.pop("groups_per_batch"),
                                  arguments.pop("group_size"), **arguments)


def test_bad_state_and_too_many_groups_are_refused():
    with pytest.raises(ValueError, match="groups_per_batch=5 exceeds the 4 contexts"):
        IndependentGroupCollector(_sampler(cond_dim=3), lambda x: x[..., 0], 5, 2, contexts=torch.zeros(4, 3))
    collector = IndependentGroupCollector(_sampler(), lambda x: x[..., 0], 2, 2, seed=0)
    assert set(collector.state_dict()) == {"iteration", "generator"}
    with pytest.raises(KeyError, match=r"IndependentGroupCollector state is missing \['generator'\]"):
        collector.load_state_dict({"iteration": 0})
    with pytest.raises(ValueError, match=r'state\["iteration"\]=2 exceeds the 1 batches of this collector '
                                         r'\(total_groups=2 // groups_per_batch=2\)'):
        collector.load_state_dict({**collector.state_dict(), "iteration": 2})


def test_tree_and_independent_collectors_share_one_base():
    tree = TreeCollector(_sampler(), None, reward_fn=lambda x: x[..., 0], branch_factor=2,
                         scheduler=FixedScheduler([1], 3), groups_per_batch=2, total_groups=4, seed=0)
    independent = IndependentGroupCollector(_sampler(), lambda x: x[..., 0], 2, 2, total_groups=4, seed=0)
    for collector in (tree, independent):
        assert len(collector) == 2 and collector.iteration == 0
        assert all(callable(getattr(collector, name)) for name in ("set_seed", "state_dict", "load_state_dict",
                                                                   "shutdown", "set_keys"))
    assert type(tree).__mro__[1] is type(independent).__mro__[1]


# ----------------------------------------------------------------------------- the toys


def test_histogram_policy_samples_through_the_collector_and_records_its_reduction():
    policy = HistogramPolicy(num_bins=8, reduction="mean")
    td = next(iter(IndependentGroupCollector(policy, lambda x: x[..., 0], 3, 4, seed=0)))
    assert td["transitions"].batch_size == (3, 4) and td["trajectories", "sample"].shape == (3, 4, 1)
    assert (td["transitions", "log_prob_reduction"] == LOG_PROB_REDUCTION_CODES["mean"]).all()
    torch.testing.assert_close(policy.log_prob(td["transitions"]), td["transitions", "log_prob"])
    with pytest.raises(ValueError, match="HistogramPolicy is unconditional"):
        policy.sample(torch.zeros(2, 1), batch_size=2)


def test_gaussian_step_actor_chains_steps_from_each_groups_start():
    torch.manual_seed(0)
    actor = GaussianStepActor(event_dim=3, hidden=8, num_steps=4)
    starts = torch.randn(2, 3)
    td = next(iter(IndependentGroupCollector(actor, lambda x: x[..., 0], 2, 5, contexts=starts, seed=0)))
    transitions = td["transitions"].reshape(2, 5, 4)
    assert torch.equal(transitions["x"][:, :, 0], starts.unsqueeze(1).expand(2, 5, 3))
    torch.testing.assert_close(transitions["x"][..., 1:, :], transitions["x_next"][..., :-1, :])
    assert transitions["t"][0, 0].tolist() == [1.0, 0.75, 0.5, 0.25]
    torch.testing.assert_close(actor.log_prob(td["transitions"]), td["transitions", "log_prob"])
    TrajectoryMatchingLoss(actor)(td)["loss_tm"].backward()
    assert all(p.grad is not None for p in actor.parameters())


# ----------------------------------------------------------------------------- groups left the policies


def test_policies_no_longer_build_groups_and_the_testing_shim_is_gone():
    for policy in (FlowSampler, OutcomeDensityFlow, HistogramPolicy, GaussianStepActor):
        assert not hasattr(policy, "sample_groups"), policy
    assert not hasattr(torchrl_tmpo.modules, "sample_independent_groups")
    # random_groups was deprecated in 0.5 for one release; 0.8 removed the torchrl_tmpo.testing shim.
    with pytest.raises(ModuleNotFoundError, match="torchrl_tmpo.testing"):
        importlib.import_module("torchrl_tmpo.testing")
