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

Every function here is forward math only: gradients come from autograd, also for the
losses' two-pass ``micro_batch`` mode (:class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss`
differentiates the loss w.r.t. the per-transition log-densities). Group statistics
(standardization, softmaxes, KL, surrogate ratios) are computed in float32 or wider
whatever the input dtype: half-precision inputs are upcast inside, and gradients flow back
to them in their own dtype. Integer and boolean rewards are treated as floats.

:func:`trajectory_matching_loss` validates its inputs (it is the one entry point taking raw
rewards and scores); the other functions assume validated tensors, as the losses pass them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from torchrl_tmpo.checks import check_integer, check_number, non_finite_check, raise_first_failure

__all__ = [
    "group_standardize",
    "group_advantage",
    "informative_groups",
    "indistinguishable_groups",
    "kl_budget_temperature",
    "kl_penalized_rewards",
    "boltzmann_log_target",
    "gather_path",
    "path_scores",
    "used_transitions",
    "masked_mean",
    "matching_kl",
    "MatchingTarget",
    "matching_target",
    "matching_terms",
    "matching_diagnostics",
    "trajectory_matching_loss",
    "group_relative_policy_loss",
    "gaussian_kl",
    "standardized_target_fixed_point",
]


def _statistics_dtype(*tensors: Tensor | None) -> torch.dtype:
    """The dtype group statistics are computed in: float32 or wider.

    Half precision breaks them: ``1e-8`` underflows to 0 in float16, so a constant
    group's ``std + eps`` is 0, and bfloat16 keeps 8 bits of mantissa. Integer and bool
    tensors count as the default float dtype.

    Examples:
        >>> _statistics_dtype(torch.zeros(2, dtype=torch.float16), torch.zeros(2, dtype=torch.bfloat16))
        torch.float32
        >>> _statistics_dtype(torch.zeros(2, dtype=torch.float64), None)
        torch.float64
    """
    dtype = torch.float32
    for tensor in tensors:
        if tensor is not None and tensor.dtype != dtype:  # (called on every forward: equal dtypes promote to themselves)
            dtype = torch.promote_types(
                dtype, tensor.dtype if tensor.is_floating_point() else torch.get_default_dtype()
            )
    return dtype


_FINITE_INPUTS = "rewards and scores must be finite"


def _check_group_inputs(
    rewards: Tensor, scores: Tensor, log_prior: Tensor | None, beta: float | Tensor
) -> None:
    """Validates :func:`trajectory_matching_loss`'s inputs; every value check in one host sync.

    Raises:
        ValueError: if a group has fewer than two members, the shapes differ, a value is
            NaN or infinite (the message names the tensor, its shape and the first
            offending index), or ``beta`` is negative or not finite.
        TypeError: if ``beta`` is not a real number.
    """
    if rewards.ndim == 0 or rewards.shape[-1] < 2:
        raise ValueError(
            f"rewards has shape {tuple(rewards.shape)}: a group needs K >= 2 members along the last dimension."
        )
    if scores.shape != rewards.shape:
        raise ValueError(
            f"scores has shape {tuple(scores.shape)} but rewards has shape {tuple(rewards.shape)}; "
            "both must be [*groups, K]."
        )
    if log_prior is not None and log_prior.shape != rewards.shape:
        raise ValueError(
            f"target_log_prior has shape {tuple(log_prior.shape)} but rewards has shape {tuple(rewards.shape)}."
        )
    checks = [non_finite_check(rewards, "rewards", _FINITE_INPUTS), non_finite_check(scores, "scores", _FINITE_INPUTS)]
    if log_prior is not None:
        checks.append(non_finite_check(log_prior, "target_log_prior", "the target's log-prior must be finite"))
    raise_first_failure(checks)
    check_number("beta", beta, minimum=0)


