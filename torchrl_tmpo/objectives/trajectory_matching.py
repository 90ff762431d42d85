"""Uni-TMPO's trajectory-matching loss as a TorchRL ``LossModule``."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_tmpo.data.trajectory_groups import MissingEntryError
from torchrl_tmpo.objectives.common import TrajectoryGroupLoss
from torchrl_tmpo.objectives.functional import (
    _check_beta,
    masked_mean,
    matching_diagnostics,
    path_scores,
    trajectory_credit,
    trajectory_matching_loss,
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
    zero with a zero gradient when no group is informative.

    Args:
        actor: module with ``log_prob(transitions) -> Tensor[transitions.batch_size]``.

    Keyword Args:
        beta: inverse temperature of the target, a schedulable buffer
            (``loss.beta = 0.5`` updates it in place).
        reward_eps: informative-group threshold epsilon_R.
        score_reduction: ``"sum"`` (exact density, the paper) or ``"mean"`` over event dims.
        reference_actor: frozen reference policy for a separate ``loss_ref_kl`` term.
        ref_kl_coef: its coefficient (mean per-transition Gaussian KL over used transitions).
        target: ``"paper"`` (default): ``q = softmax(beta R~)``, ``p = softmax(s)``.
            ``"anchored"``: match ``pi_ref * exp(beta R~)`` through importance weights
            against the sampling policy, ``q ∝ exp(beta R~ + s_ref - s_old)`` and
            ``p ∝ exp(s - s_old)`` (needs ``reference_actor`` and the recorded
            ``sample_log_prob``). Its fixed point is the KL-regularized optimum
            ``pi ∝ pi_ref exp(beta R~)``; see ``docs/architecture.md``.
        standardize_rewards: ``True`` (the paper) standardizes rewards within each group;
            ``False`` uses ``q ∝ exp(beta R)`` with beta an explicit inverse temperature.
        micro_batch: if set, the two-pass exact gradient: the forward pass builds no
            graph and ``backward()`` recomputes at most ``micro_batch`` transitions at
            a time. Same gradient, memory flat in K and U. Gradients then reach only
            the actor's parameters (not tensors upstream of the input).

    Returns (from ``forward``):
        TensorDict with ``loss_tm`` (+ ``loss_ref_kl``) and detached diagnostics
        ``kl``, ``frac_informative``, ``target_entropy``, ``policy_entropy``,
        ``policy_max_prob``, ``score_std`` (+ ``ref_kl``).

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

    _schedulable_buffers = frozenset({"beta", "ref_kl_coef"})

    def __init__(
        self,
        actor: nn.Module,
        *,
        beta: float = 1.0,
        reward_eps: float = 1e-6,
        score_reduction: str = "sum",
        reference_actor: nn.Module | None = None,
        ref_kl_coef: float | None = None,
        micro_batch: int | None = None,
        target: str = "paper",
        standardize_rewards: bool = True,
    ) -> None:
        super().__init__(
            actor,
            score_reduction=score_reduction,
            reference_actor=reference_actor,
            ref_kl_coef=ref_kl_coef,
        )
        _check_beta(beta)
        if target not in _TARGETS:
            raise ValueError(f"target must be one of {_TARGETS}, got {target!r}.")
        if target == "anchored" and reference_actor is None:
            raise ValueError("target='anchored' needs a reference_actor (the policy to anchor to).")
        if target == "paper" and reference_actor is not None and ref_kl_coef is None:
            raise ValueError("reference_actor is unused: give ref_kl_coef or target='anchored'.")
        if micro_batch is not None and (not isinstance(micro_batch, int) or micro_batch < 1):
            raise ValueError(f"micro_batch must be a positive int or None, got {micro_batch!r}.")
        self.register_coeff_buffer("beta", beta)
        self.reward_eps = reward_eps
        self.micro_batch = micro_batch
        self.target = target
        self.standardize_rewards = standardize_rewards

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_tm", "kl", "frac_informative", "target_entropy", "policy_entropy",
                "policy_max_prob", "score_std"]
        return keys + (["loss_ref_kl", "ref_kl"] if self.ref_kl_coef is not None else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        transitions, reward, path_index, path_weight = self._read_groups(tensordict)
        if self.micro_batch is None:
            scores = path_scores(self._transition_log_prob(transitions), path_index, path_weight)
            self._check_scores(scores, reward)
            scores, prior = self._anchor(scores, transitions, path_index, path_weight)
            loss = trajectory_matching_loss(scores, reward, *self._target_args(prior))
            out = {"loss_tm": loss}
            out.update(self._reference_kl_terms(transitions, path_index, path_weight))
        else:
            out, scores, prior = self._two_pass_forward(transitions, reward, path_index, path_weight)
        out.update(matching_diagnostics(scores, reward, *self._target_args(prior)))
        return TensorDict(out, batch_size=[])

    def _target_args(self, prior):
        return self.beta.detach(), self.reward_eps, prior, self.standardize_rewards

    def _anchor(self, scores, transitions, path_index, path_weight):
        """``(policy scores, target log-prior)``: unchanged for the paper's target.

        The anchored target matches ``pi_ref * exp(beta R~)`` with importance weights
        against the sampling policy: ``log q = beta R~ + s_ref - s_old + c`` and
        ``log p = s - s_old + c``.
        """
        if self.target == "paper":
            return scores, None
        sample_log_prob = transitions.get(self.tensor_keys.sample_log_prob, None)
        if sample_log_prob is None:
            raise MissingEntryError(
                f"target='anchored' needs the sampling-time log-density at {self.tensor_keys.sample_log_prob!r} "
                f"inside {self.tensor_keys.transitions!r}."
            )
        with torch.no_grad():
            reference_log_prob = self._maybe_chunked(self._reference_log_prob, transitions)
        old_scores = path_scores(sample_log_prob, path_index, path_weight)
        reference_scores = path_scores(reference_log_prob, path_index, path_weight)
        return scores - old_scores, reference_scores - old_scores

    def _reference_log_prob(self, transitions: TensorDictBase) -> torch.Tensor:
        return self.reference_actor.log_prob(transitions, **self._log_prob_kwargs)

    def _two_pass_forward(self, transitions, reward, path_index, path_weight):
        num_transitions = transitions.batch_size[-1]
        with torch.no_grad():
            log_prob = self._maybe_chunked(self._transition_log_prob, transitions)
            scores = path_scores(log_prob, path_index, path_weight)
            self._check_scores(scores, reward)
            scores, prior = self._anchor(scores, transitions, path_index, path_weight)
            loss_value = trajectory_matching_loss(scores, reward, *self._target_args(prior))
            credit = trajectory_credit(scores, reward, *self._target_args(prior))
            log_prob_coef = transition_credit(credit, path_index, path_weight, num_transitions)
            values, kl_coef = [loss_value], None
            if self.ref_kl_coef is not None:
                used = used_transitions(path_index, path_weight, num_transitions)
                ref_kl = masked_mean(self._maybe_chunked(self._transition_reference_kl, transitions), used)
                kl_coef = self.ref_kl_coef * used.to(ref_kl.dtype) / used.sum().clamp_min(1)
                values.append(self.ref_kl_coef * ref_kl)
        params = [p for p in self.actor_network.parameters() if p.requires_grad]

        def backward_fn(grad_outputs):
            return self._micro_batched_gradients(
                transitions, params, log_prob_coef, kl_coef, grad_outputs
            )

        losses = two_pass_loss(values, params, backward_fn)
        out = {"loss_tm": losses[0]}
        if self.ref_kl_coef is not None:
            out["loss_ref_kl"], out["ref_kl"] = losses[1], ref_kl
        return out, scores, prior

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
