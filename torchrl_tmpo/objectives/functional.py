"""Tensor math of group-relative trajectory objectives.

Pure functions on plain tensors: no ``nn.Module``, no TensorDict. The last
dimension of every ``[..., K]`` tensor holds the K members (trajectories) of a
group; all leading dimensions index groups.

The trajectory-matching objective of Uni-TMPO, for one group::

    R~_i = (R_i - mean R) / (std R + eps)        population std
    q    = softmax(beta * R~)                    reward-induced target (detached)
    p    = softmax(s)                            policy-induced, from trajectory scores
    KL(q || p),  d KL / d s_i = p_i - q_i

averaged over the *informative* groups (``max R - min R > reward_eps``).

Group statistics (standardization, softmaxes, KL, surrogate ratios) are computed in
float32 or wider whatever the input dtype: half-precision inputs are upcast inside,
and gradients flow back to them in their own dtype. Integer and boolean rewards are
treated as floats.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from torchrl_tmpo.checks import non_finite_check as _non_finite_check, raise_first_failure as _raise_first_failure

__all__ = [
    "check_group_inputs",
    "statistics_dtype",
    "group_standardize",
    "group_advantage",
    "informative_groups",
    "kl_penalized_rewards",
    "indistinguishable_groups",
    "boltzmann_log_target",
    "boltzmann_target",
    "trajectory_matching_kl",
    "trajectory_matching_loss",
    "trajectory_credit",
    "transition_credit",
    "path_scores",
    "gather_path",
    "used_transitions",
    "masked_mean",
    "clipped_surrogate",
    "group_relative_policy_loss",
    "group_relative_policy_credit",
    "gaussian_kl",
    "categorical_entropy",
    "matching_diagnostics",
    "MatchingTerms",
    "matching_terms",
    "terms_from_log_target",
    "credit_from_terms",
    "diagnostics_from_terms",
    "standardized_target_fixed_point",
]


def statistics_dtype(*tensors: Tensor | None) -> torch.dtype:
    """The dtype group statistics are computed in: float32 or wider.

    Half precision breaks them: ``1e-8`` underflows to 0 in float16, so a constant
    group's ``std + eps`` is 0, and bfloat16 keeps 8 bits of mantissa. Integer and bool
    tensors count as the default float dtype.

    Examples:
        >>> statistics_dtype(torch.zeros(2, dtype=torch.float16), torch.zeros(2, dtype=torch.bfloat16))
        torch.float32
        >>> statistics_dtype(torch.zeros(2, dtype=torch.float64), None)
        torch.float64
    """
    dtype = torch.float32
    for tensor in tensors:
        if tensor is not None:
            dtype = torch.promote_types(
                dtype, tensor.dtype if tensor.is_floating_point() else torch.get_default_dtype()
            )
    return dtype


_FINITE_INPUTS = "rewards and scores must be finite"


def check_group_inputs(
    rewards: Tensor,
    scores: Tensor | None = None,
    *,
    reward_name: str = "rewards",
    score_name: str = "scores",
) -> None:
    """Validates the ``[..., K]`` reward (and score) tensors of trajectory groups.

    Args:
        rewards: episode rewards, shape ``[*groups, K]``.
        scores: trajectory scores, same shape as ``rewards`` (optional).
        reward_name: how the error messages call ``rewards`` (e.g. its TensorDict key).
        score_name: how the error messages call ``scores``.

    Raises:
        ValueError: if a group has fewer than two members, the shapes differ, or a
            value is NaN or infinite. The message names the tensor, its shape and
            the first offending index.

    Examples:
        >>> check_group_inputs(torch.tensor([[0.0, 1.0]]))
        >>> check_group_inputs(torch.tensor([[0.0]]), reward_name="episode_reward")
        Traceback (most recent call last):
        ...
        ValueError: episode_reward has shape (1, 1): a group needs K >= 2 members along the last dimension.
    """
    if rewards.ndim == 0 or rewards.shape[-1] < 2:
        raise ValueError(
            f"{reward_name} has shape {tuple(rewards.shape)}: a group needs K >= 2 "
            "members along the last dimension."
        )
    if scores is not None and scores.shape != rewards.shape:
        raise ValueError(
            f"{score_name} has shape {tuple(scores.shape)} but {reward_name} has shape "
            f"{tuple(rewards.shape)}; both must be [*groups, K]."
        )
    checks = [_non_finite_check(rewards, reward_name, _FINITE_INPUTS)]
    if scores is not None:
        checks.append(_non_finite_check(scores, score_name, _FINITE_INPUTS))
    _raise_first_failure(checks)  # one host sync for both tensors


def _check_prior(log_prior: Tensor | None, rewards: Tensor) -> None:
    if log_prior is None:
        return
    if log_prior.shape != rewards.shape:
        raise ValueError(
            f"target_log_prior has shape {tuple(log_prior.shape)} but rewards has shape {tuple(rewards.shape)}."
        )
    _raise_first_failure([_non_finite_check(log_prior, "target_log_prior", "the target's log-prior must be finite")])


def _check_beta(beta: float | Tensor) -> None:
    beta_tensor = torch.as_tensor(beta)
    if beta_tensor.numel() != 1 or not torch.isfinite(beta_tensor) or beta_tensor < 0:
        raise ValueError(f"beta must be a finite scalar >= 0, got {beta!r}.")


def _check_eps(value: float, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}.")


def group_standardize(rewards: Tensor, eps: float = 1e-8) -> Tensor:
    """Standardizes rewards within each group: ``(R - mean) / (std + eps)``.

    The standard deviation is the population one (``correction=0``), as in the
    paper and Flow-GRPO. A constant group maps to exact zeros, even when its mean
    is not representable (computed naively, a one-ulp rounding error of the mean
    divided by ``0 + eps`` would give values of order 1). Computed in float32 or
    wider (:func:`statistics_dtype`).

    Args:
        rewards: shape ``[*groups, K]``.
        eps: added to the standard deviation.

    Returns:
        Tensor of the same shape, in the rewards' dtype (the default float dtype for
        integer or boolean rewards).

    Examples:
        >>> group_standardize(torch.tensor([[1.0, 3.0], [2.0, 2.0]]))
        tensor([[-1.,  1.],
                [ 0.,  0.]])
        >>> group_standardize(torch.full((1, 4), 0.7)).abs().max().item()
        0.0
    """
    standardized = _standardize(rewards, eps)
    return standardized.to(rewards.dtype) if rewards.is_floating_point() else standardized


def _standardize(rewards: Tensor, eps: float) -> Tensor:
    """:func:`group_standardize` in :func:`statistics_dtype`."""
    rewards = rewards.to(statistics_dtype(rewards))
    # Deviations from one member first: they are exactly 0 in a constant group, so its mean
    # and std are exactly 0 too (no rounding error left to blow up), and large common
    # offsets cancel before the sums.
    shifted = rewards - rewards[..., :1]
    centered = shifted - shifted.mean(-1, keepdim=True)
    denominator = shifted.std(-1, correction=0, keepdim=True) + eps
    # eps = 0 on a constant group: 0 / 1, not 0 / 0.
    return centered / torch.where(denominator > 0, denominator, torch.ones_like(denominator))


def group_advantage(rewards: Tensor, eps: float = 1e-8, reward_eps: float = 1e-6) -> Tensor:
    """Standardized rewards of informative groups, exactly 0 on the others.

    The group-relative advantage both losses use: ``group_standardize(R)`` where
    ``max R - min R > reward_eps`` (:func:`informative_groups`) and 0 elsewhere, so a
    group whose rewards differ only by rounding noise pushes nothing. In
    :func:`statistics_dtype`.

    Args:
        rewards: shape ``[*groups, K]``.
        eps: standardization epsilon, added to the standard deviation.
        reward_eps: informative-group threshold.

    Returns:
        Tensor of shape ``[*groups, K]``.

    Examples:
        >>> group_advantage(torch.tensor([[1.0, 3.0], [2.0, 2.0 + 1e-7]]))
        tensor([[-1.,  1.],
                [ 0.,  0.]])
    """
    return _advantage(rewards, eps, informative_groups(rewards, reward_eps))


def _advantage(rewards: Tensor, eps: float, informative: Tensor) -> Tensor:
    """:func:`group_advantage` given the ``[*groups]`` informative mask (computed once by the caller)."""
    standardized = _standardize(rewards, eps)
    return torch.where(informative.unsqueeze(-1), standardized, torch.zeros_like(standardized))


def kl_penalized_rewards(
    rewards: Tensor, sample_scores: Tensor, reference_scores: Tensor, coeff: float | Tensor
) -> Tensor:
    """Rewards with the path KL to a reference folded in: ``R - coeff * (s_old - s_ref)``.

    The KL-in-reward form of KL-regularized reward maximization (as in RLHF's PPO):
    ``s_old - s_ref`` is a one-sample estimate of ``KL(pi_old || pi_ref)`` over the
    trajectory's stochastic transitions, so maximizing the penalized reward maximizes
    ``E[R] - coeff * KL(pi || pi_ref)``, whose optimum is ``pi ∝ pi_ref exp(R / coeff)``:
    the fixed point of the anchored matching target with ``beta = 1 / coeff`` on raw
    rewards. Computed in :func:`statistics_dtype`; the result is detached (a reward).

    Args:
        rewards: ``[*groups, K]``.
        sample_scores: ``[*groups, K]`` path scores under the sampling policy (recorded).
        reference_scores: ``[*groups, K]`` path scores under the reference policy.
        coeff: the KL coefficient (>= 0).

    Returns:
        Tensor of shape ``[*groups, K]``.

    Examples:
        >>> kl_penalized_rewards(torch.tensor([[1.0, 0.5]]), torch.tensor([[-2.0, -1.0]]),
        ...                      torch.tensor([[-3.0, -1.0]]), 0.1)
        tensor([[0.9000, 0.5000]])
    """
    dtype = statistics_dtype(rewards, sample_scores, reference_scores)
    log_ratio = sample_scores.detach().to(dtype) - reference_scores.detach().to(dtype)
    return rewards.detach().to(dtype) - coeff * log_ratio


def informative_groups(rewards: Tensor, reward_eps: float = 1e-6) -> Tensor:
    """Which groups carry a preference: ``max R - min R > reward_eps``.

    Args:
        rewards: shape ``[*groups, K]``.
        reward_eps: the threshold epsilon_R of the paper.

    Returns:
        Boolean tensor of shape ``[*groups]``.

    Examples:
        >>> informative_groups(torch.tensor([[0.0, 1.0], [0.5, 0.5]]))
        tensor([ True, False])
        >>> informative_groups(torch.tensor([[0, 1], [1, 1]]))  # integer rewards count as floats
        tensor([ True, False])
    """
    rewards = rewards.to(statistics_dtype(rewards))
    return (rewards.amax(-1) - rewards.amin(-1)) > reward_eps


def indistinguishable_groups(
    scores: Tensor, rewards: Tensor, reward_eps: float = 1e-6, score_rtol: float = 1e-5
) -> Tensor:
    """Groups whose K trajectories look like copies of one another.

    Uninformative (``max R - min R <= reward_eps``) *and* with scores equal up to
    ``score_rtol`` relative to their magnitude (at least 1). K stochastic trajectories
    are never that alike; K copies of one are what a policy sampling deterministically
    produces (e.g. a TorchRL ``ProbabilisticActor`` left in a deterministic exploration
    mode), and such groups carry no learning signal.

    Args:
        scores: trajectory scores ``[*groups, K]``.
        rewards: rewards ``[*groups, K]``.
        reward_eps: informative-group threshold.
        score_rtol: relative tolerance on the within-group score spread.

    Returns:
        Boolean tensor of shape ``[*groups]``.

    Examples:
        >>> rewards = torch.ones(2, 3)
        >>> indistinguishable_groups(torch.tensor([[-4.0, -4.0, -4.0], [-4.0, -3.0, -5.0]]), rewards)
        tensor([ True, False])
    """
    return _indistinguishable(scores, informative_groups(rewards, reward_eps), score_rtol)


def _indistinguishable(scores: Tensor, informative: Tensor, score_rtol: float = 1e-5) -> Tensor:
    """:func:`indistinguishable_groups` given the ``[*groups]`` informative mask."""
    scores = scores.detach().to(statistics_dtype(scores))
    spread = scores.amax(-1) - scores.amin(-1)
    scale = scores.abs().amax(-1).clamp_min(1.0)
    return ~informative & (spread <= score_rtol * scale)


def boltzmann_log_target(
    rewards: Tensor,
    beta: float | Tensor,
    eps: float = 1e-8,
    log_prior: Tensor | None = None,
    standardize: bool = True,
) -> Tensor:
    """Log of the reward-induced target, ``log_softmax(beta * group_standardize(R) [+ log_prior])``.

    Detached: rewards never carry gradients into the objective. ``log_prior``
    (``[*groups, K]``, optional) tilts the target, e.g. ``s_ref - s_old`` for a
    target anchored to a reference policy. ``standardize=False`` uses the raw
    rewards, ``softmax(beta * R)``: beta is then an explicit inverse temperature in
    reward units instead of one relative to the group's spread. In
    :func:`statistics_dtype`.

    Examples:
        >>> boltzmann_log_target(torch.tensor([0.0, 0.0]), beta=3.0).exp()
        tensor([0.5000, 0.5000])
    """
    return _log_target(rewards, beta, eps, log_prior, standardize)


def _log_target(
    rewards: Tensor,
    beta: float | Tensor,
    eps: float,
    log_prior: Tensor | None,
    standardize: bool,
    informative: Tensor | None = None,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """:func:`boltzmann_log_target`; with the ``[*groups]`` mask ``informative``, uninformative
    groups get reward logits 0 (a target equal to the prior alone): the losses' rule, as in
    :func:`group_advantage`. The mask is a tensor computed once by the caller, not a threshold
    re-applied here."""
    dtype = dtype or statistics_dtype(rewards, log_prior)
    rewards = rewards.detach().to(dtype)
    reward_logits = _standardize(rewards, eps) if standardize else rewards
    if informative is not None:
        reward_logits = torch.where(informative.unsqueeze(-1), reward_logits, torch.zeros_like(reward_logits))
    logits = beta * reward_logits
    if log_prior is not None:
        logits = logits + log_prior.detach().to(dtype)
    return torch.log_softmax(logits, dim=-1)


def boltzmann_target(rewards: Tensor, beta: float | Tensor, eps: float = 1e-8) -> Tensor:
    """Reward-induced target ``q = softmax(beta * group_standardize(R))``.

    Args:
        rewards: shape ``[*groups, K]``.
        beta: inverse temperature (>= 0); 0 gives the uniform target.
        eps: standardization epsilon.

    Returns:
        Tensor ``q`` of shape ``[*groups, K]``, rows summing to one, in
        :func:`statistics_dtype`.

    Examples:
        >>> q = boltzmann_target(torch.tensor([0.0, 1.0]), beta=1.0)
        >>> [round(v, 4) for v in q.tolist()]
        [0.1192, 0.8808]
    """
    return boltzmann_log_target(rewards, beta, eps).exp()


class MatchingTerms(NamedTuple):
    """Per-group pieces of the matching objective, computed once (:func:`matching_terms`).

    Attributes:
        kl: ``[*groups]`` KL(q || p).
        informative: ``[*groups]`` boolean mask of the groups that enter the loss.
        log_target: ``[*groups, K]`` log q (detached).
        log_policy: ``[*groups, K]`` log p = log_softmax(scores).
    """

    kl: Tensor
    informative: Tensor
    log_target: Tensor
    log_policy: Tensor


def matching_terms(
    scores: Tensor,
    rewards: Tensor,
    beta: float | Tensor = 1.0,
    reward_eps: float = 1e-6,
    target_log_prior: Tensor | None = None,
    standardize: bool = True,
    *,
    standardize_eps: float = 1e-8,
    uniform_uninformative: bool = False,
) -> MatchingTerms:
    """The matching objective's per-group terms, *without input validation*.

    For callers that validated their inputs once already (the losses); the public
    functions below validate, then call this. Everything is computed in
    :func:`statistics_dtype`; gradients flow back to ``scores`` in their own dtype.

    Args:
        scores, rewards, beta, reward_eps, target_log_prior, standardize: as in
            :func:`trajectory_matching_kl`.
        standardize_eps: standardization epsilon (added to the group's std).
        uniform_uninformative: give uninformative groups the reward-free target
            (``softmax(target_log_prior)``, uniform without a prior), as the losses do;
            such groups never enter the loss either way.

    Returns:
        :class:`MatchingTerms`.

    Examples:
        >>> terms = matching_terms(torch.zeros(1, 2), torch.tensor([[0.0, 1.0]]))
        >>> round(terms.kl.item(), 4), terms.informative.tolist()
        (0.3278, [True])
    """
    dtype = statistics_dtype(scores, rewards, target_log_prior)
    informative = informative_groups(rewards, reward_eps)
    log_target = _log_target(
        rewards, beta, standardize_eps, target_log_prior, standardize,
        informative if uniform_uninformative else None, dtype,
    )
    return terms_from_log_target(scores, log_target, informative)


def terms_from_log_target(scores: Tensor, log_target: Tensor, informative: Tensor) -> MatchingTerms:
    """The matching terms from an already computed log-target: tensors in, no configuration.

    What :func:`matching_terms` does once the target is known; the losses compute the
    target once per forward and pass it here, so the KL, the credit
    (:func:`credit_from_terms`) and the diagnostics (:func:`diagnostics_from_terms`) share
    it. Computed in the wider of ``log_target``'s dtype and :func:`statistics_dtype`.

    Args:
        scores: ``[*groups, K]`` trajectory scores (differentiable).
        log_target: ``[*groups, K]`` log q (detached inside), e.g. from
            :func:`boltzmann_log_target`.
        informative: ``[*groups]`` boolean mask of the groups that enter the loss.

    Returns:
        :class:`MatchingTerms`.

    Examples:
        >>> rewards = torch.tensor([[0.0, 1.0]])
        >>> terms = terms_from_log_target(torch.zeros(1, 2), boltzmann_log_target(rewards, 1.0),
        ...                               informative_groups(rewards))
        >>> round(terms.kl.item(), 4)
        0.3278
    """
    log_target = log_target.detach()
    dtype = torch.promote_types(statistics_dtype(scores), log_target.dtype)
    log_target = log_target.to(dtype)
    log_policy = torch.log_softmax(scores.to(dtype), dim=-1)
    # exp(log_target) underflows to exactly 0 at extreme beta; 0 * finite stays 0.
    kl = (log_target.exp() * (log_target - log_policy)).sum(-1)
    return MatchingTerms(kl, informative, log_target, log_policy)


def _validate_matching_inputs(scores, rewards, beta, target_log_prior) -> None:
    check_group_inputs(rewards, scores)
    _check_prior(target_log_prior, rewards)
    _check_beta(beta)


def trajectory_matching_kl(
    scores: Tensor,
    rewards: Tensor,
    beta: float | Tensor = 1.0,
    reward_eps: float = 1e-6,
    target_log_prior: Tensor | None = None,
    standardize: bool = True,
    *,
    standardize_eps: float = 1e-8,
) -> tuple[Tensor, Tensor]:
    """Per-group forward KL(q || softmax(scores)) and the informative mask.

    Computed with log-softmax on both sides in float32 or wider, so it stays finite
    for any finite scores and temperatures in every input dtype (tested up to
    ``beta=1e4`` and scores of ``1e6``, 6e4 in float16).

    Args:
        scores: trajectory scores ``s``, shape ``[*groups, K]`` (differentiable).
        rewards: episode rewards, same shape (detached inside).
        beta: inverse temperature of the target.
        reward_eps: informative-group threshold.
        target_log_prior: optional ``[*groups, K]`` added to the target's logits.
        standardize: standardize rewards within groups (the paper) or use them raw.
        standardize_eps: standardization epsilon (added to the group's std).

    Returns:
        ``(kl, informative)``, both of shape ``[*groups]``.

    Raises:
        ValueError: on K < 2, mismatched shapes, non-finite inputs or a bad beta.

    Examples:
        >>> kl, informative = trajectory_matching_kl(
        ...     torch.tensor([[0.0, 0.0]]), torch.tensor([[0.0, 1.0]]), beta=1.0)
        >>> round(kl.item(), 4), informative.tolist()
        (0.3278, [True])
    """
    _validate_matching_inputs(scores, rewards, beta, target_log_prior)
    terms = matching_terms(
        scores, rewards, beta, reward_eps, target_log_prior, standardize, standardize_eps=standardize_eps
    )
    return terms.kl, terms.informative


def trajectory_matching_loss(
    scores: Tensor,
    rewards: Tensor,
    beta: float | Tensor = 1.0,
    reward_eps: float = 1e-6,
    target_log_prior: Tensor | None = None,
    standardize: bool = True,
    *,
    standardize_eps: float = 1e-8,
) -> Tensor:
    """Mean KL(q || p) over the informative groups (the paper's L_TM).

    Exactly 0, with a zero gradient, when no group is informative, in every dtype.

    Examples:
        >>> scores = torch.zeros(2, 3, requires_grad=True)
        >>> loss = trajectory_matching_loss(scores, torch.ones(2, 3))
        >>> loss.backward()
        >>> loss.item(), scores.grad.abs().sum().item()
        (0.0, 0.0)
    """
    kl, informative = trajectory_matching_kl(
        scores, rewards, beta, reward_eps, target_log_prior, standardize, standardize_eps=standardize_eps
    )
    return masked_mean(kl, informative)


def trajectory_credit(
    scores: Tensor,
    rewards: Tensor,
    beta: float | Tensor = 1.0,
    reward_eps: float = 1e-6,
    target_log_prior: Tensor | None = None,
    standardize: bool = True,
    *,
    standardize_eps: float = 1e-8,
) -> Tensor:
    """Closed-form gradient of :func:`trajectory_matching_loss` w.r.t. the scores.

    ``(p_i - q_i) / |valid|`` on informative groups and 0 elsewhere. Detached.

    Examples:
        >>> trajectory_credit(torch.zeros(1, 2), torch.tensor([[0.0, 1.0]]))
        tensor([[ 0.3808, -0.3808]])
    """
    _validate_matching_inputs(scores, rewards, beta, target_log_prior)
    terms = matching_terms(
        scores.detach(), rewards, beta, reward_eps, target_log_prior, standardize, standardize_eps=standardize_eps
    )
    return credit_from_terms(terms)


def credit_from_terms(terms: MatchingTerms) -> Tensor:
    """``(p - q) / |valid|`` on informative groups, 0 elsewhere, from :func:`matching_terms`. Detached.

    Examples:
        >>> credit_from_terms(matching_terms(torch.zeros(1, 2), torch.tensor([[0.0, 1.0]])))
        tensor([[ 0.3808, -0.3808]])
    """
    difference = (terms.log_policy.detach().exp() - terms.log_target.exp())
    difference = torch.where(terms.informative.unsqueeze(-1), difference, torch.zeros_like(difference))
    return difference / terms.informative.sum().clamp_min(1)


def transition_credit(
    score_credit: Tensor,
    path_index: Tensor,
    path_weight: Tensor,
    num_transitions: int,
) -> Tensor:
    """Spreads trajectory credit onto the transitions that make up each path.

    ``credit_u = sum_i sum_l [path_index[i, l] == u] * path_weight[i, l] * score_credit_i``:
    the exact gradient of the loss w.r.t. each transition's log-density (the
    ``w_{i,u} (p_i - q_i) / |valid|`` of the paper, summed over the trajectories
    that share ``u``).

    Args:
        score_credit: ``[*groups, K]``, e.g. from :func:`trajectory_credit`.
        path_index: ``[*groups, K, L]`` long, indices into the group's U transitions.
        path_weight: ``[*groups, K, L]``, w_{i,u} (0 for padding).
        num_transitions: U.

    Returns:
        Tensor of shape ``[*groups, U]``.

    Examples:
        >>> credit = torch.tensor([[0.5, -0.5]])
        >>> index = torch.tensor([[[0, 1], [0, 2]]])   # transition 0 is shared
        >>> transition_credit(credit, index, torch.ones(1, 2, 2), 3)
        tensor([[ 0.0000,  0.5000, -0.5000]])
    """
    return _scatter_to_transitions(score_credit.unsqueeze(-1) * path_weight, path_index, num_transitions)


def _scatter_to_transitions(contribution: Tensor, path_index: Tensor, num_transitions: int) -> Tensor:
    """Sums ``[*groups, K, L]`` per-path-element values onto the ``[*groups, U]`` transitions."""
    contribution = contribution.expand(path_index.shape)
    flat_shape = (*path_index.shape[:-2], -1)
    out = contribution.new_zeros(*path_index.shape[:-2], num_transitions)
    return out.scatter_add(-1, path_index.reshape(flat_shape), contribution.reshape(flat_shape))


def path_scores(
    transition_log_prob: Tensor, path_index: Tensor, path_weight: Tensor
) -> Tensor:
    """Trajectory scores ``s_i = sum_l path_weight[i, l] * log_prob[path_index[i, l]]``.

    Args:
        transition_log_prob: ``[*groups, U]`` log-densities of the unique transitions.
        path_index: ``[*groups, K, L]`` long.
        path_weight: ``[*groups, K, L]``.

    Returns:
        Tensor of shape ``[*groups, K]``, accumulated in :func:`statistics_dtype` (a sum
        of half-precision log-densities overflows and rounds early).

    Examples:
        >>> log_prob = torch.tensor([[-1.0, -2.0, -3.0]])
        >>> index = torch.tensor([[[0, 1], [0, 2]]])
        >>> path_scores(log_prob, index, torch.ones(1, 2, 2))
        tensor([[-3., -4.]])
    """
    dtype = statistics_dtype(transition_log_prob, path_weight)
    return (gather_path(transition_log_prob, path_index).to(dtype) * path_weight.to(dtype)).sum(-1)


def gather_path(transition_values: Tensor, path_index: Tensor) -> Tensor:
    """Reads per-transition values ``[*groups, U]`` along each path: ``[*groups, K, L]``.

    One gather over the flattened ``[*groups, K * L]`` index: forward and backward cost
    O(G K L). (Gathering from the values expanded to ``[*groups, K, U]`` made the backward
    materialize a ``[*groups, K, U]`` gradient, O(G K^2 L) for independent trajectories.)

    Examples:
        >>> gather_path(torch.tensor([[10.0, 20.0, 30.0]]), torch.tensor([[[0, 1], [0, 2]]]))
        tensor([[[10., 20.],
                 [10., 30.]]])
    """
    return transition_values.gather(-1, path_index.flatten(-2)).unflatten(-1, path_index.shape[-2:])


def used_transitions(path_index: Tensor, path_weight: Tensor, num_transitions: int) -> Tensor:
    """Boolean ``[*groups, U]``: transitions referenced with a non-zero weight.

    Examples:
        >>> used_transitions(torch.tensor([[[0, 1]]]), torch.tensor([[[1.0, 0.0]]]), 3)
        tensor([[ True, False, False]])
    """
    referenced = transition_credit(
        torch.ones(path_index.shape[:-1], dtype=path_weight.dtype, device=path_weight.device),
        path_index,
        (path_weight != 0).to(path_weight.dtype),
        num_transitions,
    )
    return referenced > 0


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` where ``mask`` is true; 0 (with a zero gradient) if it never is.

    Examples:
        >>> masked_mean(torch.tensor([1.0, 2.0, float("nan")]), torch.tensor([True, True, False]))
        tensor(1.5000)
    """
    return torch.where(mask, values, torch.zeros_like(values)).sum() / mask.sum().clamp_min(1)


def clipped_surrogate(
    log_prob: Tensor, old_log_prob: Tensor, advantage: Tensor, clip_epsilon: float
) -> tuple[Tensor, Tensor]:
    """PPO's clipped surrogate, per element: ``-min(r A, clip(r, 1-e, 1+e) A)``.

    Args:
        log_prob: log-densities under the current parameters.
        old_log_prob: log-densities recorded at sampling time (detached inside).
        advantage: broadcastable to ``log_prob``.
        clip_epsilon: the clip range e.

    Returns:
        ``(loss, ratio)``, elementwise.

    Examples:
        >>> loss, ratio = clipped_surrogate(torch.zeros(2), torch.zeros(2), torch.tensor([1.0, -1.0]), 0.2)
        >>> loss, ratio
        (tensor([-1.,  1.]), tensor([1., 1.]))
    """
    ratio = torch.exp(log_prob - old_log_prob.detach())
    unclipped = ratio * advantage
    clipped = ratio.clamp(1.0 - clip_epsilon, 1.0 + clip_epsilon) * advantage
    return -torch.minimum(unclipped, clipped), ratio


def group_relative_policy_loss(
    log_prob: Tensor,
    sample_log_prob: Tensor,
    advantage: Tensor,
    path_index: Tensor,
    path_weight: Tensor,
    clip_epsilon: float | Tensor,
) -> Tensor:
    """Flow-GRPO's objective: the path-weighted clipped surrogate, averaged over trajectories.

    ``mean_i [ sum_l w_il * max(-A_i r_il, -A_i clip(r_il, 1-e, 1+e)) / sum_l w_il ]`` with
    ``r_il = exp(log_prob[u] - sample_log_prob[u])`` for the transition ``u = path_index[i, l]``.
    Ratios and surrogate are computed in :func:`statistics_dtype`; gradients flow back
    to ``log_prob`` in its own dtype.

    Args:
        log_prob: ``[*groups, U]`` log-densities under the current parameters.
        sample_log_prob: ``[*groups, U]`` log-densities recorded at sampling time (detached).
        advantage: ``[*groups, K]``, e.g. from :func:`group_advantage`.
        path_index: ``[*groups, K, L]`` long.
        path_weight: ``[*groups, K, L]``; every trajectory needs a positive total weight
            (one without contributes 0).
        clip_epsilon: the clip range e.

    Returns:
        Scalar loss.

    Examples:
        >>> index, weight = torch.tensor([[[0], [1]]]), torch.ones(1, 2, 1)
        >>> group_relative_policy_loss(torch.zeros(1, 2), torch.zeros(1, 2), torch.tensor([[1.0, -1.0]]),
        ...                            index, weight, 0.2)  # on-policy: -mean A = 0
        tensor(0.)
    """
    dtype = statistics_dtype(log_prob, sample_log_prob, advantage, path_weight)
    terms, _ = clipped_surrogate(
        gather_path(log_prob, path_index).to(dtype),
        gather_path(sample_log_prob, path_index).to(dtype),
        advantage.to(dtype).unsqueeze(-1),
        clip_epsilon,
    )
    weight = path_weight.to(dtype)
    per_trajectory = (terms * weight).sum(-1) / _total_path_weight(weight)
    return per_trajectory.mean()


def _total_path_weight(weight: Tensor) -> Tensor:
    """``sum_l w_il`` per trajectory, 1 where it is 0 (such a trajectory contributes 0)."""
    total_weight = weight.sum(-1)
    return torch.where(total_weight > 0, total_weight, torch.ones_like(total_weight))


def group_relative_policy_credit(
    log_prob: Tensor,
    sample_log_prob: Tensor,
    advantage: Tensor,
    path_index: Tensor,
    path_weight: Tensor,
    clip_epsilon: float | Tensor,
) -> Tensor:
    """Closed-form gradient of :func:`group_relative_policy_loss` w.r.t. ``log_prob``. Detached.

    The clipped surrogate is not linear in ``log_prob``, but its derivative per path element
    is known once the ratios are: ``d/dl -min(r A, clip(r, 1-e, 1+e) A) = -A r`` where the
    unclipped branch is the minimum (ties included: inside the clip range both branches
    agree) and 0 where the clipped one is. Weighted by ``w_il / sum_l w_il / (number of
    trajectories)`` and summed over the path elements that read each transition. It is what
    the two-pass (``micro_batch``) gradient of ``FlowGRPOLoss`` multiplies each
    transition's recomputed ``log_prob`` by.

    Args:
        log_prob, sample_log_prob, advantage, path_index, path_weight, clip_epsilon: as in
            :func:`group_relative_policy_loss`.

    Returns:
        Tensor of shape ``[*groups, U]``, in :func:`statistics_dtype`.

    Examples:
        >>> index, weight = torch.tensor([[[0], [1]]]), torch.ones(1, 2, 1)
        >>> group_relative_policy_credit(torch.zeros(1, 2), torch.zeros(1, 2), torch.tensor([[1.0, -1.0]]),
        ...                              index, weight, 0.2)  # on-policy: -A / (G K)
        tensor([[-0.5000,  0.5000]])
    """
    dtype = statistics_dtype(log_prob, sample_log_prob, advantage, path_weight)
    log_prob, sample_log_prob = log_prob.detach(), sample_log_prob.detach()
    ratio = torch.exp(gather_path(log_prob, path_index).to(dtype) - gather_path(sample_log_prob, path_index).to(dtype))
    advantage = advantage.detach().to(dtype).unsqueeze(-1)
    unclipped = ratio * advantage
    clipped = ratio.clamp(1.0 - clip_epsilon, 1.0 + clip_epsilon) * advantage
    # Where the clipped branch is strictly smaller, the clamp is active: zero derivative.
    slope = torch.where(unclipped <= clipped, -unclipped, torch.zeros_like(unclipped))
    weight = path_weight.to(dtype)
    num_trajectories = max(path_index.shape[:-1].numel(), 1)
    contribution = slope * weight / (_total_path_weight(weight).unsqueeze(-1) * num_trajectories)
    return _scatter_to_transitions(contribution, path_index, log_prob.shape[-1])


def gaussian_kl(mean: Tensor, std: Tensor, ref_mean: Tensor, ref_std: Tensor) -> Tensor:
    """Elementwise KL(N(mean, std^2) || N(ref_mean, ref_std^2)).

    For equal stds this is ``(mean - ref_mean)^2 / (2 std^2)``.

    Examples:
        >>> gaussian_kl(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(0.0), torch.tensor(2.0))
        tensor(0.1250)
    """
    variance_ratio = (std / ref_std) ** 2
    return 0.5 * (variance_ratio + ((mean - ref_mean) / ref_std) ** 2 - 1.0 - torch.log(variance_ratio))


def categorical_entropy(log_prob: Tensor) -> Tensor:
    """Entropy (nats) of categorical distributions given by their log-probabilities.

    Examples:
        >>> round(categorical_entropy(torch.log(torch.full((4,), 0.25))).item(), 4) == round(math.log(4), 4)
        True
    """
    return -(log_prob.exp() * log_prob).sum(-1)


def matching_diagnostics(
    scores: Tensor,
    rewards: Tensor,
    beta: float | Tensor = 1.0,
    reward_eps: float = 1e-6,
    target_log_prior: Tensor | None = None,
    standardize: bool = True,
    *,
    standardize_eps: float = 1e-8,
) -> dict[str, Tensor]:
    """Detached summaries of how the policy distribution p compares to the target q.

    ``kl`` is the loss value (mean over informative groups, 0 when there are none);
    the other statistics are averaged over the informative groups (over all
    groups when none is informative).

    Returns:
        dict with ``kl``, ``frac_informative``, ``target_entropy``, ``policy_entropy``
        (nats), ``policy_max_prob`` and ``score_std`` (within-group population std).

    Examples:
        >>> d = matching_diagnostics(torch.zeros(1, 4), torch.tensor([[0.0, 0.0, 0.0, 1.0]]))
        >>> round(d["policy_entropy"].item(), 4) == round(math.log(4), 4), d["frac_informative"].item()
        (True, 1.0)
    """
    _validate_matching_inputs(scores, rewards, beta, target_log_prior)
    scores = scores.detach()
    terms = matching_terms(
        scores, rewards, beta, reward_eps, target_log_prior, standardize, standardize_eps=standardize_eps
    )
    return diagnostics_from_terms(terms, scores)


def diagnostics_from_terms(terms: MatchingTerms, scores: Tensor) -> dict[str, Tensor]:
    """:func:`matching_diagnostics` from precomputed :func:`matching_terms` (no host sync).

    Examples:
        >>> scores, rewards = torch.zeros(1, 4), torch.tensor([[0.0, 0.0, 0.0, 1.0]])
        >>> diagnostics_from_terms(matching_terms(scores, rewards), scores)["frac_informative"].item()
        1.0
    """
    informative = terms.informative
    # The informative groups, or every group when none is: selected without a host sync.
    selected = informative | ~informative.any()
    log_policy, log_target = terms.log_policy.detach(), terms.log_target.detach()
    per_group = {
        "target_entropy": categorical_entropy(log_target),
        "policy_entropy": categorical_entropy(log_policy),
        "policy_max_prob": log_policy.amax(-1).exp(),
        "score_std": scores.detach().to(log_policy.dtype).std(-1, correction=0),
    }
    out = {name: masked_mean(value, selected) for name, value in per_group.items()}
    out["kl"] = masked_mean(terms.kl.detach(), informative)
    out["frac_informative"] = informative.to(log_policy.dtype).mean()
    return out


def standardized_target_fixed_point(
    reward_values: Tensor,
    beta: float,
    base_weight: Tensor | None = None,
    iterations: int = 1000,
) -> tuple[Tensor, float]:
    """Population fixed point of matching with a *standardized* Boltzmann target.

    With K -> infinity, ``softmax(s)`` matches ``softmax(beta * R~)`` for every group
    exactly when the policy density is ``pi(x) ∝ exp(beta * R(x) / sigma)`` with
    ``sigma`` the reward std under ``pi`` itself (the mean cancels in the softmax).
    This solves ``sigma = std_pi_sigma(R)`` by iterating from the uniform policy,
    on a grid of points carrying ``base_weight`` (cell volumes; default uniform).

    Standardization makes the effective temperature adapt: as ``pi`` concentrates,
    ``sigma`` shrinks and ``beta / sigma`` grows. Above a critical beta the only
    fixed point is a collapsed one (``sigma -> 0``); it is returned as such.

    Args:
        reward_values: ``[N]`` rewards at the grid points.
        beta: inverse temperature.
        base_weight: ``[N]`` base measure of each grid point.
        iterations: fixed-point iterations.

    Returns:
        ``(weights, sigma)``: ``[N]`` probabilities of the grid points, and sigma.

    Examples:
        >>> rewards = torch.linspace(0, 1, 101)   # rewards spread evenly on [0, 1]
        >>> round(standardized_target_fixed_point(rewards, beta=0.5)[1], 4)
        0.2679
        >>> standardized_target_fixed_point(rewards, beta=1.0)[1] < 1e-12  # collapsed
        True
    """
    reward_values = reward_values.double()
    log_base = torch.zeros_like(reward_values) if base_weight is None else base_weight.double().log()
    weights = torch.softmax(log_base, 0)
    sigma = float(torch.sqrt((weights * (reward_values - (weights * reward_values).sum()) ** 2).sum()))
    for _ in range(iterations):
        if sigma < 1e-12:
            break
        weights = torch.softmax(log_base + beta * reward_values / sigma, 0)
        mean = (weights * reward_values).sum()
        sigma = float(torch.sqrt((weights * (reward_values - mean) ** 2).sum()))
    return weights, sigma
