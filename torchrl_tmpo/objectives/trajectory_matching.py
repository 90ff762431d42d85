"""Uni-TMPO's trajectory-matching loss as a TorchRL ``LossModule``."""

from __future__ import annotations

import torch
from torch import nn

from torchrl_tmpo.checks import check_choice, check_number
from torchrl_tmpo.objectives.common import GroupBatch, TrajectoryGroupLoss, batch_constant
from torchrl_tmpo.objectives.functional import (
    MatchingTarget,
    _statistics_dtype,
    boltzmann_log_target,
    kl_budget_temperature,
    masked_mean,
    matching_target,
    matching_terms,
    path_scores,
)

__all__ = ["BUDGET_DIAGNOSTICS", "DEFAULT_KL_BUDGET", "DEFAULT_TRUST_REGION", "RECOMMENDED_BETA", "AnchoredTarget", "PaperTarget", "TrajectoryMatchingLoss"]

#: Inverse temperature of :meth:`TrajectoryMatchingLoss.recommended` (raw rewards), chosen by
#: ``examples/frontier.py`` on the tuning seeds (100-102) of WallDetour.
RECOMMENDED_BETA = 1.0
DEFAULT_KL_BUDGET = 0.03
"""The KL budget (nats per trajectory, one temperature per batch) chosen once on the five-mode toy's and
WallDetour's tuning seeds (100-102) and frozen for every other task (docs/findings.md)."""
DEFAULT_TRUST_REGION = 0.01
"""The trust region (nats per transition, masked above it) chosen with :data:`DEFAULT_KL_BUDGET`, for
several epochs per batch."""
BUDGET_DIAGNOSTICS = ("beta_solved", "target_kl_to_reference", "target_effective_sample_size")
"""The diagnostics a loss with ``kl_budget`` adds: the solved temperature, the target's KL to the
reference and its effective sample size ``1 / sum q^2``, each averaged over informative groups."""


def check_temperature_arguments(beta: float | None, kl_budget: float | None) -> bool:
    """Checks that at most one of ``beta`` and ``kl_budget`` is given; returns whether the budget is.

    Raises:
        ValueError: both are given, or ``kl_budget`` is not a finite number > 0.
    """
    if kl_budget is None:
        return False
    check_number("kl_budget", kl_budget, minimum=0, strict=True)
    if beta is not None:
        raise ValueError("give beta or kl_budget, not both: kl_budget solves beta from the batch.")
    return True