def group_standardize(rewards: Tensor, eps: float = 1e-8) -> Tensor:
    """Standardizes rewards within each group: ``(R - mean) / (std + eps)``.

    The standard deviation is the population one (``correction=0``), as in the
    paper and Flow-GRPO. A constant group maps to exact zeros, even when its mean
    is not representable (computed naively, a one-ulp rounding error of the mean
    divided by ``0 + eps`` would give values of order 1). Computed in float32 or
    wider.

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
    """:func:`group_standardize` in float32 or wider."""
    rewards = _as(rewards, _statistics_dtype(rewards))
    # Deviations from one member first: they are exactly 0 in a constant group, so its mean
    # and std are exactly 0 too (no rounding error left to blow up), and large common
    # offsets cancel before the sums.
    shifted = rewards - rewards[..., :1]
    centered = shifted - shifted.mean(-1, keepdim=True)
    denominator = shifted.std(-1, correction=0, keepdim=True) + eps
    # eps = 0 on a constant group: 0 / 1, not 0 / 0.
    return centered / torch.where(denominator > 0, denominator, 1.0)


def group_advantage(
    rewards: Tensor, eps: float = 1e-8, reward_eps: float = 1e-6, *, informative: Tensor | None = None
) -> Tensor:
    """Standardized rewards of informative groups, exactly 0 on the others.

    The group-relative advantage both losses use: ``group_standardize(R)`` where
    ``max R - min R > reward_eps`` (:func:`informative_groups`) and 0 elsewhere, so a
    group whose rewards differ only by rounding noise pushes nothing. In float32 or wider.

    Args:
        rewards: shape ``[*groups, K]``.
        eps: standardization epsilon, added to the standard deviation.
        reward_eps: informative-group threshold.
        informative: the ``[*groups]`` mask of :func:`informative_groups`, when already
            computed (``reward_eps`` is then not read).

    Returns:
        Tensor of shape ``[*groups, K]``.

    Examples:
        >>> group_advantage(torch.tensor([[1.0, 3.0], [2.0, 2.0 + 1e-7]]))
        tensor([[-1.,  1.],
                [ 0.,  0.]])
    """
    if informative is None:
        informative = informative_groups(rewards, reward_eps)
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
    rewards. Computed in float32 or wider; the result is detached (a reward).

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
    dtype = _statistics_dtype(rewards, sample_scores, reference_scores)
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
    rewards = _as(rewards, _statistics_dtype(rewards))
    return (rewards.amax(-1) - rewards.amin(-1)) > reward_eps


def indistinguishable_groups(
    scores: Tensor,
    rewards: Tensor,
    reward_eps: float = 1e-6,
    score_rtol: float = 1e-5,
    *,
    informative: Tensor | None = None,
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
        informative: the ``[*groups]`` mask of :func:`informative_groups`, when already
            computed (``rewards`` and ``reward_eps`` are then not read).

    Returns:
        Boolean tensor of shape ``[*groups]``.

    Examples:
        >>> rewards = torch.ones(2, 3)
        >>> indistinguishable_groups(torch.tensor([[-4.0, -4.0, -4.0], [-4.0, -3.0, -5.0]]), rewards)
        tensor([ True, False])
    """
    if informative is None:
        informative = informative_groups(rewards, reward_eps)
    scores = scores.detach().to(_statistics_dtype(scores))
    spread = scores.amax(-1) - scores.amin(-1)
    scale = scores.abs().amax(-1).clamp_min(1.0)
    return ~informative & (spread <= score_rtol * scale)


