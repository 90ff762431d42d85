"""FlowGRPOLoss's KL-in-reward anchor: ``R - coeff * (s_old - s_ref)`` inside the advantage."""

import copy

import pytest
import torch
from conftest import gaussian_groups, make_gaussian_actor, parameter_grads, perturbed_copy
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.objectives.functional import kl_penalized_rewards


def hand_path_scores(log_prob, td):
    """``s_i = sum_l w_il log_prob[path_index[i, l]]`` written out with loops (independent of path_scores)."""
    index, weight = td["trajectories", "path_index"], td["trajectories", "path_weight"]
    scores = torch.zeros(index.shape[:2], dtype=torch.float64)
    for g in range(index.shape[0]):
        for k in range(index.shape[1]):
            for step in range(index.shape[2]):
                scores[g, k] += float(weight[g, k, step]) * float(log_prob[g, index[g, k, step]])
    return scores


@given(coeff=st.floats(0, 10), shift=st.floats(-5, 5))
@settings(max_examples=30, deadline=None)
def test_kl_penalized_rewards_is_shift_invariant_in_the_scores(coeff, shift):
    # Only the log-ratio enters: adding the same constant to both scores changes nothing.
    generator = torch.Generator().manual_seed(0)
    rewards, old, ref = (torch.randn(3, 4, generator=generator, dtype=torch.float64) for _ in range(3))
    torch.testing.assert_close(kl_penalized_rewards(rewards, old + shift, ref + shift, coeff),
                               rewards - coeff * (old - ref))


def test_the_loss_equals_plain_flow_grpo_on_hand_penalized_rewards():
    actor = make_gaussian_actor()
    reference = perturbed_copy(actor)
    td = gaussian_groups(actor)
    coeff = 0.3
    shaped = FlowGRPOLoss(actor, reference_actor=reference, kl_in_reward_coeff=coeff)
    out = shaped(td.clone())
    out["loss_objective"].backward()
    grads = parameter_grads(actor)

    with torch.no_grad():
        reference_log_prob = reference.log_prob(td["transitions"])
    old_scores = hand_path_scores(td["transitions", "log_prob"], td)
    reference_scores = hand_path_scores(reference_log_prob, td)
    penalized = td.clone()
    penalized["trajectories", "episode_reward"] = (
        td["trajectories", "episode_reward"].double() - coeff * (old_scores - reference_scores)
    ).float()
    actor.zero_grad()
    plain = FlowGRPOLoss(actor)(penalized)
    plain["loss_objective"].backward()
    torch.testing.assert_close(out["loss_objective"], plain["loss_objective"], atol=1e-6, rtol=1e-5)
    for got, want in zip(grads, parameter_grads(actor)):
        torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(out["kl_in_reward"].double(), (old_scores - reference_scores).mean(),
                               atol=1e-5, rtol=1e-5)


def test_a_reference_equal_to_the_sampler_penalizes_nothing():
    actor = make_gaussian_actor()
    td = gaussian_groups(actor)
    shaped = FlowGRPOLoss(actor, reference_actor=copy.deepcopy(actor), kl_in_reward_coeff=5.0)(td.clone())
    plain = FlowGRPOLoss(actor)(td)
    torch.testing.assert_close(shaped["loss_objective"], plain["loss_objective"], atol=1e-6, rtol=1e-5)
    assert abs(shaped["kl_in_reward"].item()) < 1e-5


def test_two_pass_gives_the_one_pass_gradient():
    actor = make_gaussian_actor()
    reference = perturbed_copy(actor)
    td = gaussian_groups(actor)
    one = FlowGRPOLoss(actor, reference_actor=reference, kl_in_reward_coeff=0.5)
    one(td.clone())["loss_objective"].backward()
    want = parameter_grads(actor)
    actor.zero_grad()
    two = FlowGRPOLoss(actor, reference_actor=reference, kl_in_reward_coeff=0.5, micro_batch=7)
    two(td.clone())["loss_objective"].backward()
    for got, expected in zip(parameter_grads(actor), want):
        torch.testing.assert_close(got, expected, atol=1e-6, rtol=1e-5)


def test_the_reference_is_scored_once_per_batch():
    actor = make_gaussian_actor()
    reference = perturbed_copy(actor)
    calls = []
    original = reference.log_prob
    reference.log_prob = lambda *a, **k: calls.append(1) or original(*a, **k)
    loss = FlowGRPOLoss(actor, reference_actor=reference, kl_in_reward_coeff=0.5)
    td = gaussian_groups(actor)
    for _ in range(3):  # three epochs on one batch
        loss(td)
    assert len(calls) == 1
    assert ("transitions", "reference_log_prob") in td.keys(True)


def test_cache_reference_log_prob_serves_both_losses_and_refuses_the_others():
    actor = make_gaussian_actor()
    reference = perturbed_copy(actor)
    td = gaussian_groups(actor)
    FlowGRPOLoss(actor, reference_actor=reference, kl_in_reward_coeff=0.5).cache_reference_log_prob(td)
    with torch.no_grad():
        torch.testing.assert_close(td["transitions", "reference_log_prob"], reference.log_prob(td["transitions"]))
    for loss in (FlowGRPOLoss(actor), TrajectoryMatchingLoss(actor)):
        with pytest.raises(ValueError, match="does not read reference log-densities"):
            loss.cache_reference_log_prob(td)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"kl_in_reward_coeff": 0.1}, ValueError, "kl_in_reward_coeff was given but reference_actor is None"),
        ({"kl_in_reward_coeff": -1.0, "reference": True}, ValueError,
         "kl_in_reward_coeff must be a finite number >= 0, got -1.0"),
        ({"kl_in_reward_coeff": float("nan"), "reference": True}, ValueError,
         "kl_in_reward_coeff must be a finite number"),
        ({"kl_in_reward_coeff": True, "reference": True}, TypeError,
         r"kl_in_reward_coeff must be a real number, got True \(bool\)"),
        ({"reference": True}, ValueError, "reference_actor is unused"),
    ],
)
def test_bad_configurations_name_the_argument(kwargs, error, message):
    actor = make_gaussian_actor()
    reference = copy.deepcopy(actor) if kwargs.pop("reference", False) else None
    with pytest.raises(error, match=message):
        FlowGRPOLoss(actor, reference_actor=reference, **kwargs)