class PaperTarget:
    """The paper's target: ``q = softmax(beta R~)`` against ``p = softmax(s)``.

    A target maps the policy's trajectory scores to the scores matched against it and the
    log-prior of the target (None: none); :class:`TrajectoryMatchingLoss` resolves its
    ``target`` string to one of these once, in ``__init__``.

    Examples:
        >>> scores = torch.tensor([[-1.0, -2.0]])
        >>> PaperTarget()(scores, None)
        (tensor([[-1., -2.]]), None)
    """

    name = "paper"
    reads_reference = False  # neither the reference nor the recorded log-densities

    def check(self, reference_actor: nn.Module | None, kl_to_ref_coeff: float | None) -> None:
        """Refuses a reference actor that nothing would read."""
        if reference_actor is not None and kl_to_ref_coeff is None:
            raise ValueError("reference_actor is unused: give kl_to_ref_coeff or target='anchored'.")

    def __call__(self, scores: torch.Tensor, batch: GroupBatch | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        return scores, None


class AnchoredTarget(PaperTarget):
    """Matches ``pi_ref * exp(beta R~)`` through importance weights against the sampling policy.

    ``log q = beta R~ + s_ref - s_old + c`` and ``log p = s - s_old + c``, with ``s_old`` the
    path scores of the recorded log-densities and ``s_ref`` the reference's. Its fixed point
    is the KL-regularized optimum ``pi ∝ pi_ref exp(beta R~)``.

    Examples:
        >>> from torchrl_tmpo.objectives.common import GroupBatch
        >>> index, weight = torch.tensor([[[0], [1]]]), torch.ones(1, 2, 1)
        >>> batch = GroupBatch(None, None, index, weight, torch.tensor([[-1.0, -3.0]]), None, None, None, 2,
        ...                    reference_scores=torch.tensor([[-2.0, -2.0]]))
        >>> AnchoredTarget()(torch.tensor([[-1.5, -2.5]]), batch)
        (tensor([[-0.5000,  0.5000]]), tensor([[-1.,  1.]]))
    """

    name = "anchored"
    reads_reference = True

    def check(self, reference_actor: nn.Module | None, kl_to_ref_coeff: float | None) -> None:
        """Needs a reference actor (the policy to anchor to)."""
        if reference_actor is None:
            raise ValueError("target='anchored' needs a reference_actor (the policy to anchor to).")

    def __call__(self, scores: torch.Tensor, batch: GroupBatch) -> tuple[torch.Tensor, torch.Tensor]:
        old_scores, prior = batch_constant(batch, "anchored_target", lambda: self._anchor(batch))
        return scores - old_scores, prior

    @staticmethod
    def _anchor(batch: GroupBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """``(s_old, s_ref - s_old)``: the batch's constants (the recorded and the reference scores)."""
        old_scores = path_scores(batch.sample_log_prob, batch.path_index, batch.path_weight)
        return old_scores, batch.reference_scores - old_scores


_TARGETS = {target.name: target for target in (PaperTarget(), AnchoredTarget())}


class TrajectoryMatchingLoss(TrajectoryGroupLoss):
    """Forward KL between reward-induced and policy-induced trajectory distributions.

    For each group of K trajectories sharing a context, the target is
    ``q = softmax(beta * standardized reward)`` and the policy distribution is
    ``p = softmax(s)`` where ``s_i = sum_l path_weight[i, l] * log_prob[path_index[i, l]]``
    scores trajectory i from the log-densities of its recorded stochastic
    transitions, recomputed under the current parameters. ``loss_tm`` is the mean
    KL(q || p) over informative groups (``max R - min R > reward_eps``); it is exactly
    zero with a zero gradient when no group is informative, and an uninformative
    group's target ignores its rewards (uniform, or the anchor alone). Group
    statistics are computed in float32 or wider whatever the dtype of the rewards and
    log-densities. Inputs are validated as described in
    :class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss`.

    Args:
        actor: module with ``log_prob(transitions) -> Tensor[transitions.batch_size]``; a
            TorchRL ``ProbabilisticActor`` wrapped in :class:`~torchrl_tmpo.modules.DistributionActor`
            (which the loss cannot do itself: objectives do not import modules).

    Keyword Args:
        beta: inverse temperature of the target, a schedulable buffer
            (``loss.beta = 0.5`` updates it in place); default 1.
        kl_budget: instead of ``beta`` (exclusive), with ``target="anchored"``: how far the target
            may be from the reference, in nats. Each group's temperature is solved so that the
            tilted reference ``r exp(beta R)`` on its samples (``r`` the self-normalized weights
            ``s_ref - s_old``) is ``kl_budget`` nats from ``r``
            (:func:`~torchrl_tmpo.objectives.functional.kl_budget_temperature`), so the target, and
            training, do not depend on the reward's scale. Adds the diagnostics ``beta_solved``,
            ``target_kl_to_reference`` and ``target_effective_sample_size``.
        kl_budget_scope: ``"batch"`` (default): one temperature for the batch, whose mean KL over
            the groups is the budget, so a group moves in proportion to its reward spread; ``"group"``:
            one temperature per group (per context), every context's target ``kl_budget`` nats from
            its reference whatever its spread: a group whose rewards differ by noise (all successes
            differing in efficiency) is pushed as far as one that separates success from failure,
            which collapsed WallDetour onto one route at every budget (docs/findings.md).
        reward_eps: informative-group threshold epsilon_R.
        standardize_eps: added to each group's reward std when standardizing
            (``(R - mean) / (std + standardize_eps)``).
        score_reduction: ``"sum"`` (exact density, the paper) or ``"mean"`` over event dims.
            With ``target="anchored"`` the recorded ``sample_log_prob`` must use the same
            reduction (checked when its reduction code is recorded).
        reference_actor: frozen reference policy for a separate ``loss_kl_to_ref`` term.
        kl_to_ref_coeff: its coefficient (mean per-transition KL over used transitions: the actor's
            ``kl_to`` when it has one, e.g. ``DistributionActor``, else the Gaussian KL of
            both actors' ``transition_moments``).
        target: ``"paper"`` (default): ``q = softmax(beta R~)``, ``p = softmax(s)``.
            ``"anchored"``: match ``pi_ref * exp(beta R~)`` through importance weights
            against the sampling policy, ``q ∝ exp(beta R~ + s_ref - s_old)`` and
            ``p ∝ exp(s - s_old)`` (needs ``reference_actor`` and the recorded
            ``sample_log_prob``). Its fixed point is the KL-regularized optimum
            ``pi ∝ pi_ref exp(beta R~)``; see ``docs/architecture.md``. The reference
            log-densities are computed once per batch, on the used transitions only, and
            cached in the batch at ``reference_log_prob`` inside ``transitions`` (see
            :meth:`cache_reference_log_prob`); a batch that holds them is not rescored.
        standardize_rewards: ``True`` (the paper) standardizes rewards within each group;
            ``False`` uses ``q ∝ exp(beta R)`` with beta an explicit inverse temperature.
        micro_batch: if set (a positive int), the two-pass exact gradient: the forward
            pass builds no graph and ``backward()`` recomputes at most ``micro_batch``
            transitions at a time. Same gradient, memory flat in K and U. Gradients then
            reach only the actor's parameters (not tensors upstream of the input). As
            with an ordinary graph, a second ``backward()`` raises unless the first
            passed ``retain_graph=True``.
        trust_region: delta, nats per transition (None: off): a trust region to the behaviour
            policy for several epochs per batch, as in :class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss`.
        trust_region_mode: ``"mask"`` (no gradient beyond delta) or ``"lagrange"`` (``loss_trust_region``).
        trust_region_multiplier: the ``"lagrange"`` multiplier's starting value (default 1).
        validate: when batches are validated: ``"always"`` (default: every forward, two host reads),
            ``"once_per_batch"`` (once per batch object, by :meth:`cache_batch` or its first forward; its
            later forwards read nothing back), ``"first_batch"`` or ``"never"``; see
            :class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss` (*Validation and the fast path*).

    Returns (from ``forward``):
        TensorDict with ``loss_tm`` (+ ``loss_kl_to_ref``) and detached diagnostics
        ``kl``, ``frac_informative``, ``target_entropy``, ``policy_entropy``,
        ``policy_max_prob``, ``score_std`` (+ ``kl_to_ref``).

    Examples:
        >>> from torchrl_tmpo.collectors import IndependentGroupCollector
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> actor = GaussianStepActor(event_dim=2)
        >>> loss = TrajectoryMatchingLoss(actor, beta=1.0)
        >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=4, group_size=8,
        ...                                       contexts=torch.zeros(4, 2), sample_kwargs={"num_steps": 3})
        >>> td = next(iter(collector))
        >>> out = loss(td)
        >>> out["loss_tm"].backward()
        >>> sorted(out.keys())[:4]
        ['frac_informative', 'kl', 'loss_tm', 'policy_entropy']
        >>> loss.set_keys(episode_reward=("trajectories", "reward"))
        >>> loss.tensor_keys.episode_reward
        ('trajectories', 'reward')
    """

    _schedulable_buffers = frozenset({"beta", "kl_to_ref_coeff"})
    _validated_coefficients = ("beta",)
    term_keys = ("loss_tm", "kl", "frac_informative", "target_entropy", "policy_entropy", "policy_max_prob",
                 "score_std")

    def __init__(
        self,
        actor: nn.Module,
        *,
        beta: float | None = None,
        kl_budget: float | None = None,
        kl_budget_scope: str = "batch",
        reward_eps: float = 1e-6,
        score_reduction: str = "sum",
        reference_actor: nn.Module | None = None,
        kl_to_ref_coeff: float | None = None,
        micro_batch: int | None = None,
        trust_region: float | None = None,
        trust_region_mode: str = "mask",
        trust_region_multiplier: float | None = None,
        target: str = "paper",
        standardize_rewards: bool = True,
        standardize_eps: float = 1e-8,
        validate: str = "always",
    ) -> None:
        super().__init__(
            actor,
            score_reduction=score_reduction,
            reference_actor=reference_actor,
            kl_to_ref_coeff=kl_to_ref_coeff,
            reward_eps=reward_eps,
            micro_batch=micro_batch,
            trust_region=trust_region,
            trust_region_mode=trust_region_mode,
            trust_region_multiplier=trust_region_multiplier,
            validate=validate,
        )
        if check_temperature_arguments(beta, kl_budget):
            if target != "anchored":
                raise ValueError(f"kl_budget needs target='anchored' (a budget on the distance to the reference), "
                                 f"got target={target!r}.")
            # The budget's temperature is its own: the solved one is a diagnostic (beta_solved).
            self.term_keys = (*type(self).term_keys, *BUDGET_DIAGNOSTICS)
        beta = 1.0 if beta is None else beta
        check_number("beta", beta, minimum=0)
        check_number("standardize_eps", standardize_eps, minimum=0)
        self._target = _TARGETS[check_choice("target", target, tuple(_TARGETS))]
        self._target.check(reference_actor, kl_to_ref_coeff)
        self.kl_budget = kl_budget
        self.kl_budget_scope = check_choice("kl_budget_scope", kl_budget_scope, ("group", "batch"))
        self.register_coeff_buffer("beta", beta)
        self.standardize_rewards = standardize_rewards
        self.standardize_eps = standardize_eps

    @classmethod
    def recommended(
        cls, actor: nn.Module, reference_actor: nn.Module, *, beta: float = RECOMMENDED_BETA, **kwargs
    ) -> TrajectoryMatchingLoss:
        """The configuration we recommend for flow and diffusion policies with Gaussian path scores.

        The target anchored at a frozen reference (the SFT policy) on raw rewards,
        ``q ∝ pi_ref(tau) exp(beta R)`` within each group, whose population fixed point is
        the KL-regularized optimum ``pi ∝ pi_ref exp(beta R)``. The paper-faithful settings
        (the default constructor: ``target="paper"``, standardized rewards) collapse onto
        the best mode with Gaussian path scores, like reward maximization; see
        ``docs/findings.md``. ``beta`` (:data:`RECOMMENDED_BETA`) is the setting
        ``examples/frontier.py`` chose on its tuning seeds for WallDetour; it is an inverse
        temperature on the reward's own scale, so rescale it with your reward (a success
        bonus of 1 against efficiency differences of ~0.02 here). Train with one optimizer
        step per collected batch (``num_epochs=1``), the setting the frontier chose: the
        matching loss has no trust region, and with 4 epochs per batch it collapsed onto one
        route or diverged on most seeds at every beta.

        Args:
            actor: the policy being trained.
            reference_actor: a frozen copy of the starting policy (``copy.deepcopy(actor)``).
            beta: inverse temperature on raw rewards.
            **kwargs: any other :class:`TrajectoryMatchingLoss` argument (``micro_batch``,
                ``score_reduction``, ...).

        Returns:
            A ``TrajectoryMatchingLoss`` with ``target="anchored"`` and
            ``standardize_rewards=False``.

        Examples:
            >>> import copy
            >>> from torchrl_tmpo.toys import GaussianStepActor
            >>> actor = GaussianStepActor(event_dim=2)
            >>> loss = TrajectoryMatchingLoss.recommended(actor, copy.deepcopy(actor))
            >>> loss.target, loss.standardize_rewards, loss.beta.item() == RECOMMENDED_BETA
            ('anchored', False, True)
        """
        for name in ("target", "standardize_rewards", "reference_actor"):
            if name in kwargs:
                raise TypeError(f"TrajectoryMatchingLoss.recommended fixes {name}; use the constructor to change it.")
        if kwargs.get("kl_budget") is not None:
            beta = None  # the budget sets the temperature
        return cls(actor, beta=beta, target="anchored", standardize_rewards=False, reference_actor=reference_actor,
                   **kwargs)

    @property
    def target(self) -> str:
        """The target's name, ``"paper"`` or ``"anchored"`` (the constructor's ``target``)."""
        return self._target.name

    @property
    def _reads_reference_log_prob(self) -> bool:
        return self._target.reads_reference

    @property
    def _reads_sample_log_prob(self) -> bool:
        return self._target.reads_reference

    def _coefficient_checks(self):
        # beta is schedulable (loss.beta = ...): checked with the batch, in the same host sync.
        beta = self.beta.detach()
        return [(~torch.isfinite(beta) | (beta < 0), lambda: f"beta must be a finite number >= 0, got {beta.item()}.")]

    def loss_terms(self, log_prob: torch.Tensor, scores: torch.Tensor, batch: GroupBatch) -> dict[str, torch.Tensor]:
        """``loss_tm``, the mean KL(q || p) over informative groups, and the matching diagnostics.

        The target (:class:`PaperTarget`, :class:`AnchoredTarget`) gives the matched scores and
        the target's log-prior; the log-target does not depend on the actor, so it is computed
        once per batch on the fast path (:meth:`_matching_target`), else once per forward.
        """
        scores, prior = self._target(scores, batch)
        target, budget = batch_constant(
            batch, "matching_target", lambda: self._matching_target(batch, scores.dtype, prior),
            self.beta, self.kl_budget, self.kl_budget_scope, self.standardize_rewards, self.standardize_eps,
            scores.dtype,
        )
        loss, diagnostics = matching_terms(scores, target)
        if budget is not None:  # a copy: the outputs never share memory with the memoized constants
            diagnostics.update(zip(BUDGET_DIAGNOSTICS, budget.clone().unbind()))
        return {"loss_tm": loss, **diagnostics}

    def _matching_target(
        self, batch: GroupBatch, scores_dtype: torch.dtype, prior: torch.Tensor | None
    ) -> tuple[MatchingTarget, torch.Tensor | None]:
        """The batch's target (:class:`~torchrl_tmpo.objectives.functional.MatchingTarget`) and the
        ``kl_budget`` diagnostics (:data:`BUDGET_DIAGNOSTICS`, stacked; None without it).

        In the wider of float32 and the scores', rewards' and prior's dtypes (float64 with
        ``kl_budget``, the solve's precision), with uniform reward logits on uninformative groups.
        """
        dtype = torch.promote_types(_statistics_dtype(batch.reward, prior), scores_dtype)
        beta, standardize = self.beta.detach(), self.standardize_rewards
        if self.kl_budget is not None:
            # One root per group (per context): every context's target is then kl_budget nats from the
            # reference, whatever its reward spread. The solve is invariant to each group's shift and
            # scale, so the raw rewards give the standardized ones' target; beta is in their units.
            solved, target_kl = kl_budget_temperature(batch.reward, prior, self.kl_budget,
                                                      per_group=self.kl_budget_scope == "group")
            beta, standardize, dtype = solved.unsqueeze(-1), False, torch.float64  # kept in the solve's precision
        log_target = boltzmann_log_target(
            batch.reward.to(dtype), beta, self.standardize_eps, prior, standardize, informative=batch.informative,
        )
        budget = None
        if self.kl_budget is not None:
            effective_sample_size = 1.0 / log_target.mul(2).exp().sum(-1)
            budget = torch.stack([masked_mean(value, batch.informative).detach()
                                  for value in (solved, target_kl, effective_sample_size)])
        return matching_target(log_target, batch.informative), budget
