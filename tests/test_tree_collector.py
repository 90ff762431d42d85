"""TreeCollector: NFE, leaves vs plain sampling, path bookkeeping, scoring shared transitions once."""

import itertools

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors import FixedScheduler, TreeCollector, tree_nfe
from torchrl_tmpo.data import independent_groups
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity
from torchrl_tmpo.objectives import functional as F


class CountingVelocity(nn.Module):
    """Counts model evaluations (rows) and the largest batch of one call."""

    def __init__(self, net):
        super().__init__()
        self.net, self.rows, self.largest = net, 0, 0

    def forward(self, x, t, cond=None):
        self.rows += x.shape[0]
        self.largest = max(self.largest, x.shape[0])
        return self.net(x, t, cond)


def _sampler(num_steps=6, cond_dim=0, seed=0):
    torch.manual_seed(seed)
    net = CountingVelocity(MLPVelocity(2, hidden=16, cond_dim=cond_dim))
    return FlowSampler(net, FlowSDE(0.7), event_shape=(2,), num_steps=num_steps)


def _collector(sampler, levels, b=3, groups=2, seed=0, **kwargs):
    return TreeCollector(sampler, kwargs.pop("contexts", None), reward_fn=kwargs.pop("reward_fn", lambda x: -x.norm(dim=-1)),
                         branch_factor=b, scheduler=FixedScheduler(levels, sampler.num_steps),
                         groups_per_batch=groups, generator=torch.Generator().manual_seed(seed), **kwargs)


@pytest.mark.parametrize("num_steps, levels, b", [(6, [0, 1, 2], 3), (6, [3, 4, 5], 3), (8, [1, 5], 2),
                                                  (10, [0, 4, 9], 3), (5, [2], 4)])
def test_nfe_matches_the_closed_form_and_the_model_calls(num_steps, levels, b):
    sampler = _sampler(num_steps)
    td = _collector(sampler, levels, b=b, groups=3).expand(None, levels, num_groups=3)
    expected = sum(b ** sum(level < k for level in levels) for k in range(num_steps))
    assert tree_nfe(num_steps, levels, b) == expected
    assert td["nfe"].tolist() == [expected] * 3
    assert sampler.velocity_net.rows == 3 * expected
    group_size = b ** len(levels)
    assert expected <= group_size * num_steps  # independent sampling costs K x S
    assert td["transitions"].batch_size == (3, sum(b**j for j in range(1, len(levels) + 1)))


def test_leaves_reproduce_plain_sampling_along_their_paths():
    sampler = _sampler(num_steps=7)
    levels = [1, 2, 5]
    td = _collector(sampler, levels, b=3, groups=2).expand(None, levels, num_groups=2)
    transitions = td["transitions"]
    mean, std = sampler.transition_moments(transitions)
    noise = (transitions["x_next"] - mean) / std  # the standard noise of every recorded child
    replay = FlowSampler(sampler.velocity_net, sampler.kernel, event_shape=(2,), num_steps=7, stochastic_steps=levels)
    for g, leaf in itertools.product(range(2), range(27)):
        path = td["trajectories", "path_index"][g, leaf]
        final, _ = replay.sample(batch_size=1, noise=td["root_noise"][g : g + 1],
                                 step_noise=[noise[g, u : u + 1] for u in path.tolist()])
        torch.testing.assert_close(final[0], td["trajectories", "sample"][g, leaf], atol=1e-5, rtol=0)


def test_paths_index_the_right_transitions_and_rewards_line_up():
    sampler = _sampler(num_steps=5)
    levels = [2, 3]  # adjacent: a child's x is its parent's x_next
    td = _collector(sampler, levels, b=2, groups=2, reward_fn=lambda x: x[..., 0]).expand(None, levels, num_groups=2)
    transitions, path = td["transitions"], td["trajectories", "path_index"]
    for g, leaf in itertools.product(range(2), range(4)):
        first, second = path[g, leaf].tolist()
        assert transitions["step"][g, first] == 2 and transitions["step"][g, second] == 3
        torch.testing.assert_close(transitions["x"][g, second], transitions["x_next"][g, first])
    # Leaves sharing a parent share its transition; the last level is one transition per leaf.
    assert path[0, 0, 0] == path[0, 1, 0] != path[0, 2, 0]
    assert len(set(path[0, :, -1].tolist())) == 4
    torch.testing.assert_close(td["trajectories", "episode_reward"], td["trajectories", "sample"][..., 0])
    informative = F.informative_groups(td["trajectories", "episode_reward"])
    assert informative.shape == (2,) and informative.all()


