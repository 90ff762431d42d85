"""Prompt-dependent rewards: a reward module that reads the context key gets each group's context at [G, K]."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_tmpo.collectors import FixedScheduler, IndependentGroupCollector, TreeCollector
from torchrl_tmpo.collectors.group_collector_base import call_reward
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity


def _prompted_reward(context_key="context", seen=None):
    """reward = first coordinate of the sample + 10 * the context; records the context it was given."""

    def reward(sample, context):
        if seen is not None:
            seen.append(context.clone())
        return sample[..., 0] + 10.0 * context[..., 0]

    return TensorDictModule(reward, in_keys=["sample", context_key], out_keys=["reward"])


def _sampler():
    torch.manual_seed(0)
    return FlowSampler(MLPVelocity(2, hidden=8, cond_dim=1), FlowSDE(0.7), event_shape=(2,), num_steps=4)


def _collector(kind, reward_fn, contexts, seed=0):
    if kind == "independent":
        return IndependentGroupCollector(_sampler(), reward_fn, groups_per_batch=2, group_size=3, contexts=contexts,
                                         total_groups=4, seed=seed)
    return TreeCollector(_sampler(), contexts, reward_fn=reward_fn, branch_factor=2,
                         scheduler=FixedScheduler([0, 2], 4), groups_per_batch=2, total_groups=4, seed=seed)


@pytest.mark.parametrize("kind", ["independent", "tree"])
def test_a_reward_module_reading_the_context_gets_each_groups_context_at_every_sample(kind):
    contexts = torch.tensor([[1.0], [2.0], [3.0], [4.0]])  # G = 2 of 4: a random subset per batch
    seen = []
    reward = _prompted_reward(seen=seen)
    for batch in _collector(kind, reward, contexts):
        group_context = batch["context"]  # [G, 1], the contexts the collector drew
        samples = batch["trajectories", "sample"]
        k = samples.shape[1]
        assert seen[-1].shape == (2, k, 1)
        assert torch.equal(seen[-1], group_context.unsqueeze(1).expand(2, k, 1))
        expected = samples[..., 0] + 10.0 * group_context  # computed here from the batch's own entries
        torch.testing.assert_close(batch["trajectories", "episode_reward"], expected.reshape(2, k), rtol=0, atol=0)
    assert len(seen) == 2


@pytest.mark.parametrize("kind", ["independent", "tree"])
def test_the_reward_context_key_is_renamed_through_set_keys(kind):
    contexts = torch.tensor([[1.0], [2.0]])
    collector = _collector(kind, _prompted_reward("label"), contexts).set_keys(reward_context="label")
    batch = next(iter(collector))
    expected = batch["trajectories", "sample"][..., 0] + 10.0 * batch["context"]
    torch.testing.assert_close(batch["trajectories", "episode_reward"], expected, rtol=0, atol=0)
    assert "label" not in batch.keys()  # read by the reward, not written to the batch


@pytest.mark.parametrize("kind", ["independent", "tree"])
def test_plain_callables_and_single_key_modules_give_the_rewards_they_gave_before(kind):
    contexts = torch.tensor([[1.0], [2.0]])
    plain = next(iter(_collector(kind, lambda x: x[..., 0] - x[..., 1], contexts)))
    module = TensorDictModule(lambda x: x[..., 0] - x[..., 1], in_keys=["sample"], out_keys=["reward"])
    single = next(iter(_collector(kind, module, contexts)))
    samples = plain["trajectories", "sample"]
    assert torch.equal(plain["trajectories", "episode_reward"], samples[..., 0] - samples[..., 1])
    assert torch.equal(single["trajectories", "sample"], samples)  # the reward call changes no random stream
    assert torch.equal(single["trajectories", "episode_reward"], plain["trajectories", "episode_reward"])


def test_tensordict_contexts_are_expanded_entry_by_entry():
    context = TensorDict(label=torch.tensor([3, 7]), weight=torch.tensor([[0.5], [2.0]]), batch_size=[2])
    module = TensorDictModule(lambda x, c: x.sum(-1) * c["weight"].squeeze(-1) + c["label"],
                              in_keys=["sample", "context"], out_keys=["reward"])
    rewards = call_reward(module, torch.ones(2, 4, 3), context)
    assert torch.equal(rewards, torch.tensor([[4.5] * 4, [13.0] * 4]))


def test_a_reward_reading_the_context_without_contexts_is_refused_naming_the_key():
    collector = IndependentGroupCollector(_sampler_unconditional(), _prompted_reward("prompt"), groups_per_batch=2,
                                          group_size=3, seed=0).set_keys(reward_context="prompt")
    with pytest.raises(ValueError, match=r"at 'prompt'.*no contexts"):
        next(iter(collector))


def _sampler_unconditional():
    return FlowSampler(MLPVelocity(2, hidden=8), FlowSDE(0.7), event_shape=(2,), num_steps=3)


def test_a_context_of_the_wrong_leading_size_and_a_clash_with_the_sample_key_are_refused():
    with pytest.raises(ValueError, match=r"leading size G=2.*shape \(3, 1\)"):
        call_reward(_prompted_reward(), torch.ones(2, 4, 2), torch.ones(3, 1))
    clash = TensorDictModule(lambda x: x.sum(-1), in_keys=["context"], out_keys=["reward"])
    with pytest.raises(ValueError, match=r"first in_key 'context'"):
        call_reward(clash, torch.ones(2, 4, 2), torch.ones(2, 1))
