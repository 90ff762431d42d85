"""One grouping of the recorded steps per loss forward, shared by the actor's and the reference's scorings."""

import contextlib

import pytest
import torch

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.data import independent_groups
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity
from torchrl_tmpo.data.shared_step_grouping import memoized_step_grouping, shared_step_grouping

from conftest import counting_host_reads

GROUPS, K, STEPS = 3, 4, 5


def _sampler(seed: int) -> FlowSampler:
    torch.manual_seed(seed)
    return FlowSampler(MLPVelocity(4, hidden=16), FlowSDE(0.6), event_shape=(4,), num_steps=STEPS)


@pytest.fixture
def problem():
    actor, reference = _sampler(0), _sampler(1)
    x, transitions = actor.sample(batch_size=GROUPS * K, generator=torch.Generator().manual_seed(2))
    reward = -x.pow(2).mean(-1)
    batch = independent_groups(transitions.reshape(GROUPS, K, -1), reward.reshape(GROUPS, K))
    return actor, reference, batch


@pytest.fixture
def grouping_calls(monkeypatch):
    calls = []
    original = FlowSampler._group_steps

    def counted(self, *args):
        calls.append(1)
        return original(self, *args)

    monkeypatch.setattr(FlowSampler, "_group_steps", counted)
    return calls


def test_two_samplers_in_a_block_group_once_and_score_as_they_do_alone(problem, grouping_calls):
    actor, reference, batch = problem
    alone = actor.log_prob(batch["transitions"]), reference.log_prob(batch["transitions"])
    assert len(grouping_calls) == 2
    with shared_step_grouping():
        shared = actor.log_prob(batch["transitions"]), reference.log_prob(batch["transitions"])
    assert len(grouping_calls) == 3  # one more for both
    for a, b in zip(alone, shared):
        assert torch.equal(a, b)  # bit for bit
    assert not torch.equal(shared[0], shared[1])  # two networks, two scorings


def test_a_transition_modified_in_place_inside_the_block_is_grouped_again(problem, grouping_calls):
    actor, _, batch = problem
    transitions = batch["transitions"]
    with shared_step_grouping():
        before = actor.log_prob(transitions)
        transitions["x"].mul_(0.5)  # the version counter moves: the memo is stale
        after = actor.log_prob(transitions)
    assert len(grouping_calls) == 2
    assert torch.equal(after, actor.log_prob(transitions)) and not torch.equal(before, after)


def test_inputs_that_require_a_gradient_are_never_memoized(grouping_calls):
    step = torch.tensor([0.0, 1.0], requires_grad=True)
    with shared_step_grouping():
        for _ in range(2):
            memoized_step_grouping([step], lambda: grouping_calls.append(1), 2)
    assert len(grouping_calls) == 2


def test_different_settings_do_not_share_a_grouping():
    step, calls = torch.tensor([0, 1]), []
    with shared_step_grouping():
        for steps in (2, 3, 3):
            memoized_step_grouping([step], lambda: calls.append(1), steps)
    assert len(calls) == 2


# (the loss, how many scorings of the transitions its forward makes: each groups the steps when unshared)
@pytest.mark.parametrize("make_loss, scorings", [
    # the actor's log-densities and the reference's
    (lambda actor, reference: TrajectoryMatchingLoss(actor, beta=1.0, target="anchored", reference_actor=reference), 2),
    # the actor's log-densities, and both policies' transition moments for the closed-form KL
    (lambda actor, reference: FlowGRPOLoss(actor, kl_to_ref_coeff=0.1, reference_actor=reference), 3),
], ids=["anchored_matching", "flow_grpo_kl"])
def test_a_loss_forward_groups_the_steps_once_and_gives_the_unshared_loss_and_gradient(
        problem, grouping_calls, monkeypatch, make_loss, scorings):
    actor, reference, batch = problem
    loss = make_loss(actor, reference)

    def run():
        actor.zero_grad()
        out = loss(batch.clone(False))
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        return out, [p.grad.clone() for p in actor.parameters()]

    shared_out, shared_grad = run()
    assert len(grouping_calls) == 1  # the reference's scoring and the actor's, one grouping
    import torchrl_tmpo.objectives.common as common

    monkeypatch.setattr(common, "shared_step_grouping", contextlib.nullcontext)
    alone_out, alone_grad = run()
    assert len(grouping_calls) == 1 + scorings
    assert all(torch.equal(shared_out[key], alone_out[key]) for key in shared_out.keys())
    assert all(torch.equal(a, b) for a, b in zip(shared_grad, alone_grad))


def test_only_one_pass_forwards_share_a_grouping(problem, monkeypatch):
    """micro_batch scores chunks gathered on every call: its forwards hold no memo (nor the chunks' copies)."""
    from torchrl_tmpo.data import shared_step_grouping as module

    actor, _, batch = problem
    inside_a_block = []
    original = FlowSampler._group_steps

    def recorded(self, *args):
        inside_a_block.append(module._MEMO.get() is not None)
        return original(self, *args)

    monkeypatch.setattr(FlowSampler, "_group_steps", recorded)
    TrajectoryMatchingLoss(actor, beta=1.0, micro_batch=7)(batch.clone(False))["loss_tm"].backward()
    assert inside_a_block and not any(inside_a_block)
    inside_a_block.clear()
    TrajectoryMatchingLoss(actor, beta=1.0)(batch.clone(False))["loss_tm"].backward()
    assert inside_a_block == [True]
    assert module._MEMO.get() is None  # the block ended with the forward


@pytest.mark.parametrize("make_loss", [
    lambda actor, reference: TrajectoryMatchingLoss.recommended(actor, reference, validate="once_per_batch"),
    lambda actor, reference: FlowGRPOLoss(actor, kl_to_ref_coeff=0.1, reference_actor=reference,
                                          validate="once_per_batch"),
], ids=["recommended_matching", "flow_grpo_kl"])
def test_later_epochs_on_a_recorded_batch_rescore_a_flow_sampler_with_no_host_read(problem, make_loss):
    """The sampler's own step summary included: a recorded batch keeps its grouping."""
    actor, reference, batch = problem
    loss = make_loss(actor, reference)
    loss.cache_batch(batch)
    first = loss(batch)  # checks the actor's scores once (one read), groups the steps once (one read)
    with counting_host_reads() as counts:
        for _ in range(3):
            out = loss(batch)
            sum(value for key, value in out.items() if key.startswith("loss_")).backward()
    assert counts == {}
    assert all(torch.equal(first[key], out[key]) for key in first.keys())  # no step between: the same forward
    fresh = make_loss(actor, reference)(batch.clone())  # a copy: read, validated and grouped anew
    assert all(torch.equal(fresh[key], out[key]) for key in out.keys())
