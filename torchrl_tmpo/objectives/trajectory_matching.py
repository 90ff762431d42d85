"""Uni-TMPO's trajectory-matching loss as a TorchRL ``LossModule``."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_tmpo.objectives.common import GroupBatch, TrajectoryGroupLoss
from torchrl_tmpo.objectives.functional import (
    MatchingTerms,
    _check_beta,
    _check_eps,
    _log_target,
    credit_from_terms,
    diagnostics_from_terms,
    masked_mean,
    path_scores,
    statistics_dtype,
    terms_from_log_target,
    transition_credit,
)
from torchrl_tmpo.objectives.two_pass import LinearTerm

__all__ = ["RECOMMENDED_BETA", "TrajectoryMatchingLoss"]

_TARGETS = ("paper", "anchored")

#: Inverse temperature of :meth:`TrajectoryMatchingLoss.recommended` (raw rewards), chosen by
#: ``examples/frontier.py`` on the tuning seeds (100-102) of WallDetour.
RECOMMENDED_BETA = 1.0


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
            (``loss.beta = 0.5`` updates it in place).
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

    Returns (from ``forward``):
        TensorDict with ``loss_tm`` (+ ``loss_kl_to_ref``) and detached diagnostics
        ``kl``, ``frac_informative``, ``target_entropy``, ``policy_entropy``,
        ``policy_max_prob``, ``score_std`` (+ ``kl_to_ref``).

    Examples:
        >>> from torchrl_tmpo.collectors import IndependentGroupCollector
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> actor = GaussianStepActor(event_dim=2)
        >>> loss = TrajectoryMatchingLoss(actor, beta=1.0)
        >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], num_groups=4, group_size=8,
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

    def __init__(
        self,
        actor: nn.Module,
        *,
        beta: float = 1.0,
        reward_eps: float = 1e-6,
        score_reduction: str = "sum",
        reference_actor: nn.Module | None = None,
        kl_to_ref_coeff: float | None = None,
        micro_batch: int | None = None,
        target: str = "paper",
        standardize_rewards: bool = True,
        standardize_eps: float = 1e-8,
    ) -> None:
        super().__init__(
            actor,
            score_reduction=score_reduction,
            reference_actor=reference_actor,
            kl_to_ref_coeff=kl_to_ref_coeff,
            reward_eps=reward_eps,
            micro_batch=micro_batch,
        )
        _check_beta(beta)
        _check_eps(standardize_eps, "standardize_eps")
        if target not in _TARGETS:
            raise ValueError(f"target must be one of {_TARGETS}, got {target!r}.")
        if target == "anchored" and reference_actor is None:
            raise ValueError("target='anchored' needs a reference_actor (the policy to anchor to).")
        if target == "paper" and reference_actor is not None and kl_to_ref_coeff is None:
            raise ValueError("reference_actor is unused: give kl_to_ref_coeff or target='anchored'.")
        self.register_coeff_buffer("beta", beta)
        self.target = target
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
        return cls(actor, beta=beta, target="anchored", standardize_rewards=False, reference_actor=reference_actor,
                   **kwargs)

    @property
    def _reads_reference_log_prob(self) -> bool:
        return self.target == "anchored"

    @property
    def in_keys(self) -> list:
        keys = super().in_keys
        if self.target == "anchored":
            keys.append((self.tensor_keys.transitions, self.tensor_keys.sample_log_prob))
        return keys

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_tm", "kl", "frac_informative", "target_entropy", "policy_entropy",
                "policy_max_prob", "score_std"]
        return keys + (["loss_kl_to_ref", "kl_to_ref"] if self.kl_to_ref_coeff is not None else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        batch = self._read_groups(tensordict, read_sample_log_prob=self.target == "anchored")
        if self.micro_batch is None:
            terms, scores = self._terms(self._per_transition(self._transition_log_prob, batch), batch)
            out = {"loss_tm": masked_mean(terms.kl, terms.informative)}
            out.update(self._reference_kl_terms(batch))
        else:
            out, terms, scores = self._two_pass_forward(batch)
        out.update(diagnostics_from_terms(terms, scores))
        return TensorDict(out, batch_size=[])

    def _coefficient_checks(self):
        # beta is schedulable (loss.beta = ...): checked with the batch, in the same host sync.
        beta = self.beta.detach()
        return [(~torch.isfinite(beta) | (beta < 0), lambda: f"beta must be a finite scalar >= 0, got {beta.item()}.")]

    def _terms(self, log_prob: torch.Tensor, batch: GroupBatch) -> tuple[MatchingTerms, torch.Tensor]:
        """Scores, validates and anchors (if asked) ``log_prob``, and computes the matching terms.

        The log-target is computed here once per forward and handed on as a tensor: the KL,
        the credit (two-pass) and the diagnostics all read these terms.

        Returns ``(terms, policy scores)``: unchanged scores for the paper's target. The
        anchored target matches ``pi_ref * exp(beta R~)`` with importance weights against
        the sampling policy: ``log q = beta R~ + s_ref - s_old + c`` and ``log p = s - s_old + c``.
        """
        scores = path_scores(log_prob, batch.path_index, batch.path_weight)
        prior, reference_scores = None, None
        if self.target == "anchored":
            reference_scores = path_scores(self._reference_log_prob(batch), batch.path_index, batch.path_weight)
        self._check_scores(scores, batch.informative, reference_scores)
        if self.target == "anchored":
            old_scores = path_scores(batch.sample_log_prob, batch.path_index, batch.path_weight)
            scores, prior = scores - old_scores, reference_scores - old_scores
        log_target = _log_target(
            batch.reward, self.beta.detach(), self.standardize_eps, prior, self.standardize_rewards,
            batch.informative, statistics_dtype(scores, batch.reward, prior),
        )
        return terms_from_log_target(scores, log_target, batch.informative), scores

    def _two_pass_forward(self, batch: GroupBatch):
        with torch.no_grad():
            terms, scores = self._terms(self._per_transition(self._transition_log_prob, batch), batch)
            loss_value = masked_mean(terms.kl, terms.informative)
            credit = transition_credit(
                credit_from_terms(terms), batch.path_index, batch.path_weight, batch.transitions.batch_size[-1]
            )
            term = LinearTerm(self._transition_log_prob, self._on_used(credit, batch))
        out = self._two_pass_with_reference_kl("loss_tm", loss_value, term, batch)
        return out, terms, scores