def boltzmann_log_target(
    rewards: Tensor,
    beta: float | Tensor,
    eps: float = 1e-8,
    log_prior: Tensor | None = None,
    standardize: bool = True,
    *,
    informative: Tensor | None = None,
) -> Tensor:
    """Log of the reward-induced target, ``log_softmax(beta * group_standardize(R) [+ log_prior])``.

    Detached: rewards never carry gradients into the objective. ``log_prior``
    (``[*groups, K]``, optional) tilts the target, e.g. ``s_ref - s_old`` for a
    target anchored to a reference policy. ``standardize=False`` uses the raw
    rewards, ``softmax(beta * R)``: beta is then an explicit inverse temperature in
    reward units instead of one relative to the group's spread. Computed in the wider
    of float32 and the rewards' and prior's dtypes.

    Args:
        rewards: ``[*groups, K]``.
        beta: inverse temperature (>= 0); 0 gives the uniform target (or the prior alone).
        eps: standardization epsilon.
        log_prior: optional ``[*groups, K]`` added to the logits.
        standardize: standardize the rewards within each group (the paper) or use them raw.
        informative: optional ``[*groups]`` mask (:func:`informative_groups`): groups outside
            it get reward logits 0, a target equal to the prior alone (uniform without
            one), as the losses do. Such groups never enter the loss either way.

    Returns:
        Tensor of shape ``[*groups, K]``: each row a log-distribution.

    Examples:
        >>> boltzmann_log_target(torch.tensor([0.0, 0.0]), beta=3.0).exp()
        tensor([0.5000, 0.5000])
        >>> q = boltzmann_log_target(torch.tensor([0.0, 1.0]), beta=1.0).exp()
        >>> [round(v, 4) for v in q.tolist()]
        [0.1192, 0.8808]
        >>> rewards = torch.tensor([[0.0, 1.0], [0.5, 0.5]])
        >>> boltzmann_log_target(rewards, 1.0, informative=torch.tensor([True, False])).exp()[1]
        tensor([0.5000, 0.5000])
    """
    dtype = _statistics_dtype(rewards, log_prior)
    rewards = _as(rewards.detach(), dtype)
    reward_logits = _standardize(rewards, eps) if standardize else rewards
    if informative is not None:
        reward_logits = torch.where(informative.unsqueeze(-1), reward_logits, 0.0)
    logits = beta * reward_logits
    if log_prior is not None:
        logits = logits + _as(log_prior.detach(), dtype)
    return torch.log_softmax(logits, dim=-1)


def _log_policy(scores: Tensor, log_target: Tensor) -> tuple[Tensor, Tensor]:
    """``(log q, log p = log_softmax(s))`` in the wider of ``log_target``'s dtype and float32 or wider."""
    log_target = log_target.detach()
    dtype = torch.promote_types(_statistics_dtype(scores), log_target.dtype)
    return log_target.to(dtype), torch.log_softmax(scores.to(dtype), dim=-1)


def _kl(log_target: Tensor, log_policy: Tensor) -> Tensor:
    # exp(log_target) underflows to exactly 0 at extreme beta; 0 * finite stays 0.
    return (log_target.exp() * (log_target - log_policy)).sum(-1)


def matching_kl(scores: Tensor, log_target: Tensor) -> Tensor:
    """Per-group forward KL(q || softmax(scores)) from a log-target: tensors in, no configuration.

    Computed with log-softmax in float32 or wider (the wider of that and ``log_target``'s
    dtype), so it stays finite for any finite scores and temperatures in every input
    dtype (tested up to ``beta=1e4`` and scores of ``1e6``, 6e4 in float16). Gradients flow
    back to ``scores`` in their own dtype; ``log_target`` is detached.

    Args:
        scores: ``[*groups, K]`` trajectory scores (differentiable).
        log_target: ``[*groups, K]`` log q, e.g. from :func:`boltzmann_log_target`.

    Returns:
        Tensor of shape ``[*groups]``.

    Examples:
        >>> log_q = boltzmann_log_target(torch.tensor([[0.0, 1.0]]), beta=1.0)
        >>> round(matching_kl(torch.zeros(1, 2), log_q).item(), 4)
        0.3278
    """
    return _kl(*_log_policy(scores, log_target))


