"""The reward-maximization baseline (Flow-GRPO / pi_RL) on the trajectory-group layout."""

from __future__ import annotations

import torch
from torch import nn

from torchrl_tmpo.checks import check_number
from torchrl_tmpo.objectives.common import GroupBatch, TrajectoryGroupLoss, batch_constant
from torchrl_tmpo.objectives.functional import (
    _masked_mean,
    _statistics_dtype,
    group_advantage,
    group_relative_policy_loss,
    informative_groups,
    kl_penalized_rewards,
    path_scores,
)

__all__ = ["ADAPTIVE_KL_COEFF_BOUNDS", "FlowGRPOLoss"]

ADAPTIVE_KL_COEFF_BOUNDS = (1e-6, 1e6)
"""The range of the adaptive ``kl_in_reward_coeff`` (``kl_target``): without a bound, a target the policy
cannot reach doubles it on every batch until it overflows (WallDetour diverged after ~130 batches)."""


class FlowGRPOLoss(TrajectoryGroupLoss):
    """Group-relative PPO-clipped policy gradient over stochastic transitions.

    The paper's "Reward Maximization" baseline: each trajectory's advantage is its
    group-standardized reward ``A_i = (R_i - mean) / (std + advantage_eps)`` (the same
    standardization as the matching target,
    :func:`~torchrl_tmpo.objectives.functional.group_advantage`), applied with a
    clipped importance ratio to every stochastic transition on its path::

        loss = mean_i [ sum_l w_il * max(-A_i r_il, -A_i clip(r_il, 1-e, 1+e)) / sum_l w_il ]

    with ``r = exp(log_prob - sample_log_prob)``. The mean runs over all K
    trajectories of all groups. Uninformative groups (``max R - min R <= reward_eps``,
    the matching loss's rule) have advantage exactly 0, so a constant group whose mean
    is not representable pushes nothing. Statistics and ratios are computed in float32
    or wider whatever the input dtype. Inputs are validated as described in
    :class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss` (the recorded log-density
    included).

    Args:
        actor: module with ``log_prob(transitions) -> Tensor[transitions.batch_size]``; a
            TorchRL ``ProbabilisticActor`` wrapped in :class:`~torchrl_tmpo.modules.DistributionActor`
            (which the loss cannot do itself: objectives do not import modules).

    Keyword Args:
        clip_epsilon: PPO clip range (Flow-GRPO uses 1e-4 for images, pi_RL 0.2).
        advantage_eps: standardization epsilon, added to each group's reward std.
        reward_eps: informative-group threshold: groups with ``max R - min R <= reward_eps``
            get advantage 0 (and count as uninformative in ``frac_informative``).
        score_reduction, reference_actor, kl_to_ref_coeff: as in
            :class:`~torchrl_tmpo.objectives.TrajectoryMatchingLoss` (``kl_to_ref_coeff``
            is Flow-GRPO's own KL term, added to the objective). The recorded
            ``sample_log_prob`` must use the same ``score_reduction``: a batch whose
            recorded reduction code (``sample_log_prob_reduction``) differs is refused.
        kl_in_reward_coeff: the other form of the KL anchor (None: off): each
            trajectory's reward becomes ``R - kl_in_reward_coeff * (s_old - s_ref)``
            (:func:`~torchrl_tmpo.objectives.functional.kl_penalized_rewards`, path scores
            of the recorded and the reference log-densities) before the group
            standardization, so the penalty competes with the reward inside the
            advantage instead of beside it. Needs ``reference_actor`` (scored once per
            batch and cached like the anchored matching target's). The optimum is
            ``pi ∝ pi_ref exp(R / kl_in_reward_coeff)``: the anchored matching target's
            fixed point at ``beta = 1 / kl_in_reward_coeff``. A schedulable buffer.
        kl_target: adapt ``kl_in_reward_coeff`` to this KL to the reference (None: fixed), in
            nats per trajectory (the units of the matching loss's ``kl_budget``), by PPO's
            adaptive-KL rule (TorchRL's ``KLPENPPOLoss``) on the measured ``kl_in_reward``
            (the mean ``s_old - s_ref`` over trajectories, a Monte Carlo estimate of
            KL(pi_old || pi_ref) of the trajectories): ``coeff *= kl_increment`` if it
            exceeds ``1.5 * kl_target``, ``coeff *= kl_decrement`` if it is below
            ``kl_target / 1.5``, unchanged in between. The rule runs once per collected
            batch, in :meth:`after_batch` (``s_old`` is recorded, so the measurement does not
            change across the epochs of one batch): each forward in training mode with grad
            enabled adds its measurement to an accumulator (persistent buffers
            ``kl_in_reward_sum`` / ``kl_in_reward_count``, tensor ops, no host sync), and
            :meth:`after_batch` applies the rule to their mean and resets them.
            :func:`~torchrl_tmpo.trainers.train_step` calls it after its epochs. Needs
            ``reference_actor``; ``kl_in_reward_coeff`` is the initial coefficient (> 0;
            default 1.0). Adds the diagnostic ``kl_in_reward_coeff`` (the value this forward
            used).
        kl_increment: the factor above the band (>= 1; TorchRL's name).
        kl_decrement: the factor below the band (in ``(0, 1]``; TorchRL's name).
        trust_region, trust_region_mode, trust_region_multiplier: a trust region to the
            behaviour policy for several epochs per batch, as in
            :class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss` (``"mask"``: transitions more
            than ``trust_region`` nats from the behaviour policy get no gradient, on top of the
            ratio clip; ``"lagrange"``: the penalty ``loss_trust_region``). Needs the actor's
            ``transition_moments``.
        micro_batch: if set (a positive int), the two-pass exact gradient, as in
            :class:`~torchrl_tmpo.objectives.TrajectoryMatchingLoss`. The clipped surrogate
            is not linear in ``log_prob``, but after the no-grad pass its derivative w.r.t.
            each transition's ``log_prob`` is known (``-A r`` where the unclipped branch is
            active, 0 where the clip is; the core takes it with autograd), so the
            micro-batched backward gives the one-pass gradient. Memory flat in K and U;
            gradients reach only the actor's parameters.
        validate: when batches are validated: ``"always"`` (default: every forward, two host reads),
            ``"once_per_batch"`` (once per batch object, by :meth:`cache_batch` or its first forward; its
            later forwards read nothing back), ``"first_batch"`` or ``"never"``; see
            :class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss` (*Validation and the fast path*).

    Returns (from ``forward``):
        TensorDict with ``loss_objective`` (+ ``loss_kl_to_ref``) and detached
        diagnostics ``ratio_mean``, ``clip_fraction``, ``kl_approx``,
        ``advantage_abs_mean``, ``frac_informative`` (+ ``kl_to_ref``; + ``kl_in_reward``,
        the mean ``s_old - s_ref`` over trajectories, with ``kl_in_reward_coeff``; +
        ``kl_in_reward_coeff`` with ``kl_target``; + ``loss_trust_region``,
        ``trust_region_kl``, ``trust_region_masked_fraction`` / ``trust_region_multiplier``
        with ``trust_region``).

    Examples:
        >>> from torchrl_tmpo.collectors import IndependentGroupCollector
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> actor = GaussianStepActor(event_dim=2)
        >>> loss = FlowGRPOLoss(actor, clip_epsilon=0.2)
        >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=4, group_size=8,
        ...                                       contexts=torch.zeros(4, 2), sample_kwargs={"num_steps": 3})
        >>> td = next(iter(collector))
        >>> out = loss(td)
        >>> out["loss_objective"].backward()
        >>> round(out["ratio_mean"].item(), 5)  # on-policy: the ratio is exactly 1
        1.0
    """

    _schedulable_buffers = frozenset({"clip_epsilon", "kl_to_ref_coeff", "kl_in_reward_coeff"})
    _validated_coefficients = ("clip_epsilon",)
    term_keys = ("loss_objective", "ratio_mean", "clip_fraction", "kl_approx", "advantage_abs_mean",
                 "frac_informative")

    def __init__(
        self,
        actor: nn.Module,
        *,
        clip_epsilon: float = 0.2,
        advantage_eps: float = 1e-8,
        reward_eps: float = 1e-6,
        score_reduction: str = "sum",
        reference_actor: nn.Module | None = None,
        kl_to_ref_coeff: float | None = None,
        kl_in_reward_coeff: float | None = None,
        micro_batch: int | None = None,
        kl_target: float | None = None,
        kl_increment: float = 2.0,
        kl_decrement: float = 0.5,
        trust_region: float | None = None,
        trust_region_mode: str = "mask",
        trust_region_multiplier: float | None = None,
        validate: str = "always",
    ) -> None:
        if kl_target is not None:
            kl_target = check_number("kl_target", kl_target, minimum=0, strict=True)
            if reference_actor is None:
                raise ValueError(
                    "kl_target adapts kl_in_reward_coeff to the measured KL to the reference, but reference_actor "
                    "is None."
                )
            if kl_in_reward_coeff is None:
                if kl_to_ref_coeff is not None:
                    raise ValueError(
                        "kl_target adapts kl_in_reward_coeff (the KL folded into the reward), not kl_to_ref_coeff: "
                        "give kl_in_reward_coeff=<initial coefficient> with kl_target (kl_to_ref_coeff then stays "
                        "fixed), or drop kl_target."
                    )
                kl_in_reward_coeff = 1.0
            check_number("kl_in_reward_coeff", kl_in_reward_coeff, minimum=0, strict=True)
            kl_increment = check_number("kl_increment", kl_increment, minimum=1)
            kl_decrement = check_number("kl_decrement", kl_decrement, minimum=0, maximum=1)
            if kl_decrement == 0:
                raise ValueError("kl_decrement must be a finite number in (0, 1], got 0.0.")
        if kl_in_reward_coeff is not None:
            if reference_actor is None:
                raise ValueError("kl_in_reward_coeff was given but reference_actor is None.")
            check_number("kl_in_reward_coeff", kl_in_reward_coeff, minimum=0)
        elif reference_actor is not None and kl_to_ref_coeff is None:
            raise ValueError("reference_actor is unused: give kl_to_ref_coeff or kl_in_reward_coeff.")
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
        check_number("clip_epsilon", clip_epsilon, minimum=0, strict=True)
        check_number("advantage_eps", advantage_eps, minimum=0)
        self.register_coeff_buffer("clip_epsilon", clip_epsilon)
        self.advantage_eps = advantage_eps
        if kl_in_reward_coeff is None:
            self.kl_in_reward_coeff = None
        else:
            self.register_coeff_buffer("kl_in_reward_coeff", kl_in_reward_coeff)
        self.kl_target = kl_target
        self.kl_increment, self.kl_decrement = kl_increment, kl_decrement
        if kl_target is not None:
            # The adaptive rule's accumulator of the measured KL over the forwards on one batch.
            self.register_buffer("kl_in_reward_sum", torch.zeros(()))
            self.register_buffer("kl_in_reward_count", torch.zeros((), dtype=torch.long))

    @property
    def _reads_reference_log_prob(self) -> bool:
        return self.kl_in_reward_coeff is not None

    @property
    def _reads_sample_log_prob(self) -> bool:
        return True

    def _all_out_keys(self) -> list[str]:
        keys = super()._all_out_keys() + (["kl_in_reward"] if self.kl_in_reward_coeff is not None else [])
        return keys + (["kl_in_reward_coeff"] if self.kl_target is not None else [])

    def _after_forward(self, out: dict[str, torch.Tensor]) -> None:
        super()._after_forward(out)
        if self.kl_target is not None and self.training and torch.is_grad_enabled():
            with torch.no_grad():
                self.kl_in_reward_sum.add_(out["kl_in_reward"].to(self.kl_in_reward_sum.dtype))
                self.kl_in_reward_count.add_(1)

    def after_batch(self) -> None:
        """With ``kl_target``: PPO's adaptive-KL rule on the mean KL measured since the last call.

        Call once after the updates on each collected batch
        (:func:`~torchrl_tmpo.trainers.train_step` does). ``kl_in_reward_coeff`` is multiplied
        by ``kl_increment`` if the mean ``kl_in_reward`` of the forwards since the last call
        exceeds ``1.5 * kl_target``, by ``kl_decrement`` if it is below ``kl_target / 1.5``,
        and kept within :data:`ADAPTIVE_KL_COEFF_BOUNDS`; the accumulator is then reset. Without a forward since the last call, or without
        ``kl_target``, nothing changes. Tensor ops only (no host sync).

        Examples:
            >>> import copy
            >>> from torchrl_tmpo.collectors import IndependentGroupCollector
            >>> from torchrl_tmpo.toys import GaussianStepActor
            >>> actor = GaussianStepActor(event_dim=2)
            >>> reference = copy.deepcopy(actor)
            >>> with torch.no_grad():
            ...     _ = reference.net[2].bias.add_(1.0)  # a reference far from the sampling policy
            >>> loss = FlowGRPOLoss(actor, reference_actor=reference, kl_target=0.01, kl_in_reward_coeff=0.1)
            >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=2, group_size=4,
            ...                                       contexts=torch.zeros(2, 2), sample_kwargs={"num_steps": 3})
            >>> batch = next(iter(collector))
            >>> for _ in range(3):  # three epochs on one batch: one measurement
            ...     _ = loss(batch)
            >>> loss.after_batch()
            >>> round(loss.kl_in_reward_coeff.item(), 6)  # the KL is far above 1.5 * kl_target: doubled once
            0.2
        """
        super().after_batch()
        if self.kl_target is None:
            return
        with torch.no_grad():
            count = self.kl_in_reward_count
            kl = self.kl_in_reward_sum / count.clamp_min(1)
            coeff = self.kl_in_reward_coeff
            one = torch.ones((), dtype=coeff.dtype, device=coeff.device)
            factor = torch.where(kl > 1.5 * self.kl_target, one * self.kl_increment,
                                 torch.where(kl < self.kl_target / 1.5, one * self.kl_decrement, one))
            # Clamped: a target the policy cannot reach would otherwise double the coefficient on every
            # batch until it overflows to inf (and the penalized rewards to NaN).
            low, high = ADAPTIVE_KL_COEFF_BOUNDS
            coeff.copy_((coeff * torch.where(count > 0, factor, one)).clamp(low, high))
            self.kl_in_reward_sum.zero_()
            count.zero_()

    def _prepare_batch(self, batch: GroupBatch) -> GroupBatch:
        """With ``kl_in_reward_coeff``: the KL-penalized rewards, and their informative mask (the batch's
        constants for a given coefficient: computed once per batch on the fast path)."""
        if self.kl_in_reward_coeff is None:
            return batch
        coeff = self.kl_in_reward_coeff

        def penalized() -> tuple[torch.Tensor, torch.Tensor]:
            reward = kl_penalized_rewards(batch.reward, self._sample_scores(batch), batch.reference_scores,
                                          coeff.detach())
            return reward, informative_groups(reward, self.reward_eps)

        reward, informative = batch_constant(batch, "penalized_reward", penalized, coeff, self.reward_eps)
        return batch._replace(reward=reward, informative=informative)

    @staticmethod
    def _sample_scores(batch: GroupBatch) -> torch.Tensor:
        return batch_constant(batch, "sample_scores",
                              lambda: path_scores(batch.sample_log_prob, batch.path_index, batch.path_weight))

    def _unused_log_prob(self, batch: GroupBatch) -> torch.Tensor:
        # Unused transitions hold the recorded value (ratio 1, weight 0): no ratio there can
        # overflow into a NaN.
        return batch.sample_log_prob

    def _advantage(self, batch: GroupBatch, dtype: torch.dtype) -> dict[str, torch.Tensor]:
        """The batch's constants: the advantages, their diagnostics, and the count of used transitions."""
        advantage = group_advantage(batch.reward, self.advantage_eps, informative=batch.informative)
        statistics = [advantage.abs().mean(), batch.informative.to(dtype).mean()]
        if self.kl_in_reward_coeff is not None:
            reward_dtype = batch.reward.dtype
            statistics.append((self._sample_scores(batch).to(reward_dtype)
                               - batch.reference_scores.to(reward_dtype)).mean())
        # advantage_abs_mean, frac_informative (and kl_in_reward), stacked: one copy per forward.
        return {"advantage": advantage, "used_count": batch.used.sum(), "statistics": torch.stack(statistics)}

    def loss_terms(self, log_prob: torch.Tensor, scores: torch.Tensor, batch: GroupBatch) -> dict[str, torch.Tensor]:
        """``loss_objective``, the path-weighted clipped surrogate, and the ratio diagnostics."""
        dtype = _statistics_dtype(log_prob, batch.sample_log_prob)
        # batch.reward is the penalized reward with kl_in_reward_coeff: a new tensor when the coefficient changed.
        constants = batch_constant(batch, "advantage", lambda: self._advantage(batch, dtype),
                                   batch.reward, self.advantage_eps, dtype)
        out = {
            "loss_objective": group_relative_policy_loss(
                log_prob, batch.sample_log_prob, constants["advantage"], batch.path_index, batch.path_weight,
                self.clip_epsilon,
            )
        }
        with torch.no_grad():
            log_ratio = log_prob.detach().to(dtype) - batch.sample_log_prob.to(dtype)
            ratio = log_ratio.exp()
            # Means over the transitions some path uses, without a host sync: one masked mean of the three.
            per_transition = torch.stack([ratio, ((ratio - 1).abs() > self.clip_epsilon).to(dtype),
                                          (ratio - 1) - log_ratio]).reshape(3, -1)
            means = _masked_mean(per_transition, batch.used.reshape(-1), constants["used_count"], dim=-1)
            # New tensors for the diagnostics: none shares memory with the memoized constants. Not one cat:
            # the ratio diagnostics keep the scores' dtype, the reward statistics the rewards'.
            values = [*means.unbind(), *constants["statistics"].clone().unbind()]
            names = ["ratio_mean", "clip_fraction", "kl_approx", "advantage_abs_mean", "frac_informative"]
            out.update(zip(names + (["kl_in_reward"] if self.kl_in_reward_coeff is not None else []), values))
            if self.kl_target is not None:
                out["kl_in_reward_coeff"] = self.kl_in_reward_coeff.detach().clone()
        return out

    def _coefficient_checks(self):
        # clip_epsilon is schedulable: checked with the batch, in the same host sync.
        clip = self.clip_epsilon.detach()
        return [(~(torch.isfinite(clip) & (clip > 0)),
                 lambda: f"clip_epsilon must be a finite number > 0, got {clip.item()}.")]
