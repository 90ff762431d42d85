"""Uni-TMPO's trajectory-matching loss as a TorchRL ``LossModule``."""

from __future__ import annotations

import numbers

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_tmpo.objectives.common import GroupBatch, TrajectoryGroupLoss
from torchrl_tmpo.objectives.functional import (
    MatchingTerms,
    _check_beta,
    _check_eps,
    credit_from_terms,
    diagnostics_from_terms,
    masked_mean,
    matching_terms,
    path_scores,
    transition_credit,
    used_transitions,
)
from torchrl_tmpo.objectives.two_pass import two_pass_loss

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
            ``pi ∝ pi_ref exp(beta R~)``; see ``docs/architecture.md``.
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
        >>> from torchrl_tmpo.testing import GaussianStepActor, random_groups
        >>> actor = GaussianStepActor(event_dim=2)
        >>> loss = TrajectoryMatchingLoss(actor, beta=1.0)
        >>> td = random_groups(actor, num_groups=4, group_size=8, steps=3)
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
        )
        _check_beta(beta)
        _check_eps(standardize_eps, "standardize_eps")
        if target not in _TARGETS:
            raise ValueError(f"target must be one of {_TARGETS}, got {target!r}.")
        if target == "anchored" and reference_actor is None:
            raise ValueError("target='anchored' needs a reference_actor (the policy to anchor to).")
        if target == "paper" and reference_actor is not None and kl_to_ref_coeff is None:
            raise ValueError("reference_actor is unused: give kl_to_ref_coeff or target='anchored'.")
        if micro_batch is not None:
            # bool is an int subclass: micro_batch=True would silently mean chunks of 1.
            if isinstance(micro_batch, bool) or not isinstance(micro_batch, numbers.Integral):
                raise TypeError(
                    f"micro_batch must be a positive int (transitions per chunk) or None, got {micro_batch!r}."
                )
            if micro_batch < 1:
                raise ValueError(f"micro_batch must be a positive int or None, got {micro_batch!r}.")
            micro_batch = int(micro_batch)
        self.register_coeff_buffer("beta", beta)
        self.micro_batch = micro_batch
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
            scores = path_scores(self._transition_log_prob(batch.transitions), batch.path_index, batch.path_weight)
            terms, scores = self._terms(scores, batch)
            out = {"loss_tm": masked_mean(terms.kl, terms.informative)}
            out.update(self._reference_kl_terms(batch.transitions, batch.path_index, batch.path_weight))
        else:
            out, terms, scores = self._two_pass_forward(batch)
        out.update(diagnostics_from_terms(terms, scores))
        return TensorDict(out, batch_size=[])

    def _coefficient_checks(self):
        # beta is schedulable (loss.beta = ...): checked with the batch, in the same host sync.
        beta = self.beta.detach()
        return [(~torch.isfinite(beta) | (beta < 0), lambda: f"beta must be a finite scalar >= 0, got {beta.item()}.")]

    def _terms(self, scores: torch.Tensor, batch: GroupBatch) -> tuple[MatchingTerms, torch.Tensor]:
        """Validates the scores, anchors them if asked, and computes the matching terms.

        Returns ``(terms, policy scores)``: unchanged scores for the paper's target. The
        anchored target matches ``pi_ref * exp(beta R~)`` with importance weights against
        the sampling policy: ``log q = beta R~ + s_ref - s_old + c`` and ``log p = s - s_old + c``.
        """
        prior, reference_scores = None, None
        if self.target == "anchored":
            with torch.no_grad():
                reference_log_prob = self._maybe_chunked(self._reference_log_prob, batch.transitions)
            reference_scores = path_scores(reference_log_prob, batch.path_index, batch.path_weight)
        self._check_scores(scores, batch.reward, reference_scores)
        if self.target == "anchored":
            old_scores = path_scores(batch.sample_log_prob, batch.path_index, batch.path_weight)
            scores, prior = scores - old_scores, reference_scores - old_scores
        terms = matching_terms(
            scores, batch.reward, self.beta.detach(), self.reward_eps, prior, self.standardize_rewards,
            standardize_eps=self.standardize_eps, uniform_uninformative=True,
        )
        return terms, scores

    def _reference_log_prob(self, transitions: TensorDictBase) -> torch.Tensor:
        return self.reference_actor.log_prob(transitions, **self._log_prob_kwargs)

    def _two_pass_forward(self, batch: GroupBatch):
        transitions, path_index, path_weight = batch.transitions, batch.path_index, batch.path_weight
        num_transitions = transitions.batch_size[-1]
        with torch.no_grad():
            log_prob = self._maybe_chunked(self._transition_log_prob, transitions)
            terms, scores = self._terms(path_scores(log_prob, path_index, path_weight), batch)
            loss_value = masked_mean(terms.kl, terms.informative)
            log_prob_coef = transition_credit(credit_from_terms(terms), path_index, path_weight, num_transitions)
            values, kl_coef = [loss_value], None
            if self.kl_to_ref_coeff is not None:
                used = used_transitions(path_index, path_weight, num_transitions)
                kl_to_ref = masked_mean(self._maybe_chunked(self._transition_reference_kl, transitions), used)
                kl_coef = self.kl_to_ref_coeff * used.to(kl_to_ref.dtype) / used.sum().clamp_min(1)
                values.append(self.kl_to_ref_coeff * kl_to_ref)
        params = [p for p in self.actor_network.parameters() if p.requires_grad]

        def backward_fn(grad_outputs):
            return self._micro_batched_gradients(
                transitions, params, log_prob_coef, kl_coef, grad_outputs
            )

        losses = two_pass_loss(values, params, backward_fn)
        out = {"loss_tm": losses[0]}
        if self.kl_to_ref_coeff is not None:
            out["loss_kl_to_ref"], out["kl_to_ref"] = losses[1], kl_to_ref
        return out, terms, scores

    def _maybe_chunked(self, per_transition_fn, transitions: TensorDictBase) -> torch.Tensor:
        """``per_transition_fn`` over at most ``micro_batch`` transitions at a time (if set)."""
        if self.micro_batch is None:
            return per_transition_fn(transitions)
        flat = transitions.reshape(-1)
        pieces = [per_transition_fn(flat[start : start + self.micro_batch])
                  for start in range(0, flat.batch_size[0], self.micro_batch)]
        return torch.cat(pieces).reshape(transitions.batch_size)

    def _micro_batched_gradients(self, transitions, params, log_prob_coef, kl_coef, grad_outputs):
        flat = transitions.reshape(-1)
        coefficients = [grad_outputs[0] * log_prob_coef.reshape(-1)]
        if kl_coef is not None:
            coefficients.append(grad_outputs[1] * kl_coef.reshape(-1))
        # Transitions whose every coefficient is zero contribute nothing: skip them.
        active = torch.stack(coefficients).ne(0).any(0).nonzero().squeeze(-1)
        grads = [torch.zeros_like(p) for p in params]
        for chunk_index in active.split(self.micro_batch):
            chunk = flat[chunk_index]
            with torch.enable_grad():
                objective = (coefficients[0][chunk_index] * self._transition_log_prob(chunk)).sum()
                if kl_coef is not None:
                    kl = self._transition_reference_kl(chunk)
                    objective = objective + (coefficients[1][chunk_index] * kl).sum()
                chunk_grads = torch.autograd.grad(objective, params, allow_unused=True)
            for total, grad in zip(grads, chunk_grads):
                if grad is not None:
                    total.add_(grad)
        return grads
