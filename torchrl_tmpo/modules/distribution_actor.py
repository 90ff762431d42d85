"""DistributionActor: any TorchRL stochastic policy as an actor of the trajectory-group losses."""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torch.distributions import Distribution, Independent, Normal, TransformedDistribution, kl_divergence

from torchrl_tmpo.checks import check_choice, check_integer
from torchrl_tmpo.data.keys import LOG_PROB_REDUCTION_CODES, TransitionKeys, record_log_prob

__all__ = ["DistributionActor"]


def _gaussian_root(distribution: Distribution) -> Normal | None:
    """The ``Normal`` under ``Independent`` and bijective-transform wrappers (TanhNormal), or None."""
    while True:
        if isinstance(distribution, Normal):
            return distribution
        if isinstance(distribution, (Independent, TransformedDistribution)):
            distribution = distribution.base_dist
            continue
        return None


def _check_reduction(reduction: str) -> str:
    return check_choice("reduction", reduction, tuple(LOG_PROB_REDUCTION_CODES))


class DistributionActor(TensorDictModuleBase):
    """A TorchRL stochastic policy as an actor for ``TrajectoryMatchingLoss`` and ``FlowGRPOLoss``.

    Wraps a ``ProbabilisticActor`` (or any TensorDict module with ``get_dist(tensordict)``
    returning a ``torch.distributions`` distribution: a ``ProbabilisticTensorDictModule`` /
    ``ProbabilisticTensorDictSequential``) and gives it the losses' actor protocol:

    * :meth:`log_prob` ``(transitions, reduction="sum" | "mean") -> [*batch]``: the
      log-density of each recorded action, with whatever event dims the distribution leaves
      unreduced (a plain ``Normal`` over a multi-dim action) summed, so every distribution
      gives one value per transition. ``"mean"`` divides the joint log-density by the number
      of elements of one action (the distribution's shape beyond the transitions' batch) (for factorized distributions, such as ``Normal``,
      ``IndependentNormal`` and ``TanhNormal``, exactly the mean of the per-dimension
      log-densities).
    * :meth:`transition_moments` ``(transitions) -> (mean, std)`` where the distribution is
      Gaussian under its wrappers (``Normal``, ``IndependentNormal``, ``TanhNormal`` through
      its base ``Normal``: a KL is invariant under the shared tanh).
    * :meth:`kl_to` ``(reference, transitions)``: the per-transition KL(pi || pi_ref) to a
      reference ``DistributionActor``, closed form through
      ``torch.distributions.kl_divergence`` where a rule is registered (Gaussians, TanhNormal
      pairs, categoricals, ...), Monte Carlo with ``kl_samples`` reparameterized draws
      otherwise. The losses compute their reference KL through it.

    It is also a single-step policy (one action per query, H = H' = 1) for
    :class:`~torchrl_tmpo.collectors.GroupedCollector`, which wraps a bare TorchRL policy in
    this class itself: :meth:`forward` runs the wrapped actor (which samples under the current
    exploration type) and records the transition the losses rescore, ``[*B, 1]`` at
    ``transitions_key``: the actor's inputs, the action, and the sampling-time log-density
    with this actor's ``reduction`` (and its code) under ``keys.log_prob`` /
    ``keys.log_prob_reduction``. The wrapped actor's parameters are this module's, so one
    optimizer over ``loss.parameters()`` trains the TorchRL actor itself.

    The losses cannot wrap an actor themselves (objectives do not import modules): pass
    ``DistributionActor(actor)`` to the loss, and ``DistributionActor(copy.deepcopy(actor))``
    as its ``reference_actor``.

    Args:
        actor: the TorchRL policy, with ``get_dist`` and ``in_keys``.

    Keyword Args:
        action_key: where the actor writes its sample (default: its only ``dist_sample_keys``
            entry, else ``"action"``).
        reduction: the reduction of the recorded log-density and the default of
            :meth:`log_prob` (``"sum"``: the exact density; ``"mean"``: Flow-GRPO style).
        transitions_key: where :meth:`forward` writes the recorded transition.
        keys: the :class:`~torchrl_tmpo.data.TransitionKeys` of the recorded log-density and
            its reduction code (``log_prob`` / ``log_prob_reduction``; the other fields are unused).
        kl_samples: draws of the Monte Carlo KL (used only where no closed form is registered).

    Raises:
        TypeError: if ``actor`` has no ``get_dist`` or ``kl_samples`` is not an integer.
        ValueError: for an unknown ``reduction`` or ``kl_samples < 1``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
        >>> net = torch.nn.Sequential(MLP(in_features=3, out_features=4, num_cells=[16]), NormalParamExtractor())
        >>> actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ...                            in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> policy = DistributionActor(actor)
        >>> td = policy(TensorDict({"observation": torch.randn(5, 3)}, [5]))
        >>> td["action"].shape, td["step_transitions"].batch_size
        (torch.Size([5, 2]), torch.Size([5, 1]))
        >>> transitions = td["step_transitions"]
        >>> policy.log_prob(transitions).shape, policy.log_prob(transitions, reduction="mean").shape
        (torch.Size([5, 1]), torch.Size([5, 1]))
        >>> torch.allclose(policy.log_prob(transitions), transitions["log_prob"])
        True
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        *,
        action_key: NestedKey | None = None,
        reduction: str = "sum",
        transitions_key: NestedKey = "step_transitions",
        keys: TransitionKeys | None = None,
        kl_samples: int = 16,
    ) -> None:
        super().__init__()
        if not callable(getattr(actor, "get_dist", None)):
            raise TypeError(
                f"DistributionActor needs a TorchRL stochastic policy with get_dist(tensordict) -> Distribution "
                f"(a ProbabilisticActor, ProbabilisticTensorDictModule or ProbabilisticTensorDictSequential); "
                f"{type(actor).__name__} has none."
            )
        kl_samples = check_integer("kl_samples", kl_samples, minimum=1)
        if action_key is None:
            sample_keys = list(getattr(actor, "dist_sample_keys", None) or [])
            action_key = sample_keys[0] if len(sample_keys) == 1 else "action"
        self.actor = actor
        self.action_key = action_key
        self.reduction = _check_reduction(reduction)
        self.transitions_key = transitions_key
        self.keys = keys or TransitionKeys()
        self.kl_samples = kl_samples
        self.in_keys = list(actor.in_keys)
        self.out_keys = [*actor.out_keys, transitions_key]

    @property
    def record_keys(self) -> list[NestedKey]:
        """The entries of a recorded transition that :meth:`log_prob` reads: the actor's inputs and the action."""
        return [*self.in_keys, self.action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Samples with the wrapped actor and records the transition ``[*B, 1]`` at ``transitions_key``."""
        tensordict = self.actor(tensordict)
        record = tensordict.select(*self.record_keys).clone()
        with torch.no_grad():
            log_prob = self.log_prob(record)
        record_log_prob(record, log_prob, self.reduction, self.keys)
        tensordict.set(self.transitions_key, record.unsqueeze(-1))
        return tensordict

    def distribution(self, transitions: TensorDictBase) -> Distribution:
        """The wrapped actor's distribution at each recorded transition (batch first: ``transitions.batch_size``).

        The actor runs on a selection of ``transitions`` (its in_keys), so its intermediate
        outputs (``loc``, ``scale``) are not written into the batch.

        Raises:
            KeyError: naming the missing input entries and those present.
        """
        present = set(transitions.keys(True, True))
        missing = [key for key in self.in_keys if key not in present]
        if missing:
            raise KeyError(
                f"{type(self.actor).__name__} reads {missing}, which the transitions lack; their entries are: "
                f"{', '.join(sorted(map(str, present)))}."
            )
        return self.actor.get_dist(transitions.select(*self.in_keys))

    def log_prob(self, transitions: TensorDictBase, *, reduction: str | None = None) -> Tensor:
        """Log-density of each recorded action under the current parameters, ``transitions.batch_size``.

        Args:
            transitions: recorded transitions (the actor's inputs and the action).
            reduction: ``"sum"`` (exact) or ``"mean"`` over the action's elements (default:
                this actor's ``reduction``).

        Raises:
            KeyError: if the action (or an input) is missing.
            ValueError: if the distribution's batch does not start with the transitions' batch.
        """
        reduction = _check_reduction(reduction or self.reduction)
        action = transitions.get(self.action_key, None)
        if action is None:
            raise KeyError(
                f"DistributionActor scores the action at {self.action_key!r}, which the transitions lack; their "
                f"entries are: {', '.join(sorted(map(str, transitions.keys(True, True))))}."
            )
        distribution = self.distribution(transitions)
        log_prob = self._reduce(distribution.log_prob(action), transitions, distribution, "log_prob")
        if reduction == "mean":
            log_prob = log_prob / self._action_elements(distribution, transitions.batch_dims)
        return log_prob

    def transition_moments(self, transitions: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Mean and std ``[*batch, *action]`` of the Gaussian under the distribution's wrappers.

        ``Normal``, ``Independent(Normal)`` (``IndependentNormal``) and a bijective transform
        of those (``TanhNormal``: its base ``Normal``, whose KL to another TanhNormal's base
        is the KL of the two TanhNormals).

        Raises:
            TypeError: if the distribution is not Gaussian under its wrappers (use
                :meth:`kl_to`, which any distribution supports).
        """
        distribution = self.distribution(transitions)
        gaussian = _gaussian_root(distribution)
        if gaussian is None:
            raise TypeError(
                f"{type(distribution).__name__} has no Gaussian moments (Normal, IndependentNormal or TanhNormal); "
                "DistributionActor.kl_to computes its reference KL (closed form or Monte Carlo)."
            )
        return gaussian.loc, gaussian.scale

    def kl_to(
        self, reference: DistributionActor, transitions: TensorDictBase, *, reduction: str | None = None
    ) -> Tensor:
        """KL(pi || pi_ref) of each transition's action distribution, ``transitions.batch_size``.

        Closed form (``torch.distributions.kl_divergence``) where a rule is registered for the
        pair of distribution types, else the Monte Carlo estimate
        ``mean_n [log pi(a_n) - log pi_ref(a_n)]`` over ``kl_samples`` reparameterized draws
        ``a_n ~ pi`` (fresh draws on every call: under a loss's ``micro_batch`` the backward
        pass redraws them). The reference is evaluated without a graph.

        Args:
            reference: a ``DistributionActor`` of the reference policy.
            transitions: recorded transitions.
            reduction: ``"sum"`` over the action's elements, or ``"mean"`` (the sum divided
                by their number, as in :meth:`log_prob`); default: this actor's.

        Raises:
            TypeError: if ``reference`` is not a ``DistributionActor``, or if no closed form is
                registered and the distribution cannot ``rsample``.
        """
        if not isinstance(reference, DistributionActor):
            raise TypeError(
                f"DistributionActor.kl_to needs a reference DistributionActor (DistributionActor(copy.deepcopy(actor))), "
                f"got {type(reference).__name__}."
            )
        reduction = _check_reduction(reduction or self.reduction)
        distribution = self.distribution(transitions)
        with torch.no_grad():
            reference_distribution = reference.distribution(transitions)
        try:
            kl = kl_divergence(distribution, reference_distribution)
        except NotImplementedError:
            kl = self._monte_carlo_kl(distribution, reference_distribution)
        kl = self._reduce(kl, transitions, distribution, "the KL")
        if reduction == "mean":
            kl = kl / self._action_elements(distribution, transitions.batch_dims)
        return kl

    def _monte_carlo_kl(self, distribution: Distribution, reference: Distribution) -> Tensor:
        if not distribution.has_rsample:
            raise TypeError(
                f"no closed-form KL is registered for ({type(distribution).__name__}, {type(reference).__name__}) "
                f"and {type(distribution).__name__} has no rsample for a Monte Carlo estimate: register one with "
                "torch.distributions.kl.register_kl."
            )
        draws = distribution.rsample((self.kl_samples,))
        return (distribution.log_prob(draws) - reference.log_prob(draws)).mean(0)

    @staticmethod
    def _reduce(values: Tensor, transitions: TensorDictBase, distribution: Distribution, what: str) -> Tensor:
        """Sums the dims beyond the transitions' batch (a distribution's unreduced event dims)."""
        batch_dims = transitions.batch_dims
        if tuple(values.shape[:batch_dims]) != tuple(transitions.batch_size):
            raise ValueError(
                f"{type(distribution).__name__} (batch_shape {tuple(distribution.batch_shape)}, event_shape "
                f"{tuple(distribution.event_shape)}) gave {what} of shape {tuple(values.shape)} for transitions of "
                f"batch {tuple(transitions.batch_size)}: the distribution's batch must start with the transitions' batch."
            )
        if values.ndim > batch_dims:
            values = values.sum(tuple(range(batch_dims, values.ndim)))
        return values

    @staticmethod
    def _action_elements(distribution: Distribution, batch_dims: int) -> int:
        """Elements of one action: the distribution's shape beyond the transitions' batch."""
        return (distribution.batch_shape[batch_dims:] + distribution.event_shape).numel()
