"""Relative trajectory balance (log-variance / VarGrad) over trajectory groups, as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import nn

from torchrl_tmpo.checks import DeferredCheck, check_choice, check_integer, check_number
from torchrl_tmpo.data.trajectory_groups import MissingEntryError
from torchrl_tmpo.objectives.common import GroupBatch, TrajectoryGroupLoss, batch_constant
from torchrl_tmpo.objectives.functional import (
    _statistics_dtype,
    kl_budget_temperature,
    masked_mean,
    path_scores,
)
from torchrl_tmpo.objectives.trajectory_matching import BUDGET_DIAGNOSTICS, check_temperature_arguments

__all__ = ["LOG_PARTITIONS", "TrajectoryBalanceLoss"]

LOG_PARTITIONS = ("group_mean", "learned")
"""The log-partition estimates of :class:`TrajectoryBalanceLoss`: each group's own
(``"group_mean"``, the log-variance loss) or a learned parameter per context (``"learned"``)."""


class TrajectoryBalanceLoss(TrajectoryGroupLoss):
    """Relative trajectory balance against a frozen reference: ``pi_theta ∝ pi_ref exp(beta R)``.

    For each group of K trajectories sampled under one context (by any policy), with
    ``s_theta`` the current path scores, ``s_ref`` the reference's and ``R`` the rewards, the
    residual of trajectory ``i`` is ``d_i = s_theta,i - s_ref,i - beta R_i`` and the loss is

    * ``log_partition="group_mean"`` (log-variance / VarGrad): the within-group variance of
      ``d``, ``L_group = (1/K) sum_i (d_i - mean_j d_j)^2``, whose log-partition estimate is
      ``log Z = -mean_j d_j``; ``loss_trajectory_balance`` is the mean of ``L_group`` over
      **all** groups;
    * ``log_partition="learned"`` (relative trajectory balance, Venkatraman et al. 2024): a
      learned ``log Z[c]`` per context ``c`` (the ``nn.Parameter`` :attr:`log_partition`,
      ``[num_contexts]``, initialized at 0 and returned by :meth:`parameters`), and the loss is
      the mean over trajectories of ``(log Z[c] + d_i)^2``. At the optimum
      ``log Z[c] = log E_{pi_ref}[exp(beta R) | c]``.

    Every group enters the loss, informative or not (``reward_eps`` does not filter here): a
    group of equal rewards still has a residual that differs between its trajectories through
    ``s_theta - s_ref``, and it pulls ``pi_theta`` toward ``pi_ref`` there.

    The gradient is, exactly, ``grad L_group = (2/K) sum_i (d_i - mean d) grad s_theta,i =
    -(2/K) sum_i (A_i - mean A) grad s_theta,i`` with ``A_i = beta R_i - (s_theta,i -
    s_ref,i)``: minus twice REINFORCE with a group-mean baseline on the KL-regularized
    objective ``E[beta R] - KL(pi_theta || pi_ref)``, when the groups are sampled on-policy.

    Its minimizer (``d`` constant on the support of the sampling policy) is
    ``pi_theta ∝ pi_ref exp(beta R)`` whatever policy the trajectories came from: training
    off-policy (from a replay buffer, or from another policy's samples,
    :func:`~torchrl_tmpo.trainers.replay_train_step`) needs no importance weights, and the
    recorded ``sample_log_prob`` is not read (except by ``kl_budget``). With a finite family
    the fixed point is the least-squares projection: for a histogram policy, ``log p(bin) =
    log p_ref(bin) + beta E_behaviour[R | bin] + const``.

    The reference log-densities are computed once per batch on the used transitions and cached
    in it (:meth:`cache_reference_log_prob`). Statistics are computed in float32 or wider (float64
    with ``kl_budget``). ``micro_batch`` (the core's two-pass gradient) works with both
    log-partitions: the learned one's gradient is added exactly from the residuals of the forward.

    Args:
        actor: the policy being trained, ``log_prob(transitions[, reduction=]) -> [*batch]``.
        reference_actor: the frozen reference ``pi_ref`` (required; e.g. ``copy.deepcopy(actor)``),
            frozen in place and not returned by :meth:`parameters`.

    Keyword Args:
        beta: inverse temperature on the raw rewards, a schedulable buffer (``loss.beta = 0.5``
            updates it in place); default 1.
        kl_budget: instead of ``beta`` (exclusive): each group's temperature is solved so that the
            tilted reference ``r exp(beta R)`` on its samples (``r`` the self-normalized weights
            ``s_ref - s_old``, ``s_old`` from the recorded ``sample_log_prob``) is ``kl_budget``
            nats from ``r`` (:func:`~torchrl_tmpo.objectives.functional.kl_budget_temperature`),
            detached. Training then does not depend on the reward's scale. Adds the diagnostics
            :data:`~torchrl_tmpo.objectives.trajectory_matching.BUDGET_DIAGNOSTICS` (averaged over
            informative groups).
        kl_budget_scope: ``"batch"`` (default, one temperature for the batch) or ``"group"`` (one per group),
            as in :class:`~torchrl_tmpo.objectives.TrajectoryMatchingLoss`.
        log_partition: ``"group_mean"`` (default) or ``"learned"`` (see above).
        num_contexts: with ``"learned"``, how many log-partitions: one shared scalar when 1 (no key
            needed), else one per context, indexed by ``tensor_keys.context_index``, a ``[G]``
            long entry with values in ``[0, num_contexts)``.
        reward_eps: threshold of the informative-group mask (only the ``kl_budget`` diagnostics
            read it).
        score_reduction: ``"sum"`` (exact path density) or ``"mean"`` over event dims.
        micro_batch: if set (a positive int), the two-pass exact gradient: the forward builds no
            graph through the actor and ``backward()`` recomputes at most ``micro_batch``
            transitions at a time.
        trust_region, trust_region_mode, trust_region_multiplier: a trust region to the policy
            that collected the batch, for several epochs per batch, as in
            :class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss`.
        validate: when batches are validated: ``"always"`` (default: every forward, two host reads),
            ``"once_per_batch"`` (once per batch object, by :meth:`cache_batch` or its first forward; its
            later forwards read nothing back), ``"first_batch"`` or ``"never"``; see
            :class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss` (*Validation and the fast path*).

    Returns (from ``forward``):
        TensorDict with ``loss_trajectory_balance`` and the detached diagnostics ``residual_std``
        (mean over groups of the within-group std of ``d``), ``log_partition`` (mean over groups
        of the log-partition used: ``-mean d`` or the learned ``log Z[c]``) and ``score_gap``
        (mean ``s_theta - s_ref``), plus the budget's diagnostics with ``kl_budget``.

    Raises:
        ValueError: without a reference actor, with both ``beta`` and ``kl_budget``, an unknown
            ``log_partition``, a bad ``num_contexts``; on a batch whose context index has the
            wrong shape, dtype or values (naming the key).

    Examples:
        >>> import copy
        >>> from torchrl_tmpo.collectors import IndependentGroupCollector
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> actor = GaussianStepActor(event_dim=2)
        >>> loss = TrajectoryBalanceLoss(actor, copy.deepcopy(actor), beta=0.5, log_partition="learned")
        >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=3, group_size=4,
        ...                                       contexts=torch.zeros(3, 2), sample_kwargs={"num_steps": 3})
        >>> out = loss(next(iter(collector)))
        >>> out["loss_trajectory_balance"].backward()
        >>> loss.log_partition.grad.shape, out["score_gap"].item()  # the actor starts at the reference
        (torch.Size([1]), 0.0)
        >>> sorted(out.keys())
        ['log_partition', 'loss_trajectory_balance', 'residual_std', 'score_gap']
    """

    _schedulable_buffers = frozenset({"beta"})
    _validated_coefficients = ("beta",)
    term_keys = ("loss_trajectory_balance", "residual_std", "log_partition", "score_gap")

    @dataclass
    class _AcceptedKeys(TrajectoryGroupLoss._AcceptedKeys):
        """Configurable keys: the core's (:class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss`) and:

        Attributes:
            context_index: ``[G]`` long index of each group's context, in ``[0, num_contexts)``:
                which learned log-partition the group uses (read only with
                ``log_partition="learned"`` and ``num_contexts > 1``).
        """

        context_index: NestedKey = "context_index"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor: nn.Module,
        reference_actor: nn.Module | None = None,
        *,
        beta: float | None = None,
        kl_budget: float | None = None,
        kl_budget_scope: str = "batch",
        log_partition: str = "group_mean",
        num_contexts: int = 1,
        reward_eps: float = 1e-6,
        score_reduction: str = "sum",
        micro_batch: int | None = None,
        trust_region: float | None = None,
        trust_region_mode: str = "mask",
        trust_region_multiplier: float | None = None,
        validate: str = "always",
    ) -> None:
        if reference_actor is None:
            raise ValueError(
                "TrajectoryBalanceLoss needs a reference_actor (the frozen policy pi_ref that the residual "
                "s_theta - s_ref - beta R is measured against), e.g. copy.deepcopy(actor)."
            )
        super().__init__(
            actor,
            score_reduction=score_reduction,
            reference_actor=reference_actor,
            reward_eps=reward_eps,
            micro_batch=micro_batch,
            trust_region=trust_region,
            trust_region_mode=trust_region_mode,
            trust_region_multiplier=trust_region_multiplier,
            validate=validate,
        )
        if check_temperature_arguments(beta, kl_budget):
            self.term_keys = (*type(self).term_keys, *BUDGET_DIAGNOSTICS)
        beta = 1.0 if beta is None else beta
        check_number("beta", beta, minimum=0)
        self.log_partition_mode = check_choice("log_partition", log_partition, LOG_PARTITIONS)
        self.num_contexts = check_integer("num_contexts", num_contexts, minimum=1)
        if self.num_contexts > 1 and self.log_partition_mode != "learned":
            raise ValueError(
                f"num_contexts={self.num_contexts} needs log_partition='learned' (the group-mean estimate is "
                "per group already)."
            )
        self.kl_budget = kl_budget
        self.kl_budget_scope = check_choice("kl_budget_scope", kl_budget_scope, ("group", "batch"))
        self.register_coeff_buffer("beta", beta)
        if self.log_partition_mode == "learned":
            self.log_partition = nn.Parameter(torch.zeros(self.num_contexts))
        else:
            self.log_partition = None
        # Per-forward state (the batch's context index, the residuals for the two-pass log Z gradient).
        self._context_index: torch.Tensor | None = None
        self._partition_residual: tuple[torch.Tensor, torch.Tensor | None] | None = None

    @property
    def _reads_reference_log_prob(self) -> bool:
        return True

    @property
    def _reads_sample_log_prob(self) -> bool:
        return self.kl_budget is not None

    @property
    def _reads_context_index(self) -> bool:
        return self.log_partition_mode == "learned" and self.num_contexts > 1

    @property
    def in_keys(self) -> list:
        in_keys = super().in_keys
        return [*in_keys, self.tensor_keys.context_index] if self._reads_context_index else in_keys

    # ------------------------------------------------------------------ context index

    def _read_context_index(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """The batch's ``[*groups]`` long context index (None when not read); its values are checked later."""
        if not self._reads_context_index:
            return None
        key = self.tensor_keys.context_index
        if self._is_flat_layout(tensordict):
            raise ValueError(
                f"TrajectoryBalanceLoss with num_contexts={self.num_contexts} reads one context index per group "
                f"at {key!r}, so it needs the grouped layout: regroup the flat layout with "
                "torchrl_tmpo.data.group_by_id and give the index as a [G] entry."
            )
        index = tensordict.get(key, None)
        if index is None:
            present = ", ".join(sorted(map(str, tensordict.keys(True, True))))
            raise MissingEntryError(
                f"TrajectoryBalanceLoss with num_contexts={self.num_contexts} needs each group's context index at "
                f"{key!r} ([G] long, in [0, {self.num_contexts})), whose batch has: {present}. Point to it with "
                "loss.set_keys(context_index=...)."
            )
        if not isinstance(index, torch.Tensor) or index.dtype == torch.bool or index.is_floating_point() \
                or index.is_complex():
            kind = index.dtype if isinstance(index, torch.Tensor) else type(index).__name__
            raise ValueError(f"the context index {key!r} must be an integer tensor, got {kind}.")
        return index.long()

    def _coefficient_checks(self) -> list[DeferredCheck]:
        # Checked with the batch, in the same host sync: the schedulable beta and the context index values.
        beta = self.beta.detach()
        checks: list[DeferredCheck] = [
            (~torch.isfinite(beta) | (beta < 0), lambda: f"beta must be a finite number >= 0, got {beta.item()}.")
        ]
        index = self._context_index
        if index is not None:
            bad = (index < 0) | (index >= self.num_contexts)

            def message() -> str:
                position = tuple(int(i) for i in bad.nonzero()[0].tolist())
                return (
                    f"the context index {self.tensor_keys.context_index!r} holds {int(index[position])} at index "
                    f"{position}; its values must be in [0, num_contexts) = [0, {self.num_contexts})."
                )

            checks.append((bad, message))
        return checks

    def _prepare_batch(self, batch: GroupBatch) -> GroupBatch:
        index = self._context_index
        groups = tuple(batch.reward.shape[:-1])
        if index is not None and tuple(index.shape) != groups:
            raise ValueError(
                f"the context index {self.tensor_keys.context_index!r} has shape {tuple(index.shape)}, expected one "
                f"per group, {groups}."
            )
        return batch

    # ------------------------------------------------------------------ forward

    @property
    def _two_pass(self) -> bool:
        """Whether the core's forward takes its two-pass (``micro_batch``) path."""
        return self.micro_batch is not None and torch.is_grad_enabled()

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Reads one batch and returns ``loss_trajectory_balance`` and its diagnostics.

        Args:
            tensordict: the trajectory-group TensorDict (the flat layout only without a context index).

        Returns:
            A TensorDict of scalars with the keys :attr:`out_keys`.
        """
        self._context_index = self._read_context_index(tensordict)
        self._partition_residual = None
        try:
            out = super().forward(tensordict)
            if self._partition_residual is not None:
                # The two-pass path wires the loss to the actor's parameters only: add the learned
                # log-partition's (exact) gradient through a term of value 0.
                residual, index = self._partition_residual
                partial = self._balance(residual, self._learned_log_partition(residual, index)).square().mean()
                key = "loss_trajectory_balance"
                out.set(key, out.get(key) + (partial - partial.detach()).to(out.get(key).dtype))
        finally:
            self._context_index = None
            self._partition_residual = None
        return out

    def _learned_log_partition(self, residual: torch.Tensor, index: torch.Tensor | None) -> torch.Tensor:
        """``log Z[c]`` of each group, ``[*groups]``, in the residual's dtype (differentiable)."""
        log_partition = self.log_partition.to(residual.dtype)
        if index is None:
            return log_partition.expand(residual.shape[:-1])
        return log_partition[index]

    @staticmethod
    def _balance(residual: torch.Tensor, log_partition: torch.Tensor) -> torch.Tensor:
        """``log Z + d`` per trajectory, ``[*groups, K]``."""
        return residual + log_partition.unsqueeze(-1)

    def loss_terms(self, log_prob: torch.Tensor, scores: torch.Tensor, batch: GroupBatch) -> dict[str, torch.Tensor]:
        """``loss_trajectory_balance`` and the diagnostics, from the scores and the reference scores."""
        dtype = _statistics_dtype(scores, batch.reward, batch.reference_scores)
        # What does not depend on the actor (the tilted rewards, the kl_budget solve): once per batch on the fast path.
        constants = batch_constant(batch, "balance_target", lambda: self._balance_target(batch, dtype),
                                   self.beta, self.kl_budget, self.kl_budget_scope, dtype)
        dtype = constants["dtype"]
        gap = scores.to(dtype) - constants["reference"]
        residual = gap - constants["tilted_reward"]
        if self.log_partition_mode == "group_mean":
            log_partition = -residual.mean(-1)
        else:
            log_partition = self._learned_log_partition(residual, self._context_index)
            if self._two_pass:
                self._partition_residual = (residual.detach(), self._context_index)
        balance = self._balance(residual, log_partition)
        out = {"loss_trajectory_balance": balance.square().mean()}
        with torch.no_grad():
            out["residual_std"] = residual.std(-1, correction=0).mean()
            out["log_partition"] = log_partition.mean()
            out["score_gap"] = gap.mean()
            if constants["budget"] is not None:  # a copy: no output shares memory with the memoized constants
                out.update(zip(BUDGET_DIAGNOSTICS, constants["budget"].clone().unbind()))
        return out

    def _balance_target(self, batch: GroupBatch, dtype: torch.dtype) -> dict:
        """The batch's constants: ``beta R`` (``beta`` solved with ``kl_budget``, in float64 then), the
        reference scores in the statistics dtype, and the budget's diagnostics (stacked; None without it)."""
        reference = batch.reference_scores
        beta = self.beta.detach().to(dtype)
        budget = None
        if self.kl_budget is not None:
            old_scores = path_scores(batch.sample_log_prob, batch.path_index, batch.path_weight)
            prior = reference - old_scores  # the reference's log-weights on the samples
            solved, target_kl = kl_budget_temperature(batch.reward, prior, self.kl_budget,
                                                      per_group=self.kl_budget_scope == "group")
            dtype, beta = torch.float64, solved.unsqueeze(-1)  # detached, in the solve's precision
        tilted_reward = beta * batch.reward.to(dtype)
        if self.kl_budget is not None:
            log_target = torch.log_softmax(prior.to(dtype) + tilted_reward, -1)
            values = {"beta_solved": solved, "target_kl_to_reference": target_kl,
                      "target_effective_sample_size": 1.0 / log_target.mul(2).exp().sum(-1)}
            budget = torch.stack([masked_mean(values[name], batch.informative) for name in BUDGET_DIAGNOSTICS])
        return {"dtype": dtype, "reference": reference.to(dtype), "tilted_reward": tilted_reward, "budget": budget}