def test_max_batch_chunks_calls_without_changing_results():
    levels = [0, 2]
    results = []
    for max_batch in (None, 4):
        sampler = _sampler()
        results.append(_collector(sampler, levels, groups=3, max_batch=max_batch).expand(None, levels, num_groups=3))
        if max_batch:
            assert sampler.velocity_net.largest <= 4
    torch.testing.assert_close(results[0]["trajectories", "sample"], results[1]["trajectories", "sample"])


def test_matching_loss_scores_each_shared_transition_once():
    sampler = _sampler()
    levels = [0, 2, 4]
    td = _collector(sampler, levels, groups=2).expand(None, levels, num_groups=2)
    torch.testing.assert_close(sampler.log_prob(td["transitions"]), td["transitions", "log_prob"], atol=1e-5, rtol=0)
    counter = sampler.velocity_net
    counter.rows = 0
    loss = TrajectoryMatchingLoss(sampler, beta=1.0)(td)["loss_tm"]
    assert counter.rows == 2 * 39  # U = 3 + 9 + 27 per tree, not K x L = 81
    # Same value as the per-leaf layout (each leaf with its own copy of the path).
    path = td["trajectories", "path_index"]
    per_leaf = td["transitions"][torch.arange(2).view(2, 1, 1), path]
    duplicated = independent_groups(per_leaf, td["trajectories", "episode_reward"])
    torch.testing.assert_close(TrajectoryMatchingLoss(sampler, beta=1.0)(duplicated)["loss_tm"], loss)


def test_contexts_and_tensordict_module_rewards():
    sampler = _sampler(cond_dim=3)
    contexts = torch.randn(5, 3)
    reward = TensorDictModule(lambda x: x.sum(-1), in_keys=["sample"], out_keys=["reward"])
    collector = TreeCollector(sampler, contexts, reward_fn=reward, branch_factor=2,
                              scheduler=FixedScheduler([1, 3], 6), groups_per_batch=4, total_groups=8,
                              generator=torch.Generator().manual_seed(0))
    batches = list(collector)
    assert len(batches) == 2
    td = batches[0]
    assert td["context"].shape == (4, 3)
    torch.testing.assert_close(td["transitions", "cond"], td["context"].unsqueeze(1).expand(4, 6, 3))
    torch.testing.assert_close(td["trajectories", "episode_reward"], td["trajectories", "sample"].sum(-1))


def test_bad_configuration_raises():
    sampler = _sampler()
    with pytest.raises(ValueError, match="branch_factor must be an integer >= 2"):
        _collector(sampler, [1], b=1)
    with pytest.raises(ValueError, match="plans 8 steps but the policy has 6"):
        TreeCollector(sampler, None, reward_fn=lambda x: x[..., 0], scheduler=FixedScheduler([1], 8),
                      groups_per_batch=1)
    with pytest.raises(ValueError, match="TreeCollector without contexts needs groups_per_batch"):
        TreeCollector(sampler, None, reward_fn=lambda x: x[..., 0], scheduler=FixedScheduler([1], 6))
    with pytest.raises(ValueError, match="groups_per_batch=3 exceeds the 2 contexts"):
        TreeCollector(sampler, torch.zeros(2, 0), reward_fn=lambda x: x[..., 0], scheduler=FixedScheduler([1], 6),
                      groups_per_batch=3)
    with pytest.raises(ValueError, match="branch_levels must be non-empty"):
        _collector(sampler, [1]).expand(None, [], num_groups=1)
