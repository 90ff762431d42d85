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
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "check_group_inputs",
    "group_standardize",
    "informative_groups",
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
    "gaussian_kl",
    "categorical_entropy",
    "matching_diagnostics",
    "standardized_target_fixed_point",
]


def _check_finite(tensor: Tensor, name: str) -> None:
    bad = ~torch.isfinite(tensor)
    if bad.any():
        first = tuple(int(i) for i in bad.nonzero()[0].tolist())
        raise ValueError(
            f"{name} has {int(bad.sum())} non-finite value(s) out of {tensor.numel()} "
            f"(first at index {first}: {tensor.detach()[first].item()}); "
            "rewards and scores must be finite."
        )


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
    _check_finite(rewards, reward_name)
    if scores is not None:
        _check_finite(scores, score_name)


def _check_prior(log_prior: Tensor | None, rewards: Tensor) -> None:
    if log_prior is None:
        return
    if log_prior.shape != rewards.shape:
        raise ValueError(
            f"target_log_prior has shape {tuple(log_prior.shape)} but rewards has shape {tuple(rewards.shape)}."
        )
    _check_finite(log_prior, "target_log_prior")


def _check_beta(beta: float | Tensor) -> None:
    beta_tensor = torch.as_tensor(beta)
    if beta_tensor.numel() != 1 or not torch.isfinite(beta_tensor) or beta_tensor < 0:
        raise ValueError(f"beta must be a finite scalar >= 0, got {beta!r}.")


def group_standardize(rewards: Tensor, eps: float = 1e-8) -> Tensor:
    """Standardizes rewards within each group: ``(R - mean) / (std + eps)``.

    The standard deviation is the population one (``correction=0``), as in the
    paper and Flow-GRPO. A constant group maps to zeros.

    Args:
        rewards: shape ``[*groups, K]``.
        eps: added to the standard deviation.

    Returns:
        Tensor of the same shape.

    Examples:
        >>> group_standardize(torch.tensor([[1.0, 3.0], [2.0, 2.0]]))
        tensor([[-1.,  1.],
                [ 0.,  0.]])
    """
    mean = rewards.mean(-1, keepdim=True)
    std = rewards.std(-1, correction=0, keepdim=True)
    return (rewards - mean) / (std + eps)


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
    """
    return (rewards.amax(-1) - rewards.amin(-1)) > reward_eps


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
    reward units instead of one relative to the group's spread.

    Examples:
        >>> boltzmann_log_target(torch.tensor([0.0, 0.0]), beta=3.0).exp()
        tensor([0.5000, 0.5000])
    """
    logits = beta * (group_standardize(rewards.detach(), eps) if standardize else rewards.detach())
    if log_prior is not None:
        logits = logits + log_prior.detach()
    return torch.log_softmax(logits, dim=-1)


def boltzmann_target(rewards: Tensor, beta: float | Tensor, eps: float = 1e-8) -> Tensor:
    """Reward-induced target ``q = softmax(beta * group_standardize(R))``.

    Args:
        rewards: shape ``[*groups, K]``.
        beta: inverse temperature (>= 0); 0 gives the uniform target.
        eps: standardization epsilon.

    Returns:
        Tensor ``q`` of shape ``[*groups, K]``, rows summing to one.

    Examples:
        >>> q = boltzmann_target(torch.tensor([0.0, 1.0]), beta=1.0)
        >>> [round(v, 4) for v in q.tolist()]
        [0.1192, 0.8808]
    """
    return boltzmann_log_target(rewards, beta, eps).exp()


