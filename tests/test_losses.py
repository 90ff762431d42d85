"""TrajectoryMatchingLoss and FlowGRPOLoss on the trajectory-group layout."""

import copy

import pytest
import torch
from tensordict import TensorDict

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.data import independent_groups
from torchrl_tmpo.objectives import functional as F
from conftest import gaussian_groups as _groups  # noqa: E402
from conftest import make_gaussian_actor as _actor  # noqa: E402
from conftest import parameter_grads as _grads  # noqa: E402
from conftest import perturbed_copy as _perturbed_copy  # noqa: E402


def test_gradient_reaches_every_actor_parameter():
    actor = _actor()
    loss = TrajectoryMatchingLoss(actor, beta=1.0)
    out = loss(_groups(actor))
    out["loss_tm"].backward()
    assert out["loss_tm"] > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())


def test_loss_equals_functional_on_recomputed_scores():
    actor = _actor()
    td = _groups(actor)
    out = TrajectoryMatchingLoss(actor, beta=0.7)(td)
    log_prob = actor.log_prob(td["transitions"])
    scores = F.path_scores(log_prob, td["trajectories", "path_index"], td["trajectories", "path_weight"])
    expected = F.trajectory_matching_loss(scores, td["trajectories", "episode_reward"], beta=0.7)
    torch.testing.assert_close(out["loss_tm"], expected)
    torch.testing.assert_close(out["kl"], expected.detach())
    # On-policy the recorded log_prob is the recomputed one.
    torch.testing.assert_close(td["transitions", "log_prob"], log_prob.detach())


