"""The reward-maximization baseline (Flow-GRPO / pi_RL) on the trajectory-group layout."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_tmpo.data.trajectory_groups import MissingEntryError
from torchrl_tmpo.objectives.common import TrajectoryGroupLoss
from torchrl_tmpo.objectives.functional import (
    clipped_surrogate,
    gather_path,
    group_standardize,
    informative_groups,
    used_transitions,
)

__all__ = ["FlowGRPOLoss"]


class FlowGRPOLoss(TrajectoryGroupLoss):
    """Group-relative PPO-clipped policy gradient over stochastic transitions.

    The paper's "Reward Maximization" baseline: each trajectory's advantage is its
    group-standardized reward ``A_i = (R_i - mean) / (std + eps)`` (the same
    :func:`~torchrl_tmpo.objectives.functional.group_standardize` as the
    matching target), applied with a clipped importance ratio to every stochastic
    transition on its path::

        loss = mean_i [ sum_l w_il * max(-A_i r_il, -A_i clip(r_il, 1-e, 1+e)) / sum_l w_il ]

    with ``r = exp(log_prob - sample_log_prob)``. The mean runs over all K
    trajectories of all groups (constant-reward groups have zero advantage).

    Args:
        actor: module with ``log_prob(transitions) -> Tensor[transitions.batch_size]``.

    Keyword Args:
        clip_epsilon: PPO clip range (Flow-GRPO uses 1e-4 for images, pi_RL 0.2).
        advantage_eps: standardization epsilon.
        reward_eps: threshold of the ``frac_informative`` diagnostic.
        score_reduction, reference_actor, ref_kl_coef: as in
            :class:`~torchrl_tmpo.objectives.TrajectoryMatchingLoss`. The recorded
            ``sample_log_prob`` must use the same ``score_reduction``.

    Returns (from ``forward``):
        TensorDict with ``loss_policy`` (+ ``loss_ref_kl``) and detached
        diagnostics ``ratio_mean``, ``clip_fraction``, ``approx_kl``,
        ``advantage_abs_mean``, ``frac_informative`` (+ ``ref_kl``).

    Examples:
        >>> from torchrl_tmpo.testing import GaussianStepActor, random_groups
        >>> actor = GaussianStepActor(event_dim=2)
        >>> loss = FlowGRPOLoss(actor, clip_epsilon=0.2)
        >>> out = loss(random_groups(actor, num_groups=4, group_size=8, steps=3))
        >>> out["loss_policy"].backward()
        >>> round(out["ratio_mean"].item(), 5)  # on-policy: the ratio is exactly 1
        1.0
    """

    _schedulable_buffers = frozenset({"clip_epsilon", "ref_kl_coef"})

    def __init__(
        self,
        actor: nn.Module,
        *,
        clip_epsilon: float = 0.2,
        advantage_eps: float = 1e-8,
        reward_eps: float = 1e-6,
        score_reduction: str = "sum",
        reference_actor: nn.Module | None = None,
        ref_kl_coef: float | None = None,
    ) -> None:
        super().__init__(
            actor,
            score_reduction=score_reduction,
            reference_actor=reference_actor,
            ref_kl_coef=ref_kl_coef,
        )
        if not clip_epsilon > 0:
            raise ValueError(f"clip_epsilon must be > 0, got {clip_epsilon!r}.")
        self.register_coeff_buffer("clip_epsilon", clip_epsilon)
        self.advantage_eps = advantage_eps
        self.reward_eps = reward_eps

    @property
    def in_keys(self) -> list:
        return super().in_keys + [(self.tensor_keys.transitions, self.tensor_keys.sample_log_prob)]

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_policy", "ratio_mean", "clip_fraction", "approx_kl",
                "advantage_abs_mean", "frac_informative"]
        return keys + (["loss_ref_kl", "ref_kl"] if self.ref_kl_coef is not None else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        transitions, reward, path_index, path_weight = self._read_groups(tensordict)
        log_prob_key = self.tensor_keys.sample_log_prob
        sample_log_prob = transitions.get(log_prob_key, None)
        if sample_log_prob is None:
            raise MissingEntryError(
                f"FlowGRPOLoss needs the sampling-time log-density at {log_prob_key!r} inside "
                f"{self.tensor_keys.transitions!r}; set_keys(sample_log_prob=...) renames it."
            )
        log_prob = self._transition_log_prob(transitions)
        advantage = group_standardize(reward, self.advantage_eps)
        terms, _ = clipped_surrogate(
            gather_path(log_prob, path_index),
            gather_path(sample_log_prob, path_index),
            advantage.unsqueeze(-1),
            self.clip_epsilon,
        )
        total_weight = path_weight.sum(-1)
        per_trajectory = (terms * path_weight).sum(-1) / torch.where(
            total_weight == 0, torch.ones_like(total_weight), total_weight
        )
        out = {"loss_policy": per_trajectory.mean()}
        out.update(self._reference_kl_terms(transitions, path_index, path_weight))
        used = used_transitions(path_index, path_weight, transitions.batch_size[-1])
        with torch.no_grad():
            log_ratio = (log_prob - sample_log_prob)[used]
            ratio = log_ratio.exp()
            out["ratio_mean"] = ratio.mean()
            out["clip_fraction"] = ((ratio - 1).abs() > self.clip_epsilon).to(ratio.dtype).mean()
            out["approx_kl"] = ((ratio - 1) - log_ratio).mean()
            out["advantage_abs_mean"] = advantage.abs().mean()
            out["frac_informative"] = informative_groups(reward, self.reward_eps).to(reward.dtype).mean()
        return TensorDict(out, batch_size=[])
