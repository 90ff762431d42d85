"""What both group losses share: keys, layout reading, actor scoring, reference KL."""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from torchrl_tmpo.data.trajectory_groups import TrajectoryGroupKeys, check_layout, group_by_id
from torchrl_tmpo.objectives.functional import (
    check_group_inputs,
    gaussian_kl,
    masked_mean,
    used_transitions,
)

__all__ = ["TrajectoryGroupLoss"]

_SCORE_REDUCTIONS = ("sum", "mean")


class TrajectoryGroupLoss(LossModule):
    """Base of the losses that read the trajectory-group TensorDict.

    Subclasses implement :meth:`forward`. The actor is any ``nn.Module`` with
    ``log_prob(transitions[, reduction=...]) -> Tensor`` returning one
    log-density per transition, of shape ``transitions.batch_size``. A reference
    KL additionally needs ``transition_moments(transitions) -> (mean, std)`` on
    both the actor and the reference actor (Gaussian kernels).

    Args:
        actor: the policy being trained.
        score_reduction: ``"sum"`` (exact density over event dims, the paper) or
            ``"mean"`` (average over event dims, as Flow-GRPO); passed to
            ``actor.log_prob`` as ``reduction=`` and used for the reference KL.
        reference_actor: a frozen copy of the initial policy (optional). It is
            frozen in place (``requires_grad_(False)``) and not returned by
            :meth:`parameters`.
        ref_kl_coef: coefficient of ``loss_ref_kl`` (None: no KL term).
    """

    @dataclass
    class _AcceptedKeys(TrajectoryGroupKeys):
        """Configurable keys (see :class:`~torchrl_tmpo.data.TrajectoryGroupKeys`).

        Attributes:
            transitions: sub-TensorDict of unique transitions, batch ``[G, U]``.
            sample_log_prob: key *inside* ``transitions`` of the sampling-time
                log-density ``[G, U]``.
            episode_reward: ``[G, K]`` rewards.
            path_index: ``[G, K, L]`` long indices into the U transitions.
            path_weight: ``[G, K, L]`` weights (0 = padding); ones when absent.
            group_id: ``[N]`` group label; when present the input is the flat layout.
        """

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor: nn.Module,
        *,
        score_reduction: str = "sum",
        reference_actor: nn.Module | None = None,
        ref_kl_coef: float | None = None,
    ) -> None:
        super().__init__()
        if not callable(getattr(actor, "log_prob", None)):
            raise TypeError(
                f"{type(self).__name__} needs an actor with a log_prob(transitions) method; "
                f"{type(actor).__name__} has none."
            )
        if score_reduction not in _SCORE_REDUCTIONS:
            raise ValueError(f"score_reduction must be one of {_SCORE_REDUCTIONS}, got {score_reduction!r}.")
        takes_reduction = "reduction" in inspect.signature(actor.log_prob).parameters
        if score_reduction != "sum" and not takes_reduction:
            raise ValueError(
                f"score_reduction={score_reduction!r} needs actor.log_prob to accept reduction=; "
                f"{type(actor).__name__}.log_prob does not."
            )
        self.actor_network = actor
        self.score_reduction = score_reduction
        self._log_prob_kwargs = {"reduction": score_reduction} if takes_reduction else {}
        self._set_reference(actor, reference_actor, ref_kl_coef)

    def _set_reference(
        self, actor: nn.Module, reference_actor: nn.Module | None, ref_kl_coef: float | None
    ) -> None:
        if reference_actor is None:
            if ref_kl_coef:
                raise ValueError("ref_kl_coef was given but reference_actor is None.")
            self.reference_actor = None
            self.ref_kl_coef = None
            return
        if reference_actor is actor or {id(p) for p in actor.parameters()} & {
            id(p) for p in reference_actor.parameters()
        }:
            raise ValueError(
                "reference_actor shares parameters with the actor; pass a frozen copy "
                "(copy.deepcopy(actor))."
            )
        self.reference_actor = reference_actor.requires_grad_(False)
        if ref_kl_coef is None:  # a reference used only by a subclass (e.g. an anchored target)
            self.ref_kl_coef = None
            return
        for module in (actor, reference_actor):
            if not callable(getattr(module, "transition_moments", None)):
                raise TypeError(
                    "The reference KL needs transition_moments(transitions) -> (mean, std) on "
                    f"both actors; {type(module).__name__} has none."
                )
        self.register_coeff_buffer("ref_kl_coef", ref_kl_coef)

    @property
    def functional(self) -> bool:
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def named_parameters(self, prefix: str = "", recurse: bool = True):
        for name, param in super().named_parameters(prefix=prefix, recurse=recurse):
            if not name.startswith(prefix + ("." if prefix else "") + "reference_actor."):
                yield name, param

    @property
    def in_keys(self) -> list:
        keys = self.tensor_keys
        return [keys.transitions, keys.episode_reward, keys.path_index, keys.path_weight]

    def _read_groups(self, tensordict: TensorDictBase):
        """Returns ``(transitions, episode_reward, path_index, path_weight)``, validated."""
        keys = self.tensor_keys
        reward = tensordict.get(keys.episode_reward, None)
        # Flat layout: one row per trajectory (rewards [N] on a batch [N]) with a group id.
        if keys.group_id in tensordict.keys(True) and reward is not None and reward.shape == tensordict.batch_size:
            tensordict = group_by_id(tensordict, keys=keys)
        transitions, reward, path_index, path_weight = check_layout(tensordict, keys=keys)
        check_group_inputs(reward, reward_name=repr(keys.episode_reward))
        return transitions, reward.detach(), path_index, path_weight

    def _transition_log_prob(self, transitions: TensorDictBase) -> torch.Tensor:
        log_prob = self.actor_network.log_prob(transitions, **self._log_prob_kwargs)
        if log_prob.shape != transitions.batch_size:
            raise ValueError(
                f"{type(self.actor_network).__name__}.log_prob returned shape {tuple(log_prob.shape)} "
                f"for transitions of batch {tuple(transitions.batch_size)}; it must return one "
                "log-density per transition."
            )
        return log_prob

    def _transition_reference_kl(self, transitions: TensorDictBase) -> torch.Tensor:
        """KL(pi_theta || pi_ref) of each transition's Gaussian step, ``[*batch]``."""
        mean, std = self.actor_network.transition_moments(transitions)
        with torch.no_grad():
            ref_mean, ref_std = self.reference_actor.transition_moments(transitions)
        kl = gaussian_kl(mean, std, ref_mean, ref_std)
        kl = kl.expand(torch.broadcast_shapes(kl.shape, mean.shape))
        event_dims = tuple(range(transitions.batch_dims, kl.ndim))
        if not event_dims:
            return kl
        return kl.sum(event_dims) if self.score_reduction == "sum" else kl.mean(event_dims)

    def _reference_kl_terms(self, transitions, path_index, path_weight) -> dict[str, torch.Tensor]:
        """``loss_ref_kl`` and the detached ``ref_kl`` diagnostic (empty without a KL term)."""
        if self.ref_kl_coef is None:
            return {}
        used = used_transitions(path_index, path_weight, transitions.batch_size[-1])
        ref_kl = masked_mean(self._transition_reference_kl(transitions), used)
        return {"loss_ref_kl": self.ref_kl_coef * ref_kl, "ref_kl": ref_kl.detach()}

    def _check_scores(self, scores: torch.Tensor, reward: torch.Tensor) -> None:
        check_group_inputs(
            reward,
            scores,
            reward_name=repr(self.tensor_keys.episode_reward),
            score_name=(
                f"the trajectory scores (from {type(self.actor_network).__name__}.log_prob on "
                f"{self.tensor_keys.transitions!r})"
            ),
        )