class MatchingTarget(NamedTuple):
    """A matching target and what :func:`matching_terms` needs of it alone: one batch's constants.

    They do not depend on the policy's scores, so a loss computes them once per batch
    (:func:`matching_target`) and its fast path keeps them for the later epochs over the batch.

    Attributes:
        log_target: ``[*groups, K]`` log q (detached).
        weighted_target: ``[*groups, K]`` q times each group's weight in the loss (``1 / n`` on the
            n informative groups, 0 elsewhere): the loss is ``sum(weighted_target * (log q - log p))``.
        selected: ``[*groups]`` boolean, the groups the diagnostics average over: the informative
            ones, or every group when none is.
        selected_count: how many they are (0-dim).
        target_entropy: the mean entropy (nats) of q over those groups (0-dim).
        frac_informative: the fraction of informative groups (0-dim).
    """

    log_target: Tensor
    weighted_target: Tensor
    selected: Tensor
    selected_count: Tensor
    target_entropy: Tensor
    frac_informative: Tensor


def matching_target(log_target: Tensor, informative: Tensor) -> MatchingTarget:
    """The constants of a matching target (:class:`MatchingTarget`), in ``log_target``'s dtype. No host sync.

    Args:
        log_target: ``[*groups, K]`` log q, e.g. from :func:`boltzmann_log_target` (detached here).
        informative: ``[*groups]`` boolean mask of the groups that enter the loss.

    Examples:
        >>> rewards = torch.tensor([[0.0, 1.0], [0.5, 0.5]])
        >>> target = matching_target(boltzmann_log_target(rewards, 1.0), informative_groups(rewards))
        >>> target.selected.tolist(), round(target.target_entropy.item(), 4), target.frac_informative.item()
        ([True, False], 0.3653, 0.5)
    """
    log_target = log_target.detach()
    dtype = log_target.dtype
    count = informative.sum()
    # The diagnostics average over the informative groups, or every group when none is (no host sync).
    selected = informative | (count == 0)
    selected_count = selected.sum()
    target = log_target.exp()
    entropy = -(target * log_target).sum(-1)  # _categorical_entropy, from the target computed once
    return MatchingTarget(
        log_target,
        target * (informative.to(dtype) / count.clamp_min(1)).unsqueeze(-1),
        selected,
        selected_count,
        _masked_mean(entropy, selected, selected_count),
        count.to(dtype) / max(informative.numel(), 1),
    )


def matching_terms(scores: Tensor, target: MatchingTarget) -> tuple[Tensor, dict[str, Tensor]]:
    """The matching loss and its diagnostics, from one log-softmax of the scores. No host sync.

    The loss is the mean :func:`matching_kl` over the informative groups (0 when there are none),
    differentiable w.r.t. ``scores``; the diagnostics are those of :func:`matching_diagnostics`
    (detached; ``kl`` is the loss's value). Computed in the wider of float32, the scores' and the
    target's dtypes, in few operations: on a small batch each costs more than its arithmetic.

    Args:
        scores: ``[*groups, K]`` trajectory scores (differentiable).
        target: the target's constants, :func:`matching_target`.

    Returns:
        ``(loss, diagnostics)``: a scalar, and a dict with ``target_entropy``, ``policy_entropy``,
        ``policy_max_prob``, ``score_std``, ``kl`` and ``frac_informative``.

    Examples:
        >>> rewards = torch.tensor([[0.0, 1.0]])
        >>> target = matching_target(boltzmann_log_target(rewards, 1.0), informative_groups(rewards))
        >>> scores = torch.zeros(1, 2, requires_grad=True)
        >>> loss, diagnostics = matching_terms(scores, target)
        >>> round(loss.item(), 4), round(diagnostics["policy_max_prob"].item(), 4)
        (0.3278, 0.5)
    """
    dtype = torch.promote_types(_statistics_dtype(scores), target.log_target.dtype)
    if dtype != target.log_target.dtype:
        target = MatchingTarget(*(value.to(dtype) for value in target))
    scores = _as(scores, dtype)
    log_policy = torch.log_softmax(scores, dim=-1)
    # sum_g w_g KL_g with KL_g = sum_i q_i (log q_i - log p_i): the difference first, which stays
    # accurate when p is close to q.
    loss = (target.weighted_target * (target.log_target - log_policy)).sum()
    with torch.no_grad():  # (detached without a detach: no graph is recorded here)
        policy = log_policy.exp()
        # One masked mean for the three per-group statistics of the policy.
        per_group = torch.stack([
            (policy * log_policy).sum(-1),  # minus the entropy
            policy.amax(-1),
            scores.std(-1, correction=0),
        ]).reshape(3, -1)
        means = _masked_mean(per_group, target.selected.reshape(-1), target.selected_count, dim=-1)
        # One new tensor holds every diagnostic: none shares memory with the loss or the target's constants.
        values = torch.cat([means, target.target_entropy.reshape(1), target.frac_informative.reshape(1),
                            loss.detach().reshape(1)])
        negative_entropy, policy_max_prob, score_std, target_entropy, frac_informative, kl = values.unbind()
        diagnostics = {
            "target_entropy": target_entropy,
            "policy_entropy": -negative_entropy,
            "policy_max_prob": policy_max_prob,
            "score_std": score_std,
            "kl": kl,
            "frac_informative": frac_informative,
        }
    return loss, diagnostics


