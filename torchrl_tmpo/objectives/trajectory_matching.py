"""Uni-TMPO's trajectory-matching loss as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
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

__all__ = ["TrajectoryMatchingLoss"]

_TARGETS = ("paper", "anchored")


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
        actor: module with ``log_prob(transitions) -> Tensor[transitions.batch_size]``.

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
        kl_to_ref_coeff: its coefficient (mean per-transition Gaussian KL over used transitions).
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

    @dataclass
    class _AcceptedKeys(TrajectoryGroupLoss._AcceptedKeys):
        """Configurable keys: those of :class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss`, and

        Attributes:
            reference_log_prob: key *inside* ``transitions`` of the reference actor's
                log-densities ``[G, U]`` (``target="anchored"``): read when present, written
                by the first forward on a batch without it (and by
                :meth:`~TrajectoryMatchingLoss.cache_reference_log_prob`), so further epochs
                over the batch do not rescore the reference. 0 at transitions that no path
                reads with a non-zero weight.
        """

        reference_log_prob: NestedKey = "reference_log_prob"

    default_keys = _AcceptedKeys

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

    def cache_reference_log_prob(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Scores the reference actor on a batch once and stores it there (``target="anchored"``).

        Writes ``tensor_keys.reference_log_prob`` inside ``tensor_keys.transitions``
        (``[G, U]``; 0 at transitions no path reads with a non-zero weight), which every
        forward reads instead of calling the reference actor. ``forward`` does this by
        itself on a batch it sees twice; call this method before splitting a batch into
        minibatches (or extending a replay buffer with it), whose copies would otherwise be
        scored one by one. The cache does not follow the reference actor: if it changes,
        call this method again (it always rescores) or delete the entry.
        Only the grouped layout holds the cache (a flat layout is regrouped into a new
        TensorDict on every call: regroup it once with ``group_by_id``).

        Args:
            tensordict: a grouped trajectory-group batch.

        Returns:
            ``tensordict``, with the entry written in place.

        Examples:
            >>> import copy
            >>> from torchrl_tmpo.collectors import IndependentGroupCollector
            >>> from torchrl_tmpo.toys import GaussianStepActor
            >>> actor = GaussianStepActor(event_dim=2)
            >>> loss = TrajectoryMatchingLoss(actor, target="anchored", reference_actor=copy.deepcopy(actor))
            >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], num_groups=2, group_size=4,
            ...                                       contexts=torch.zeros(2, 2), sample_kwargs={"num_steps": 3})
            >>> batch = next(iter(collector))
            >>> td = loss.cache_reference_log_prob(batch)
            >>> td["transitions", "reference_log_prob"].shape
            torch.Size([2, 12])
        """
        if self.target != "anchored":
            raise ValueError("cache_reference_log_prob is for target='anchored' (the only target that reads it).")
        if self._is_flat_layout(tensordict):
            raise ValueError(
                "cache_reference_log_prob needs the grouped layout; a flat layout (with "
                f"{self.tensor_keys.group_id!r}) is regrouped into a new TensorDict on every call, which "
                "would not keep the cache. Regroup it once with torchrl_tmpo.data.group_by_id."
            )
        batch = self._read_groups(tensordict, read_sample_log_prob=True)
        batch.transitions.set(self.tensor_keys.reference_log_prob, self._compute_reference_log_prob(batch))
        return tensordict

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

    def _reference_log_prob(self, batch: GroupBatch) -> torch.Tensor:
        """The reference log-densities ``[*groups, U]``: cached in the batch, or computed and cached."""
        key, transitions = self.tensor_keys.reference_log_prob, batch.transitions
        cached = transitions.get(key, None)
        if cached is not None:
            # Like the recorded log-density, a trailing singleton ([*groups, U, 1]) is accepted.
            if cached.ndim == transitions.batch_dims + 1 and cached.shape[-1] == 1:
                cached = cached.squeeze(-1)
            if cached.shape != transitions.batch_size:
                raise ValueError(
                    f"{key!r} inside {self.tensor_keys.transitions!r} (the cached reference log-density) has shape "
                    f"{tuple(cached.shape)}, expected one per transition, {tuple(transitions.batch_size)}. "
                    "Delete it to have it recomputed."
                )
            return cached.detach()
        reference_log_prob = self._compute_reference_log_prob(batch)
        if not transitions.is_locked:  # a locked batch is scored on every call
            transitions.set(key, reference_log_prob)
        return reference_log_prob

    def _compute_reference_log_prob(self, batch: GroupBatch) -> torch.Tensor:
        with torch.no_grad():
            return self._per_transition(self._reference_transition_log_prob, batch)

    def _reference_transition_log_prob(self, transitions: TensorDictBase) -> torch.Tensor:
        return self.reference_actor.log_prob(transitions, **self._log_prob_kwargs)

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
