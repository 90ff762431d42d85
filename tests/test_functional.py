"""Property tests of the functional layer against independent truth.

Gradients are autograd's (the functions are forward math only); the closed forms they are
checked against are written here, independently of the library.
"""

import math

import hypothesis.strategies as st
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis.extra.numpy import arrays

from torchrl_tmpo.objectives import functional as F

settings.register_profile("tmpo", deadline=None, max_examples=60, derandomize=True)
settings.load_profile("tmpo")

_finite = st.floats(-10.0, 10.0, allow_nan=False, width=32)


@st.composite
def groups(draw, min_k=2, max_k=9, max_groups=4):
    """(scores, rewards) of shape [G, K], float64."""
    g = draw(st.integers(1, max_groups))
    k = draw(st.integers(min_k, max_k))
    scores = draw(arrays("float64", (g, k), elements=_finite))
    rewards = draw(arrays("float64", (g, k), elements=_finite))
    return torch.from_numpy(scores), torch.from_numpy(rewards)


def _target(rewards, beta):
    """q = softmax(beta * standardized rewards)."""
    return F.boltzmann_log_target(rewards, beta).exp()


def _kl(scores, rewards, beta=1.0):
    return F.matching_kl(scores, F.boltzmann_log_target(rewards, beta))


def _reference_kl(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """KL(q || p) by torch.distributions, an independent implementation."""
    return torch.distributions.kl_divergence(
        torch.distributions.Categorical(probs=q), torch.distributions.Categorical(probs=p)
    )


@given(groups())
def test_kl_matches_torch_distributions_and_is_nonnegative(data):
    scores, rewards = data
    kl = _kl(scores, rewards, beta=1.0)
    q = _target(rewards, 1.0)
    expected = _reference_kl(q, torch.softmax(scores, -1))
    torch.testing.assert_close(kl, expected, atol=1e-9, rtol=1e-7)
    assert (kl >= -1e-12).all()


@given(groups(), st.floats(0.1, 5.0))
def test_kl_is_zero_iff_policy_equals_target(data, beta):
    _, rewards = data
    # scores = beta * standardized reward + any constant reproduce q exactly.
    matched = beta * F.group_standardize(rewards) + 3.0
    kl = _kl(matched, rewards, beta=beta)
    assert kl.abs().max() < 1e-9
    # Moving one member's score away from the match makes KL strictly positive.
    shifted = matched.clone()
    shifted[..., 0] += 0.5
    kl_shifted = _kl(shifted, rewards, beta=beta)
    q = _target(rewards, beta)
    has_mass = (q[..., 0] > 1e-6) & (q[..., 0] < 1 - 1e-6)
    assert (kl_shifted[has_mass] > 1e-9).all()


@given(groups(), st.floats(0.1, 10.0), st.floats(-100.0, 100.0))
def test_target_invariant_to_positive_affine_rewards(data, scale, offset):
    _, rewards = data
    informative = F.informative_groups(rewards, reward_eps=1e-2)
    assume(bool(informative.any()))
    rewards = rewards[informative]
    q = _target(rewards, 1.3)
    q_affine = _target(scale * rewards + offset, 1.3)
    torch.testing.assert_close(q_affine, q, atol=1e-5, rtol=1e-5)


@given(groups(), st.floats(-1e3, 1e3))
def test_loss_invariant_to_per_group_score_constant(data, constant):
    scores, rewards = data
    # A different constant for every group.
    shift = constant * torch.arange(1, scores.shape[0] + 1, dtype=scores.dtype).unsqueeze(-1)
    base = F.trajectory_matching_loss(scores, rewards)
    torch.testing.assert_close(F.trajectory_matching_loss(scores + shift, rewards), base)


def _closed_form_credit(scores, rewards, beta):
    """(p - q) / |valid| on informative groups, 0 elsewhere: d L_TM / d s."""
    informative = F.informative_groups(rewards)
    p, q = torch.softmax(scores.detach(), -1), _target(rewards, beta)
    expected = torch.where(informative.unsqueeze(-1), p - q, torch.zeros_like(p))
    return expected / max(int(informative.sum()), 1)


@given(groups(), st.floats(0.0, 20.0))
def test_gradient_equals_closed_form_credit(data, beta):
    scores, rewards = data
    scores = scores.clone().requires_grad_(True)
    F.trajectory_matching_loss(scores, rewards, beta=beta).backward()
    torch.testing.assert_close(scores.grad, _closed_form_credit(scores, rewards, beta), atol=1e-12, rtol=1e-9)


@given(
    st.sampled_from([1e-3, 1.0, 1e2, 1e4]),
    st.sampled_from([1.0, 1e3, 1e6]),
    st.integers(2, 30),
    st.integers(0, 2**31 - 1),
)
def test_finite_at_extreme_temperature_and_scores(beta, score_scale, k, seed):
    generator = torch.Generator().manual_seed(seed)
    scores = (torch.rand(3, k, generator=generator) * 2 - 1) * score_scale
    scores.requires_grad_(True)
    rewards = torch.randn(3, k, generator=generator)
    loss = F.trajectory_matching_loss(scores, rewards, beta=beta)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(scores.grad).all()
    assert loss >= -0.1  # KL >= 0 up to float32 rounding of scores near 1e6


def test_no_informative_group_gives_exact_zero_and_zero_gradient():
    scores = torch.randn(3, 5, requires_grad=True)
    rewards = torch.full((3, 5), 0.7)
    loss = F.trajectory_matching_loss(scores, rewards)
    loss.backward()
    assert loss.item() == 0.0
    assert scores.grad.abs().max().item() == 0.0


def test_informative_mask_threshold():
    rewards = torch.tensor([[0.0, 1e-7], [0.0, 1e-5]])
    assert F.informative_groups(rewards, reward_eps=1e-6).tolist() == [False, True]


def test_group_standardize_uses_population_std():
    rewards = torch.tensor([[1.0, 2.0, 3.0, 6.0]])
    expected = (rewards - rewards.mean()) / rewards.std(correction=0)
    torch.testing.assert_close(F.group_standardize(rewards), expected)


def test_transition_gradient_is_the_path_weighted_sum_of_trajectory_credits():
    # d L / d log_prob(u) = sum_i sum_l [index[i, l] == u] w_il (p_i - q_i) / |valid|: the
    # coefficient the two-pass (micro_batch) backward multiplies each transition by.
    generator = torch.Generator().manual_seed(0)
    log_prob = torch.randn(2, 7, generator=generator, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, 7, (2, 4, 3), generator=generator)
    weight = torch.rand(2, 4, 3, generator=generator, dtype=torch.float64)
    rewards = torch.randn(2, 4, generator=generator, dtype=torch.float64)
    scores = F.path_scores(log_prob, index, weight)
    F.trajectory_matching_loss(scores, rewards).backward()
    credit = _closed_form_credit(scores, rewards, 1.0)
    expected = torch.zeros(2, 7, dtype=torch.float64)
    for g in range(2):
        for i in range(4):
            for l in range(3):
                expected[g, index[g, i, l]] += weight[g, i, l] * credit[g, i]
    torch.testing.assert_close(log_prob.grad, expected)


def test_path_scores_against_loop():
    log_prob = torch.randn(2, 5)
    index = torch.randint(0, 5, (2, 3, 4))
    weight = torch.rand(2, 3, 4)
    expected = torch.zeros(2, 3)
    for g in range(2):
        for i in range(3):
            for l in range(4):
                expected[g, i] += weight[g, i, l] * log_prob[g, index[g, i, l]]
    torch.testing.assert_close(F.path_scores(log_prob, index, weight), expected)


def test_gaussian_kl_matches_torch_distributions():
    generator = torch.Generator().manual_seed(1)
    mean, ref_mean = torch.randn(2, 10, generator=generator)
    std, ref_std = torch.rand(2, 10, generator=generator) + 0.1
    expected = torch.distributions.kl_divergence(
        torch.distributions.Normal(mean, std), torch.distributions.Normal(ref_mean, ref_std)
    )
    torch.testing.assert_close(F.gaussian_kl(mean, std, ref_mean, ref_std), expected)
    same_std = F.gaussian_kl(mean, std, ref_mean, std)
    torch.testing.assert_close(same_std, (mean - ref_mean) ** 2 / (2 * std**2))


def _one_transition_surrogate(log_prob, advantage, epsilon, sample_log_prob=None):
    """group_relative_policy_loss of G trajectories of one transition each: the mean surrogate."""
    g = log_prob.shape[0]
    sample_log_prob = torch.zeros_like(log_prob) if sample_log_prob is None else sample_log_prob
    return F.group_relative_policy_loss(log_prob.reshape(g, 1), sample_log_prob.reshape(g, 1),
                                        advantage.reshape(g, 1), torch.zeros(g, 1, 1, dtype=torch.long),
                                        torch.ones(g, 1, 1, dtype=log_prob.dtype), epsilon)


def test_clipped_surrogate_clips_only_beyond_range():
    # ratio 0.5 with A>0: min(0.5, 0.8) = 0.5 (pessimistic, unclipped); ratio 1.5 with A>0 -> 1.2
    for ratio, advantage, expected in [(0.5, 1.0, -0.5), (1.0, 1.0, -1.0), (1.5, 1.0, -1.2), (1.5, -1.0, 1.5)]:
        loss = _one_transition_surrogate(torch.log(torch.tensor([ratio])), torch.tensor([advantage]), 0.2)
        torch.testing.assert_close(loss, torch.tensor(expected))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("where", ["scores", "rewards"])
def test_non_finite_inputs_raise_naming_the_tensor(bad, where):
    scores, rewards = torch.zeros(2, 3), torch.rand(2, 3)
    (scores if where == "scores" else rewards)[1, 2] = bad
    with pytest.raises(ValueError, match=rf"{where} has 1 non-finite.*\(1, 2\)"):
        F.trajectory_matching_loss(scores, rewards)


def test_group_of_one_raises():
    with pytest.raises(ValueError, match=r"rewards has shape \(3, 1\).*K >= 2"):
        F.trajectory_matching_loss(torch.zeros(3, 1), torch.zeros(3, 1))


def test_mismatched_shapes_raise():
    with pytest.raises(ValueError, match=r"scores has shape \(2, 4\) but rewards has shape \(2, 3\)"):
        F.trajectory_matching_loss(torch.zeros(2, 4), torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"target_log_prior has shape \(2, 2\) but rewards has shape \(2, 3\)"):
        F.trajectory_matching_loss(torch.zeros(2, 3), torch.rand(2, 3), target_log_prior=torch.zeros(2, 2))


def test_non_finite_prior_raises():
    prior = torch.zeros(2, 3)
    prior[0, 1] = float("nan")
    with pytest.raises(ValueError, match=r"target_log_prior has 1 non-finite.*\(0, 1\)"):
        F.trajectory_matching_loss(torch.zeros(2, 3), torch.rand(2, 3), target_log_prior=prior)


@pytest.mark.parametrize("beta", [-1.0, float("nan"), float("inf")])
def test_bad_beta_raises(beta):
    with pytest.raises(ValueError, match="beta must be a finite number >= 0"):
        F.trajectory_matching_loss(torch.zeros(1, 2), torch.tensor([[0.0, 1.0]]), beta=beta)


def test_wrongly_typed_beta_raises_a_type_error():
    with pytest.raises(TypeError, match=r"beta must be a real number, got True \(bool\)"):
        F.trajectory_matching_loss(torch.zeros(1, 2), torch.tensor([[0.0, 1.0]]), beta=True)


def test_diagnostics_entropies_match_torch_distributions():
    generator = torch.Generator().manual_seed(0)
    scores, rewards = torch.randn(5, 6, generator=generator), torch.randn(5, 6, generator=generator)
    rewards[2] = 0.4  # uninformative: left out of the means
    log_target = F.boltzmann_log_target(rewards, 1.5)
    informative = F.informative_groups(rewards)
    diagnostics = F.matching_diagnostics(scores, log_target, informative)
    policy = torch.distributions.Categorical(logits=scores)
    target = torch.distributions.Categorical(logits=log_target)
    torch.testing.assert_close(diagnostics["policy_entropy"], policy.entropy()[informative].mean())
    torch.testing.assert_close(diagnostics["target_entropy"], target.entropy()[informative].mean())
    torch.testing.assert_close(diagnostics["kl"], F.trajectory_matching_loss(scores, rewards, beta=1.5))
    assert math.isclose(diagnostics["frac_informative"].item(), 0.8, rel_tol=1e-6)
    uniform = F.matching_diagnostics(torch.zeros(6), torch.full((6,), -math.log(6)), torch.tensor(True))
    assert math.isclose(uniform["policy_entropy"].item(), math.log(6), rel_tol=1e-6)


@st.composite
def _surrogate_inputs(draw):
    """Off-policy log-densities (ratios inside and outside the clip range), advantages with
    some exact zeros, and path weights with padding, of random shapes, float64."""
    g, k = draw(st.integers(1, 3)), draw(st.integers(2, 6))
    length, u = draw(st.integers(1, 4)), draw(st.integers(1, 12))
    generator = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    log_prob = torch.randn(g, u, generator=generator, dtype=torch.float64)
    sample_log_prob = log_prob + draw(st.sampled_from([0.0, 0.05, 0.5])) * torch.randn(
        g, u, generator=generator, dtype=torch.float64
    )
    advantage = torch.randn(g, k, generator=generator, dtype=torch.float64)
    advantage[torch.rand(g, k, generator=generator) < 0.2] = 0.0
    index = torch.randint(0, u, (g, k, length), generator=generator)
    weight = torch.rand(g, k, length, generator=generator, dtype=torch.float64)
    weight[torch.rand(g, k, length, generator=generator) < 0.3] = 0.0
    return log_prob, sample_log_prob, advantage, index, weight


def _closed_form_surrogate_gradient(log_prob, sample_log_prob, advantage, index, weight, clip_epsilon):
    """d loss / d log_prob of the path-weighted clipped surrogate, by hand: ``-A r`` per path
    element where the unclipped branch is the minimum (ties included), 0 where the clip is,
    times ``w_il / sum_l w_il / (number of trajectories)``, summed onto the transitions."""
    expected = torch.zeros_like(log_prob)
    groups, k, length = index.shape
    for g in range(groups):
        for i in range(k):
            total = weight[g, i].sum()
            for l in range(length):
                u = index[g, i, l]
                ratio = torch.exp(log_prob[g, u] - sample_log_prob[g, u])
                unclipped = ratio * advantage[g, i]
                clipped = ratio.clamp(1 - clip_epsilon, 1 + clip_epsilon) * advantage[g, i]
                slope = -unclipped if unclipped <= clipped else 0.0
                if total > 0:
                    expected[g, u] += slope * weight[g, i, l] / (total * groups * k)
    return expected


@given(_surrogate_inputs(), st.sampled_from([1e-4, 0.2, 1.0]))
def test_group_relative_policy_gradient_equals_the_closed_form(inputs, clip_epsilon):
    log_prob, sample_log_prob, advantage, index, weight = inputs
    leaf = log_prob.clone().requires_grad_(True)
    F.group_relative_policy_loss(leaf, sample_log_prob, advantage, index, weight, clip_epsilon).backward()
    expected = _closed_form_surrogate_gradient(log_prob, sample_log_prob, advantage, index, weight, clip_epsilon)
    torch.testing.assert_close(leaf.grad, expected, atol=1e-12, rtol=1e-10)


def test_group_relative_policy_gradient_on_the_clip_boundary_and_beyond():
    # One transition per trajectory, A = +1 / -1: beyond 1 + e only the negative advantage keeps
    # its gradient (-A r), on the boundary itself both do, inside both do.
    epsilon = 0.25
    for ratio, expected in [(1.5, [0.0, 1.5]), (1.25, [-1.25, 1.25]), (1.1, [-1.1, 1.1]), (0.5, [-0.5, 0.0])]:
        log_prob = torch.log(torch.tensor([[ratio, ratio]], dtype=torch.float64)).requires_grad_(True)
        F.group_relative_policy_loss(log_prob, torch.zeros(1, 2, dtype=torch.float64),
                                     torch.tensor([[1.0, -1.0]], dtype=torch.float64),
                                     torch.tensor([[[0], [1]]]), torch.ones(1, 2, 1, dtype=torch.float64),
                                     epsilon).backward()
        torch.testing.assert_close(log_prob.grad, torch.tensor([expected], dtype=torch.float64) / 2)