def matching_diagnostics(scores: Tensor, log_target: Tensor, informative: Tensor) -> dict[str, Tensor]:
    """Detached summaries of how the policy distribution p compares to the target q.

    ``kl`` is the matching loss (the mean :func:`matching_kl` over informative groups, 0
    when there are none); the other statistics are averaged over the informative groups
    (over all groups when none is informative). No host sync. (:func:`matching_terms` with
    the target's constants.)

    Args:
        scores: ``[*groups, K]`` trajectory scores (detached inside).
        log_target: ``[*groups, K]`` log q.
        informative: ``[*groups]`` boolean mask of the groups that enter the loss.

    Returns:
        dict with ``target_entropy``, ``policy_entropy`` (nats), ``policy_max_prob``,
        ``score_std`` (within-group population std), ``kl`` and ``frac_informative``.

    Examples:
        >>> rewards = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
        >>> d = matching_diagnostics(torch.zeros(1, 4), boltzmann_log_target(rewards, 1.0),
        ...                          informative_groups(rewards))
        >>> round(d["policy_entropy"].item(), 4) == round(math.log(4), 4), d["frac_informative"].item()
        (True, 1.0)
    """
    return matching_terms(scores.detach(), matching_target(log_target, informative))[1]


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
    """Mean KL(q || softmax(scores)) over the informative groups (the paper's L_TM), validated.

    ``q = softmax(beta * group_standardize(R) [+ target_log_prior])``
    (:func:`boltzmann_log_target`), the KL is :func:`matching_kl` and the mean runs over the
    groups with ``max R - min R > reward_eps``. Exactly 0, with a zero gradient, when no
    group is informative, in every dtype. Statistics in float32 or wider; gradients flow
    back to ``scores`` in their own dtype.

    Args:
        scores: trajectory scores ``s``, shape ``[*groups, K]`` (differentiable).
        rewards: episode rewards, same shape (detached inside).
        beta: inverse temperature of the target.
        reward_eps: informative-group threshold.
        target_log_prior: optional ``[*groups, K]`` added to the target's logits.
        standardize: standardize rewards within groups (the paper) or use them raw.
        standardize_eps: standardization epsilon (added to the group's std).

    Returns:
        Scalar loss.

    Raises:
        ValueError: on K < 2, mismatched shapes, non-finite inputs (naming the tensor and
            the first offending index) or a negative or non-finite beta.

    Examples:
        >>> scores = torch.zeros(2, 3, requires_grad=True)
        >>> loss = trajectory_matching_loss(scores, torch.ones(2, 3))
        >>> loss.backward()
        >>> loss.item(), scores.grad.abs().sum().item()
        (0.0, 0.0)
        >>> round(trajectory_matching_loss(torch.zeros(1, 2), torch.tensor([[0.0, 1.0]])).item(), 4)
        0.3278
    """
    _check_group_inputs(rewards, scores, target_log_prior, beta)
    dtype = _statistics_dtype(scores, rewards, target_log_prior)
    log_target = boltzmann_log_target(rewards.to(dtype), beta, standardize_eps, target_log_prior, standardize)
    return masked_mean(matching_kl(scores, log_target), informative_groups(rewards, reward_eps))


