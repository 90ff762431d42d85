"""GaussianStepActor: chained Gaussian steps ``x_next ~ N(x + MLP([x, t]), std^2 I)``, a small actor
that satisfies the loss protocol (with the ``transition_moments`` the reference KL needs)."""

from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import Tensor, nn

from torchrl_tmpo.checks import check_choice, check_integer, check_number
from torchrl_tmpo.data.keys import LOG_PROB_REDUCTION_CODES, TransitionKeys, record_log_prob, replace_keys
from torchrl_tmpo.modules.flow_sampler import condition_batch_size

__all__ = ["GaussianStepActor"]

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _reduce_event(value: Tensor, reduction: str) -> Tensor:
    if reduction == "sum":
        return value.sum(-1)
    check_choice("reduction", reduction, ("sum", "mean"))
    return value.mean(-1)


class GaussianStepActor(nn.Module):
    """A Gaussian transition ``x_next ~ N(x + MLP([x, t]), std^2 I)``, chained into trajectories.

    :meth:`step` is one transition; :meth:`sample` (the collectors' policy protocol, see
    :class:`~torchrl_tmpo.collectors.IndependentGroupCollector`) chains ``num_steps`` of them at
    times ``1, 1 - 1/S, ...`` from start states: the contexts of a collector, so that the
    trajectories of a group start from the same state.

    Args:
        event_dim: dimension D of the state.
        hidden: width of the MLP.
        std: initial (or fixed) standard deviation.
        learn_std: learn a per-dimension log-std.

    Keyword Args:
        num_steps: steps per trajectory in :meth:`sample` (an integer >= 1).
        reduction: the reduction recorded by default (``"sum"`` or ``"mean"``).
        in_key, time_key, sample_key: keys inside the transitions (default ``keys.x``,
            ``keys.t``, ``keys.x_next``).
        keys: the transition keys (default :class:`~torchrl_tmpo.data.TransitionKeys`).

    Examples:
        >>> actor = GaussianStepActor(event_dim=3)
        >>> step = actor.step(torch.zeros(5, 3), torch.ones(5))
        >>> torch.allclose(actor.log_prob(step), step["log_prob"])
        True
        >>> step["log_prob_reduction"].tolist()  # LOG_PROB_REDUCTION_CODES["sum"]
        [0, 0, 0, 0, 0]
        >>> final, transitions = actor.sample(torch.zeros(4, 3), batch_size=4)  # 3 chained steps from 0
        >>> final.shape, transitions.batch_size
        (torch.Size([4, 3]), torch.Size([4, 3]))
    """

    def __init__(
        self,
        event_dim: int = 2,
        hidden: int = 32,
        std: float = 0.5,
        learn_std: bool = False,
        *,
        num_steps: int = 3,
        reduction: str = "sum",
        in_key: NestedKey | None = None,
        time_key: NestedKey | None = None,
        sample_key: NestedKey | None = None,
        keys: TransitionKeys | None = None,
    ) -> None:
        super().__init__()
        self.reduction = check_choice("reduction", reduction, tuple(LOG_PROB_REDUCTION_CODES))
        event_dim = check_integer("event_dim", event_dim, minimum=1)
        hidden = check_integer("hidden", hidden, minimum=1)
        std = check_number("std", std, minimum=0, strict=True)
        self.event_dim = event_dim
        self.event_shape = (event_dim,)
        self.num_steps = check_integer("num_steps", num_steps, minimum=1)
        self.net = nn.Sequential(nn.Linear(event_dim + 1, hidden), nn.Tanh(), nn.Linear(hidden, event_dim))
        log_std = torch.full((event_dim,), math.log(std))
        self.log_std = nn.Parameter(log_std) if learn_std else nn.Buffer(log_std)
        self.keys = keys if keys is not None else TransitionKeys()
        renamed = {"x": in_key, "t": time_key, "x_next": sample_key}
        self.keys = replace_keys(self.keys, **{name: key for name, key in renamed.items() if key is not None})

    @property
    def in_key(self) -> NestedKey:
        """The state before a step (``keys.x``)."""
        return self.keys.x

    @property
    def time_key(self) -> NestedKey:
        """The step's time (``keys.t``)."""
        return self.keys.t

    @property
    def sample_key(self) -> NestedKey:
        """The sampled state (``keys.x_next``)."""
        return self.keys.x_next

    def set_keys(self, **renamed: NestedKey) -> GaussianStepActor:
        """Renames transition entries (fields of :class:`~torchrl_tmpo.data.TransitionKeys`); returns ``self``."""
        self.keys = replace_keys(self.keys, **renamed)
        return self

    def transition_moments(self, transitions: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Mean ``[*batch, D]`` and std ``[D]`` of each recorded step."""
        x, t = transitions.get(self.in_key), transitions.get(self.time_key)
        mean = x + self.net(torch.cat([x, t.unsqueeze(-1)], -1))
        return mean, self.log_std.exp()

    def log_prob(self, transitions: TensorDictBase, *, reduction: str = "sum") -> Tensor:
        """Log-density of ``transitions[sample_key]``, summed or averaged over D."""
        mean, std = self.transition_moments(transitions)
        z = (transitions.get(self.sample_key) - mean) / std
        return _reduce_event(-0.5 * z**2 - torch.log(std) - _HALF_LOG_2PI, reduction)

    @torch.no_grad()
    def step(
        self,
        x: Tensor,
        t: Tensor,
        generator: torch.Generator | None = None,
        reduction: str | None = None,
    ) -> TensorDict:
        """One step from ``x`` (``[*batch, D]``) at time ``t`` (``[*batch]``).

        Records ``log_prob`` (reduced over D with ``reduction``, default the actor's) and its
        int8 code ``log_prob_reduction`` (:data:`~torchrl_tmpo.data.LOG_PROB_REDUCTION_CODES`).
        """
        reduction = reduction or self.reduction
        step = TensorDict(batch_size=t.shape)
        step.set(self.in_key, x)
        step.set(self.time_key, t)
        mean, std = self.transition_moments(step)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        step.set(self.sample_key, mean + std * noise)
        record_log_prob(step, self.log_prob(step, reduction=reduction), reduction, self.keys)
        return step

    @torch.no_grad()
    def sample(
        self,
        cond: Tensor | None = None,
        *,
        batch_size: int | None = None,
        generator: torch.Generator | None = None,
        num_steps: int | None = None,
        reduction: str | None = None,
    ) -> tuple[Tensor, TensorDict]:
        """The collectors' protocol: ``num_steps`` chained steps, ``(final [B, D], transitions [B, S])``.

        Args:
            cond: start states ``[B, D]`` (default: standard normal, one per trajectory).
            batch_size: B when there is no ``cond``.
            generator: for reproducible noise.
            num_steps: S (default: the actor's ``num_steps``).
            reduction: the recorded reduction (default: the actor's ``reduction``).
        """
        size = condition_batch_size(cond, batch_size)
        num_steps = self.num_steps if num_steps is None else check_integer("num_steps", num_steps, minimum=1)
        parameter = self.net[0].weight
        x = cond if cond is not None else torch.randn(size, self.event_dim, generator=generator,
                                                      dtype=parameter.dtype, device=parameter.device)
        records = []
        for k in range(num_steps):
            t = torch.full((size,), 1.0 - k / num_steps, dtype=x.dtype, device=x.device)
            record = self.step(x, t, generator=generator, reduction=reduction)
            records.append(record)
            x = record.get(self.sample_key)
        return x, torch.stack(records, dim=1)