def trajectory_matching_kl(
    scores: Tensor,
    rewards: Tensor,
    beta: float | Tensor = 1.0,
    reward_eps: float = 1e-6,
    target_log_prior: Tensor | None = None,
    standardize: bool = True,
) -> tuple[Tensor, Tensor]:
    """Per-group forward KL(q || softmax(scores)) and the informative mask.

    Computed with log-softmax on both sides, so it stays finite for any finite
    scores and temperatures (tested up to ``beta=1e4`` and scores of ``1e6``).

    Args:
        scores: trajectory scores ``s``, shape ``[*groups, K]`` (differentiable).
        rewards: episode rewards, same shape (detached inside).
        beta: inverse temperature of the target.
        reward_eps: informative-group threshold.
        target_log_prior: optional ``[*groups, K]`` added to the target's logits.
        standardize: standardize rewards within groups (the paper) or use them raw.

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
    check_group_inputs(rewards, scores)
    _check_prior(target_log_prior, rewards)
    _check_beta(beta)
    log_target = boltzmann_log_target(rewards, beta, log_prior=target_log_prior, standardize=standardize)
    log_policy = torch.log_softmax(scores, dim=-1)
    # exp(log_target) underflows to exactly 0 at extreme beta; 0 * finite stays 0.
    kl = (log_target.exp() * (log_target - log_policy)).sum(-1)
    return kl, informative_groups(rewards, reward_eps)


def trajectory_matching_loss(
    scores: Tensor,
    rewards: Tensor,
    beta: float | Tensor = 1.0,
    reward_eps: float = 1e-6,
    target_log_prior: Tensor | None = None,
    standardize: bool = True,
) -> Tensor:
    """Mean KL(q || p) over the informative groups (the paper's L_TM).

    Exactly 0, with a zero gradient, when no group is informative.

    Examples:
        >>> scores = torch.zeros(2, 3, requires_grad=True)
        >>> loss = trajectory_matching_loss(scores, torch.ones(2, 3))
        >>> loss.backward()
        >>> loss.item(), scores.grad.abs().sum().item()
        (0.0, 0.0)
    """
    kl, informative = trajectory_matching_kl(scores, rewards, beta, reward_eps, target_log_prior, standardize)
    return masked_mean(kl, informative)


def trajectory_credit(
    scores: Tensor,
    rewards: Tensor,
    beta: float | Tensor = 1.0,
    reward_eps: float = 1e-6,
    target_log_prior: Tensor | None = None,
    standardize: bool = True,
) -> Tensor:
    """Closed-form gradient of :func:`trajectory_matching_loss` w.r.t. the scores.

    ``(p_i - q_i) / |valid|`` on informative groups and 0 elsewhere. Detached.

    Examples:
        >>> trajectory_credit(torch.zeros(1, 2), torch.tensor([[0.0, 1.0]]))
        tensor([[ 0.3808, -0.3808]])
    """
    check_group_inputs(rewards, scores)
    _check_prior(target_log_prior, rewards)
    _check_beta(beta)
    scores = scores.detach()
    informative = informative_groups(rewards, reward_eps)
    target = boltzmann_log_target(rewards, beta, log_prior=target_log_prior, standardize=standardize).exp()
    difference = torch.softmax(scores, -1) - target
    difference = torch.where(
        informative.unsqueeze(-1), difference, torch.zeros_like(difference)
    )
    return difference / informative.sum().clamp_min(1)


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
    contribution = score_credit.unsqueeze(-1) * path_weight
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
        Tensor of shape ``[*groups, K]``.

    Examples:
        >>> log_prob = torch.tensor([[-1.0, -2.0, -3.0]])
        >>> index = torch.tensor([[[0, 1], [0, 2]]])
        >>> path_scores(log_prob, index, torch.ones(1, 2, 2))
        tensor([[-3., -4.]])
    """
    return (gather_path(transition_log_prob, path_index) * path_weight).sum(-1)


def gather_path(transition_values: Tensor, path_index: Tensor) -> Tensor:
    """Reads per-transition values ``[*groups, U]`` along each path: ``[*groups, K, L]``.

    Examples:
        >>> gather_path(torch.tensor([[10.0, 20.0, 30.0]]), torch.tensor([[[0, 1], [0, 2]]]))
        tensor([[[10., 20.],
                 [10., 30.]]])
    """
    expanded = transition_values.unsqueeze(-2).expand(
        *transition_values.shape[:-1], path_index.shape[-2], transition_values.shape[-1]
    )
    return expanded.gather(-1, path_index)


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
    scores, rewards = scores.detach(), rewards.detach()
    kl, informative = trajectory_matching_kl(scores, rewards, beta, reward_eps, target_log_prior, standardize)
    selected = informative if bool(informative.any()) else torch.ones_like(informative)
    log_policy = torch.log_softmax(scores, -1)
    per_group = {
        "target_entropy": categorical_entropy(
            boltzmann_log_target(rewards, beta, log_prior=target_log_prior, standardize=standardize)
        ),
        "policy_entropy": categorical_entropy(log_policy),
        "policy_max_prob": log_policy.amax(-1).exp(),
        "score_std": scores.std(-1, correction=0),
    }
    out = {name: value[selected].mean() for name, value in per_group.items()}
    out["kl"] = masked_mean(kl, informative)
    out["frac_informative"] = informative.to(scores.dtype).mean()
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