def _scatter_to_transitions(contribution: Tensor, path_index: Tensor, num_transitions: int) -> Tensor:
    """Sums ``[*groups, K, L]`` per-path-element values onto the ``[*groups, U]`` transitions."""
    contribution = contribution.expand(path_index.shape)
    flat_shape = (*path_index.shape[:-2], -1)
    out = contribution.new_zeros(*path_index.shape[:-2], num_transitions)
    return out.scatter_add(-1, path_index.reshape(flat_shape), contribution.reshape(flat_shape))


def path_scores(transition_log_prob: Tensor, path_index: Tensor, path_weight: Tensor) -> Tensor:
    """Trajectory scores ``s_i = sum_l path_weight[i, l] * log_prob[path_index[i, l]]``.

    Args:
        transition_log_prob: ``[*groups, U]`` log-densities of the unique transitions.
        path_index: ``[*groups, K, L]`` long.
        path_weight: ``[*groups, K, L]``.

    Returns:
        Tensor of shape ``[*groups, K]``, accumulated in float32 or wider (a sum of
        half-precision log-densities overflows and rounds early).

    Examples:
        >>> log_prob = torch.tensor([[-1.0, -2.0, -3.0]])
        >>> index = torch.tensor([[[0, 1], [0, 2]]])
        >>> path_scores(log_prob, index, torch.ones(1, 2, 2))
        tensor([[-3., -4.]])
    """
    dtype = _statistics_dtype(transition_log_prob, path_weight)
    return (_as(gather_path(transition_log_prob, path_index), dtype) * _as(path_weight, dtype)).sum(-1)