@pytest.fixture
def float64():
    """Exactness tests run in double precision, so float32 summation order cannot mask a bug."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


@pytest.mark.parametrize("group_size", [4, 27])
@pytest.mark.parametrize("with_reference", [False, True])
def test_micro_batch_gradient_equals_one_pass(group_size, with_reference, float64):
    actor = _actor(learn_std=True)
    td = _groups(actor, num_groups=3, group_size=group_size, steps=4)
    kwargs = {}
    if with_reference:
        kwargs = {"reference_actor": _perturbed_copy(actor), "kl_to_ref_coeff": 0.5}
    one_pass = TrajectoryMatchingLoss(actor, beta=2.0, **kwargs)
    out = one_pass(td)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    expected = _grads(actor)
    actor.zero_grad()
    micro = TrajectoryMatchingLoss(actor, beta=2.0, micro_batch=7, **copy.deepcopy(kwargs))
    out_micro = micro(td)
    sum(v for k, v in out_micro.items() if k.startswith("loss_")).backward()
    for got, want in zip(_grads(actor), expected):
        torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    for key in out.keys():
        torch.testing.assert_close(out_micro[key], out[key].detach(), atol=1e-6, rtol=1e-6)


def test_micro_batch_without_informative_group_gives_zero_gradient():
    actor = _actor()
    td = _groups(actor)
    td["trajectories", "episode_reward"].fill_(1.0)
    out = TrajectoryMatchingLoss(actor, micro_batch=4)(td)
    out["loss_tm"].backward()
    assert out["loss_tm"].item() == 0.0
    assert all(g.abs().max() == 0 for g in _grads(actor))


def test_set_keys_renames_every_entry():
    actor = _actor()
    td = _groups(actor)
    renamed = TensorDict(
        {
            "steps": td["transitions"],
            "score": td["trajectories", "episode_reward"],
            "paths": {"index": td["trajectories", "path_index"], "weight": td["trajectories", "path_weight"]},
        },
        batch_size=td.batch_size,
    )
    loss = TrajectoryMatchingLoss(actor)
    loss.set_keys(transitions="steps", episode_reward="score", path_index=("paths", "index"),
                  path_weight=("paths", "weight"))
    expected = TrajectoryMatchingLoss(actor)(td)["loss_tm"]
    torch.testing.assert_close(loss(renamed)["loss_tm"], expected)
    with pytest.raises(KeyError, match="'transitions'"):
        loss.set_keys(transitions=None)  # back to the default key, absent here
        loss(renamed)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(rewards="x")


def _flat_from_groups(td, permutation):
    """One row per trajectory with a group_id, in the order given by ``permutation``."""
    num_groups, group_size, length = td["trajectories", "path_index"].shape
    transitions = td["transitions"].reshape(num_groups, group_size, length).reshape(-1, length)
    flat = TensorDict(
        {
            "group_id": torch.arange(num_groups).repeat_interleave(group_size) + 10,
            "transitions": transitions,
            "trajectories": {"episode_reward": td["trajectories", "episode_reward"].reshape(-1)},
        },
        batch_size=[num_groups * group_size],
    )
    return flat[permutation]


def test_flat_layout_with_group_id_regroups():
    actor = _actor()
    td = _groups(actor, num_groups=3, group_size=5)
    flat = _flat_from_groups(td, torch.randperm(15, generator=torch.Generator().manual_seed(3)))
    loss = TrajectoryMatchingLoss(actor, beta=1.5)
    # The loss is a sum over groups of permutation-invariant terms: regrouping is exact.
    torch.testing.assert_close(loss(flat)["loss_tm"], loss(td)["loss_tm"])


def test_flat_layout_with_unequal_groups_raises():
    actor = _actor()
    flat = _flat_from_groups(_groups(actor, num_groups=2, group_size=4), torch.arange(8))
    flat["group_id"][0] = 11
    with pytest.raises(ValueError, match=r"'group_id' have unequal sizes \{10: 3, 11: 5\}"):
        TrajectoryMatchingLoss(actor)(flat)


def test_state_dict_round_trip():
    actor = _actor()
    loss = TrajectoryMatchingLoss(actor, beta=0.3, reference_actor=_perturbed_copy(actor), kl_to_ref_coeff=0.1)
    loss.beta = 2.5  # schedulable buffer, updated in place
    state = loss.state_dict()
    assert {"beta", "kl_to_ref_coeff"} <= set(state)
    other_actor = _actor(seed=1)
    other = TrajectoryMatchingLoss(other_actor, beta=1.0, reference_actor=copy.deepcopy(other_actor),
                                   kl_to_ref_coeff=0.5)
    other.load_state_dict(state)
    assert other.beta.item() == 2.5 and other.kl_to_ref_coeff.item() == pytest.approx(0.1)
    td = _groups(actor)
    for key in ("loss_tm", "loss_kl_to_ref"):
        torch.testing.assert_close(other(td)[key], loss(td)[key])


def test_reference_is_frozen_and_not_a_trainable_parameter():
    actor = _actor()
    reference = _perturbed_copy(actor)
    loss = TrajectoryMatchingLoss(actor, reference_actor=reference, kl_to_ref_coeff=1.0)
    assert {id(p) for p in loss.parameters()} == {id(p) for p in actor.parameters()}
    assert not any(p.requires_grad for p in reference.parameters())
    with pytest.raises(ValueError, match="shares parameters"):
        TrajectoryMatchingLoss(actor, reference_actor=actor, kl_to_ref_coeff=1.0)


def test_reference_kl_matches_closed_form():
    actor = _actor()
    reference = _perturbed_copy(actor)
    td = _groups(actor)
    out = TrajectoryMatchingLoss(actor, reference_actor=reference, kl_to_ref_coeff=0.2)(td)
    transitions = td["transitions"]
    mean, std = actor.transition_moments(transitions)
    ref_mean, _ = reference.transition_moments(transitions)
    # Equal fixed stds: KL = |mu - mu_ref|^2 / (2 std^2), summed over the event dims.
    expected = ((mean - ref_mean) ** 2 / (2 * std**2)).sum(-1).mean()
    torch.testing.assert_close(out["kl_to_ref"], expected.detach())
    torch.testing.assert_close(out["loss_kl_to_ref"], 0.2 * expected)


def test_score_reduction_mean_divides_by_event_dim():
    actor = _actor()
    td = _groups(actor)
    scores_sum = TrajectoryMatchingLoss(actor, beta=1.0, score_reduction="sum")(td)["score_std"]
    scores_mean = TrajectoryMatchingLoss(actor, beta=1.0, score_reduction="mean")(td)["score_std"]
    torch.testing.assert_close(scores_mean, scores_sum / actor.event_dim)


@pytest.mark.parametrize(
    "mutate, error, match",
    [
        (lambda td: td["trajectories", "episode_reward"].__setitem__((0, 1), float("nan")), ValueError,
         r"\('trajectories', 'episode_reward'\) has 1 non-finite"),
        (lambda td: td["trajectories", "path_index"].__setitem__((0, 0, 0), 10_000), ValueError,
         r"'path_index'\) holds indices in \[0, 10000\] but 'transitions' has U=18"),
        (lambda td: td.del_(("trajectories", "path_index")), KeyError, r"no entry \('trajectories', 'path_index'\)"),
    ],
)
def test_bad_input_raises_clear_errors(mutate, error, match):
    actor = _actor()
    td = _groups(actor)
    mutate(td)
    with pytest.raises(error, match=match):
        TrajectoryMatchingLoss(actor)(td)


def test_non_finite_scores_name_the_actor():
    actor = _actor()
    td = _groups(actor)
    td["transitions", "x_next"][0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"trajectory scores \(from GaussianStepActor.log_prob"):
        TrajectoryMatchingLoss(actor)(td)


def test_beta_is_schedulable_and_changes_the_loss():
    actor = _actor()
    td = _groups(actor)
    loss = TrajectoryMatchingLoss(actor, beta=0.1)
    low = loss(td)["target_entropy"]
    loss.beta = 10.0
    assert loss.beta.item() == 10.0
    assert loss(td)["target_entropy"] < low


# ----------------------------------------------------------------------------- FlowGRPOLoss


def test_flow_grpo_ratio_is_one_on_policy_and_gradient_is_policy_gradient():
    actor = _actor()
    td = _groups(actor, num_groups=3, group_size=5, steps=4)
    out = FlowGRPOLoss(actor, clip_epsilon=0.2)(td)
    assert out["ratio_mean"].item() == pytest.approx(1.0, abs=1e-6)
    assert out["clip_fraction"].item() == 0.0
    out["loss_objective"].backward()
    got = _grads(actor)
    actor.zero_grad()
    # Plain policy gradient, written independently: -mean_i A_i * mean_l grad log pi(u_il).
    reward = td["trajectories", "episode_reward"]
    advantage = (reward - reward.mean(-1, keepdim=True)) / (reward.std(-1, correction=0, keepdim=True) + 1e-8)
    log_prob = actor.log_prob(td["transitions"]).reshape(3, 5, 4)
    (-(advantage * log_prob.mean(-1)).mean()).backward()
    for g, want in zip(got, _grads(actor)):
        torch.testing.assert_close(g, want, atol=1e-6, rtol=1e-5)


def test_flow_grpo_clips_off_policy_ratios():
    actor = _actor()
    td = _groups(actor)
    td["transitions", "log_prob"] -= 1.0  # ratio e > 1 + eps everywhere
    out = FlowGRPOLoss(actor, clip_epsilon=0.2)(td)
    assert out["clip_fraction"].item() == 1.0
    out["loss_objective"].backward()
    # Clipped with positive advantage -> no gradient from those; negative advantage keeps it.
    reward = td["trajectories", "episode_reward"]
    assert (F.group_standardize(reward) < 0).any()
    assert any(p.grad.abs().sum() > 0 for p in actor.parameters())


def test_flow_grpo_shares_reference_kl_with_tmpo():
    actor = _actor()
    reference = _perturbed_copy(actor)
    td = _groups(actor)
    grpo = FlowGRPOLoss(actor, reference_actor=reference, kl_to_ref_coeff=0.3)(td)
    tm = TrajectoryMatchingLoss(actor, reference_actor=copy.deepcopy(reference), kl_to_ref_coeff=0.3)(td)
    torch.testing.assert_close(grpo["loss_kl_to_ref"], tm["loss_kl_to_ref"])


def test_flow_grpo_requires_sample_log_prob():
    actor = _actor()
    td = _groups(actor)
    td["transitions"].del_("log_prob")
    with pytest.raises(KeyError, match="sampling-time log-density at 'log_prob'"):
        FlowGRPOLoss(actor)(td)


def test_path_weight_defaults_to_ones():
    actor = _actor()
    td = _groups(actor)
    expected = TrajectoryMatchingLoss(actor)(td)["loss_tm"]
    td["trajectories"].del_("path_weight")
    torch.testing.assert_close(TrajectoryMatchingLoss(actor)(td)["loss_tm"], expected)


def test_independent_groups_validates_shapes():
    with pytest.raises(ValueError, match=r"episode_reward has shape \(2, 4\), expected \[G, K\] = \(2, 3\)"):
        independent_groups(TensorDict({}, [2, 3, 1]), torch.zeros(2, 4))


# ----------------------------------------------------------------------------- target variants


def test_anchored_target_on_policy_is_reward_weighted_regression(float64):
    actor = _actor()
    td = _groups(actor, num_groups=3, group_size=6)
    loss = TrajectoryMatchingLoss(actor, beta=1.5, target="anchored", reference_actor=copy.deepcopy(actor))
    loss(td)["loss_tm"].backward()
    got = _grads(actor)
    actor.zero_grad()
    # Reference = sampling policy = actor: q = softmax(beta R~), p = uniform, so the gradient is
    # -sum_i (q_i - 1/K) grad s_i / |valid| (all groups informative here).
    reward = td["trajectories", "episode_reward"]
    q = F.boltzmann_log_target(reward, 1.5).exp()
    scores = F.path_scores(actor.log_prob(td["transitions"]), td["trajectories", "path_index"],
                           td["trajectories", "path_weight"])
    (-((q - 1 / 6) * scores).sum() / 3).backward()
    for g, want in zip(got, _grads(actor)):
        torch.testing.assert_close(g, want)


def test_anchored_target_micro_batch_matches_one_pass(float64):
    actor = _actor()
    reference = _perturbed_copy(actor, scale=0.05)
    td = _groups(actor, num_groups=2, group_size=5)
    expected_loss = TrajectoryMatchingLoss(actor, target="anchored", reference_actor=reference)
    expected_loss(td)["loss_tm"].backward()
    expected = _grads(actor)
    actor.zero_grad()
    micro = TrajectoryMatchingLoss(actor, target="anchored", reference_actor=copy.deepcopy(reference), micro_batch=4)
    micro(td)["loss_tm"].backward()
    for g, want in zip(_grads(actor), expected):
        torch.testing.assert_close(g, want, atol=1e-10, rtol=1e-8)


def test_anchored_target_tilts_toward_the_reference():
    actor = _actor()
    reference = _perturbed_copy(actor, scale=0.3)
    td = _groups(actor)
    paper = TrajectoryMatchingLoss(actor, beta=1.0)(td)
    anchored = TrajectoryMatchingLoss(actor, beta=1.0, target="anchored", reference_actor=reference)(td)
    reward = td["trajectories", "episode_reward"]
    index, weight = td["trajectories", "path_index"], td["trajectories", "path_weight"]
    old = F.path_scores(td["transitions", "log_prob"], index, weight)
    ref = F.path_scores(reference.log_prob(td["transitions"]), index, weight)
    log_q = F.boltzmann_log_target(reward, 1.0, log_prior=ref - old)
    torch.testing.assert_close(anchored["target_entropy"], torch.distributions.Categorical(logits=log_q).entropy().mean())
    assert not torch.isclose(anchored["target_entropy"], paper["target_entropy"])


def test_raw_reward_target_uses_an_explicit_temperature():
    actor = _actor()
    td = _groups(actor)
    reward = td["trajectories", "episode_reward"]
    out = TrajectoryMatchingLoss(actor, beta=2.0, standardize_rewards=False)(td)
    log_q = torch.log_softmax(2.0 * reward, -1)
    torch.testing.assert_close(out["target_entropy"], torch.distributions.Categorical(logits=log_q).entropy().mean())
    # Scaling raw rewards changes the target (standardized targets would not move).
    td["trajectories", "episode_reward"] = 10 * reward
    assert not torch.isclose(TrajectoryMatchingLoss(actor, beta=2.0, standardize_rewards=False)(td)["target_entropy"],
                             out["target_entropy"])


def test_target_options_validate():
    actor = _actor()
    with pytest.raises(ValueError, match="target='anchored' needs a reference_actor"):
        TrajectoryMatchingLoss(actor, target="anchored")
    with pytest.raises(ValueError, match="reference_actor is unused"):
        TrajectoryMatchingLoss(actor, reference_actor=_perturbed_copy(actor))
    with pytest.raises(ValueError, match="target must be one of"):
        TrajectoryMatchingLoss(actor, target="tilted")


def test_grouped_output_of_group_by_id_is_not_regrouped_again():
    from torchrl_tmpo.data import group_by_id

    actor = _actor()
    td = _groups(actor, num_groups=2, group_size=4)
    flat = _flat_from_groups(td, torch.arange(8))
    loss = TrajectoryMatchingLoss(actor)
    torch.testing.assert_close(loss(group_by_id(flat))["loss_tm"], loss(flat)["loss_tm"])