def _as(tensor: Tensor, dtype: torch.dtype) -> Tensor:
    """``tensor.to(dtype)``, without a dispatch when it already has it (on the losses' every forward)."""
    return tensor if tensor.dtype == dtype else tensor.to(dtype)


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
    """Boolean ``[*groups, U]``: transitions some path reads with a non-zero weight.

    The losses score only these (padded queries and finished slots have weight 0).

    Examples:
        >>> used_transitions(torch.tensor([[[0, 1]]]), torch.tensor([[[1.0, 0.0]]]), 3)
        tensor([[ True, False, False]])
    """
    return _scatter_to_transitions((path_weight != 0).to(path_weight.dtype), path_index, num_transitions) > 0


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` where ``mask`` is true; 0 (with a zero gradient) if it never is.

    Examples:
        >>> masked_mean(torch.tensor([1.0, 2.0, float("nan")]), torch.tensor([True, True, False]))
        tensor(1.5000)
    """
    return _masked_mean(values, mask, mask.sum())


def _masked_mean(values: Tensor, mask: Tensor, count: Tensor, dim: int | None = None) -> Tensor:
    """:func:`masked_mean` with the mask's ``sum()`` already known (a batch's constant); over ``dim``
    only when given (``mask`` broadcasts against ``values``)."""
    masked = torch.where(mask, values, 0.0)
    return (masked.sum() if dim is None else masked.sum(dim)) / count.clamp_min(1)


def _clipped_surrogate(log_prob: Tensor, old_log_prob: Tensor, advantage: Tensor, clip_epsilon) -> Tensor:
    """PPO's clipped surrogate, per element: ``-min(r A, clip(r, 1-e, 1+e) A)``."""
    ratio = torch.exp(log_prob - old_log_prob.detach())
    unclipped = ratio * advantage
    clipped = ratio.clamp(1.0 - clip_epsilon, 1.0 + clip_epsilon) * advantage
    return -torch.minimum(unclipped, clipped)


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
    ``r_il = exp(log_prob[u] - sample_log_prob[u])`` for the transition ``u = path_index[i, l]``
    (PPO's clipped surrogate per path element). Ratios and surrogate are computed in float32
    or wider; gradients flow back to ``log_prob`` in its own dtype: ``-A r`` per path element
    where the unclipped branch is the minimum, 0 where the clip is active.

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
        >>> ratio = torch.log(torch.tensor([[1.5]]))  # beyond 1 + e with A > 0: clipped to 1.2
        >>> group_relative_policy_loss(ratio, torch.zeros(1, 1), torch.ones(1, 1), torch.zeros(1, 1, 1, dtype=torch.long),
        ...                            torch.ones(1, 1, 1), 0.2)
        tensor(-1.2000)
    """
    dtype = _statistics_dtype(log_prob, sample_log_prob, advantage, path_weight)
    terms = _clipped_surrogate(
        gather_path(log_prob, path_index).to(dtype),
        gather_path(sample_log_prob, path_index).to(dtype),
        advantage.to(dtype).unsqueeze(-1),
        clip_epsilon,
    )
    weight = path_weight.to(dtype)
    total_weight = weight.sum(-1)
    # A trajectory without weight contributes 0 (0 / 1, not 0 / 0).
    total_weight = torch.where(total_weight > 0, total_weight, torch.ones_like(total_weight))
    return ((terms * weight).sum(-1) / total_weight).mean()


def gaussian_kl(mean: Tensor, std: Tensor, ref_mean: Tensor, ref_std: Tensor) -> Tensor:
    """Elementwise KL(N(mean, std^2) || N(ref_mean, ref_std^2)).

    For equal stds this is ``(mean - ref_mean)^2 / (2 std^2)``.

    Examples:
        >>> gaussian_kl(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(0.0), torch.tensor(2.0))
        tensor(0.1250)
    """
    variance_ratio = (std / ref_std) ** 2
    return 0.5 * (variance_ratio + ((mean - ref_mean) / ref_std) ** 2 - 1.0 - torch.log(variance_ratio))


def _categorical_entropy(log_prob: Tensor) -> Tensor:
    """Entropy (nats) of categorical distributions given by their log-probabilities."""
    return -(log_prob.exp() * log_prob).sum(-1)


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


def kl_budget_temperature(
    rewards: Tensor,
    log_reference_weights: Tensor,
    kl_budget: float,
    *,
    iterations: int = 64,
    max_beta_range: float = 1e4,
    per_group: bool = True,
) -> tuple[Tensor, Tensor]:
    """The inverse temperature whose tilted reference is ``kl_budget`` nats from the reference.

    On a group's K samples the reference is ``r = softmax(log_reference_weights)`` (e.g. the
    self-normalized importance weights ``s_ref - s_old``) and the tilted target is
    ``q(beta) ∝ r exp(beta R)``. ``KL(q(beta) || r) = beta E_q[R] - log E_r[exp(beta R)]`` is 0 at
    ``beta = 0`` and increasing (its derivative is ``beta Var_q(R)``), so ``KL = kl_budget`` has one
    root per group (REPS's dual). It is found by bisection on ``log beta`` in float64, a fixed
    number of vectorized steps with no host synchronization, in units of each group's reward range
    (so multiplying the rewards by ``c`` divides ``beta`` by ``c`` and leaves ``q`` unchanged).
    Where the budget reaches the supremum ``-log r(argmax R)`` (the target would be the best
    samples alone), ``beta`` stops at ``max_beta_range / range(R)`` and the KL reported is what
    that reaches; groups whose rewards are all equal get ``beta = 0`` and KL 0.

    With ``per_group=False`` one temperature serves the whole batch: the root of the mean KL over
    the groups whose rewards differ (in units of the largest reward range of the batch). Groups
    with a small reward spread then get a target close to their reference, and groups with a
    large one a target beyond the budget.

    Args:
        rewards: ``[*groups, K]``.
        log_reference_weights: ``[*groups, K]``, the reference's unnormalized log-weights on the samples.
        kl_budget: the budget in nats (> 0).
        iterations: bisection steps (64 resolve ``log beta`` to far below float64's precision).
        max_beta_range: the largest ``beta * range(R)`` searched.
        per_group: one root per group (default), or one for the batch (``False``).

    Returns:
        ``(beta, kl)``, both ``[*groups]`` in float64: the temperature in the rewards' units and the
        KL of its target to the reference (with ``per_group=False``, the same beta in every group
        whose rewards differ, 0 elsewhere, and each group's own KL).

    Examples:
        >>> rewards = torch.tensor([[0.0, 1.0, 2.0], [0.0, 10.0, 20.0]])
        >>> beta, kl = kl_budget_temperature(rewards, torch.zeros(2, 3), 0.1)
        >>> [round(v, 6) for v in kl.tolist()], round((beta[0] / beta[1]).item(), 6)
        ([0.1, 0.1], 10.0)
        >>> beta, kl = kl_budget_temperature(rewards, torch.zeros(2, 3), 0.1, per_group=False)
        >>> round(kl.mean().item(), 6), bool(beta[0] == beta[1]), bool(kl[0] < kl[1])
        (0.1, True, True)
    """
    check_number("kl_budget", kl_budget, minimum=0, strict=True)
    check_integer("iterations", iterations, minimum=1)
    check_number("max_beta_range", max_beta_range, minimum=0, strict=True)
    if rewards.shape != log_reference_weights.shape or rewards.dim() == 0:
        raise ValueError(f"rewards {tuple(rewards.shape)} and log_reference_weights "
                         f"{tuple(log_reference_weights.shape)} must both be [*groups, K].")
    rewards = rewards.detach().to(torch.float64)
    log_r = torch.log_softmax(log_reference_weights.detach().to(torch.float64), dim=-1)
    spread = rewards.amax(-1) - rewards.amin(-1)
    informative = spread > 0
    if not per_group:
        # One unit for the batch: its largest range (the groups keep their relative spreads).
        spread = torch.where(informative, spread.amax(), spread)
    # Range units: u in [0, 1] with the best sample at 1, so exp(beta u) never overflows.
    units = (rewards - rewards.amin(-1, keepdim=True)) / torch.where(informative, spread, 1.0).unsqueeze(-1)

    def kl_of(beta_units: Tensor) -> Tensor:
        log_q = torch.log_softmax(log_r + beta_units.unsqueeze(-1) * units, dim=-1)
        return (log_q.exp() * (log_q - log_r)).sum(-1)

    def solved_kl(beta_units: Tensor) -> Tensor:
        kl = kl_of(beta_units)
        if per_group:
            return kl
        # The mean over the groups whose rewards differ, the same for every group.
        mean = (kl * informative).sum() / informative.sum().clamp(min=1)
        return mean.expand_as(kl)

    low = torch.full_like(spread, math.log(1e-8))
    high = torch.full_like(spread, math.log(max_beta_range))
    for _ in range(iterations):
        middle = (low + high) / 2
        below = solved_kl(middle.exp()) < kl_budget
        low, high = torch.where(below, middle, low), torch.where(below, high, middle)
    beta_units = torch.where(informative, ((low + high) / 2).exp(), torch.zeros_like(spread))
    return beta_units / torch.where(informative, spread, 1.0), kl_of(beta_units)
