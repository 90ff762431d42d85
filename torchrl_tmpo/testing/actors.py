"""Small policies that satisfy the loss protocol, for tests and toy examples.

* :class:`GaussianStepActor`: one Gaussian transition ``x_next ~ N(x + f(x, t), std^2)``,
  chained into multi-step trajectories by :func:`random_groups`. It has the
  ``transition_moments`` the reference KL needs.
* :class:`HistogramPolicy`: a one-step 1-D policy with a piecewise-constant density
  (a categorical over bins, uniform inside a bin). Its score is one exact
  log-density, and its mode masses are exact: the toy of the five-peak tests.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_tmpo.data.trajectory_groups import LOG_PROB_REDUCTION_CODES, TrajectoryGroupKeys, independent_groups

__all__ = ["GaussianStepActor", "HistogramPolicy", "random_groups"]

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _record_log_prob(step: TensorDict, log_prob: torch.Tensor, reduction: str) -> None:
    """Writes the sampling-time log-density and the code of its reduction (the layout's contract)."""
    if reduction not in LOG_PROB_REDUCTION_CODES:
        raise ValueError(f"reduction must be one of {tuple(LOG_PROB_REDUCTION_CODES)}, got {reduction!r}.")
    keys = TrajectoryGroupKeys()
    step.set(keys.sample_log_prob, log_prob)
    step.set(
        keys.sample_log_prob_reduction,
        torch.full(log_prob.shape, LOG_PROB_REDUCTION_CODES[reduction], dtype=torch.int8, device=log_prob.device),
    )


def _reduce_event(value: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "sum":
        return value.sum(-1)
    if reduction == "mean":
        return value.mean(-1)
    raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}.")


class GaussianStepActor(nn.Module):
    """A Gaussian transition ``x_next ~ N(x + MLP([x, t]), std^2 I)``.

    Args:
        event_dim: dimension D of the state.
        hidden: width of the MLP.
        std: initial (or fixed) standard deviation.
        learn_std: learn a per-dimension log-std.
        in_key, time_key, sample_key: keys inside the transitions TensorDict.

    Examples:
        >>> actor = GaussianStepActor(event_dim=3)
        >>> step = actor.sample(torch.zeros(5, 3), torch.ones(5))
        >>> torch.allclose(actor.log_prob(step), step["log_prob"])
        True
        >>> step["log_prob_reduction"].tolist()  # LOG_PROB_REDUCTION_CODES["sum"]
        [0, 0, 0, 0, 0]
    """

    def __init__(
        self,
        event_dim: int = 2,
        hidden: int = 32,
        std: float = 0.5,
        learn_std: bool = False,
        *,
        in_key: str = "x",
        time_key: str = "t",
        sample_key: str = "x_next",
    ) -> None:
        super().__init__()
        self.event_dim = event_dim
        self.net = nn.Sequential(nn.Linear(event_dim + 1, hidden), nn.Tanh(), nn.Linear(hidden, event_dim))
        log_std = torch.full((event_dim,), math.log(std))
        self.log_std = nn.Parameter(log_std) if learn_std else nn.Buffer(log_std)
        self.in_key, self.time_key, self.sample_key = in_key, time_key, sample_key

    def transition_moments(self, transitions: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean ``[*batch, D]`` and std ``[D]`` of each recorded step."""
        x, t = transitions.get(self.in_key), transitions.get(self.time_key)
        mean = x + self.net(torch.cat([x, t.unsqueeze(-1)], -1))
        return mean, self.log_std.exp()

    def log_prob(self, transitions: TensorDictBase, *, reduction: str = "sum") -> torch.Tensor:
        """Log-density of ``transitions[sample_key]``, summed or averaged over D."""
        mean, std = self.transition_moments(transitions)
        z = (transitions.get(self.sample_key) - mean) / std
        return _reduce_event(-0.5 * z**2 - torch.log(std) - _HALF_LOG_2PI, reduction)

    @torch.no_grad()
    def sample(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        generator: torch.Generator | None = None,
        reduction: str = "sum",
    ) -> TensorDict:
        """One step from ``x`` (``[*batch, D]``) at time ``t`` (``[*batch]``).

        Records ``"log_prob"`` (reduced over D with ``reduction``) and its int8 code
        ``"log_prob_reduction"`` (:data:`~torchrl_tmpo.data.LOG_PROB_REDUCTION_CODES`).
        """
        step = TensorDict({self.in_key: x, self.time_key: t}, batch_size=t.shape)
        mean, std = self.transition_moments(step)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        step.set(self.sample_key, mean + std * noise)
        _record_log_prob(step, self.log_prob(step, reduction=reduction), reduction)
        return step


def random_groups(
    actor: GaussianStepActor,
    num_groups: int,
    group_size: int,
    steps: int,
    *,
    generator: torch.Generator | None = None,
    reward_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
    reduction: str = "sum",
) -> TensorDict:
    """Rolls out ``steps`` chained Gaussian steps per trajectory into the group layout.

    Every trajectory of a group starts from the group's own random state; the
    reward defaults to the first coordinate of the final state. The transitions
    record ``"log_prob"`` with ``reduction`` and its code ``"log_prob_reduction"``.

    Examples:
        >>> td = random_groups(GaussianStepActor(), num_groups=2, group_size=4, steps=3, reduction="mean")
        >>> td["transitions"].batch_size, td["trajectories", "path_index"].shape
        (torch.Size([2, 12]), torch.Size([2, 4, 3]))
        >>> td["transitions", "log_prob_reduction"].unique().tolist()  # LOG_PROB_REDUCTION_CODES["mean"]
        [1]
    """
    start = torch.randn(num_groups, 1, actor.event_dim, generator=generator)
    x = start.expand(num_groups, group_size, actor.event_dim)
    records = []
    for k in range(steps):
        t = torch.full((num_groups, group_size), 1.0 - k / steps)
        step = actor.sample(x, t, generator=generator, reduction=reduction)
        records.append(step)
        x = step.get(actor.sample_key)
    reward = (reward_fn or (lambda final: final[..., 0]))(x)
    return independent_groups(torch.stack(records, dim=-1), reward)


class HistogramPolicy(nn.Module):
    """A one-step policy on ``[low, high]`` with a piecewise-constant density.

    ``x = low + (bin + u) * width`` with ``bin ~ Categorical(softmax(logits))`` and
    ``u ~ U(0, 1)``; ``log_prob(x) = log_softmax(logits)[bin] - log(width)``.
    Transitions hold ``sample_key`` ``[*batch, 1]``, ``"log_prob"`` and its reduction
    code ``"log_prob_reduction"`` (with one event dim ``"sum"`` and ``"mean"`` agree;
    the code records the reduction the sampler was asked for).

    Args:
        num_bins: number of bins.
        low, high: support.
        sample_key: key of the sample inside the transitions.

    Examples:
        >>> policy = HistogramPolicy(num_bins=4, low=0.0, high=1.0)
        >>> step = policy.sample(3)
        >>> step["log_prob"]  # uniform start: density 1 on [0, 1]
        tensor([0., 0., 0.])
        >>> policy.interval_mass(0.0, 0.375).item()
        0.375
    """

    def __init__(
        self, num_bins: int = 200, low: float = -1.0, high: float = 1.0, *, sample_key: str = "x_next"
    ) -> None:
        super().__init__()
        if not high > low:
            raise ValueError(f"HistogramPolicy needs high > low, got low={low}, high={high}.")
        self.logits = nn.Parameter(torch.zeros(num_bins))
        self.low, self.high, self.num_bins = low, high, num_bins
        self.width = (high - low) / num_bins
        self.sample_key = sample_key

    def _bin_of(self, x: torch.Tensor) -> torch.Tensor:
        index = torch.floor((x - self.low) / self.width).long()
        return index.clamp(0, self.num_bins - 1)

    def log_prob(self, transitions: TensorDictBase, *, reduction: str = "sum") -> torch.Tensor:
        """Exact log-density of each sample (one event dim: reduction is moot)."""
        x = transitions.get(self.sample_key).squeeze(-1)
        return torch.log_softmax(self.logits, -1)[self._bin_of(x)] - math.log(self.width)

    @torch.no_grad()
    def sample(
        self, num_samples: int, generator: torch.Generator | None = None, *, reduction: str = "sum"
    ) -> TensorDict:
        """``num_samples`` one-step transitions, recording ``"log_prob"`` and ``"log_prob_reduction"``."""
        probs = torch.softmax(self.logits, -1)
        bins = torch.multinomial(probs, num_samples, replacement=True, generator=generator)
        jitter = torch.rand(num_samples, generator=generator)
        x = self.low + (bins + jitter) * self.width
        step = TensorDict({self.sample_key: x.unsqueeze(-1)}, batch_size=[num_samples])
        _record_log_prob(step, self.log_prob(step, reduction=reduction), reduction)
        return step

    @torch.no_grad()
    def sample_groups(
        self,
        num_groups: int,
        group_size: int,
        reward_fn: Callable[[torch.Tensor], torch.Tensor],
        generator: torch.Generator | None = None,
        *,
        reduction: str = "sum",
    ) -> TensorDict:
        """Samples G x K one-step trajectories into the trajectory-group layout.

        ``reward_fn`` maps samples ``[..., 1]`` to rewards ``[...]``; ``reduction`` is
        recorded as in :meth:`sample`.

        Examples:
            >>> td = HistogramPolicy().sample_groups(3, 4, lambda x: x[..., 0])
            >>> td["trajectories", "episode_reward"].shape, td["transitions"].batch_size
            (torch.Size([3, 4]), torch.Size([3, 4]))
        """
        transitions = self.sample(num_groups * group_size, generator, reduction=reduction).reshape(
            num_groups, group_size, 1
        )
        reward = reward_fn(transitions.get(self.sample_key).squeeze(-2))
        return independent_groups(transitions, reward)

    @torch.no_grad()
    def interval_mass(self, low: float, high: float) -> torch.Tensor:
        """Exact probability of ``[low, high]``."""
        edges = self.low + self.width * torch.arange(self.num_bins + 1, dtype=torch.float64)
        overlap = (edges[1:].clamp(max=high) - edges[:-1].clamp(min=low)).clamp(min=0) / self.width
        return (torch.softmax(self.logits.double(), -1) * overlap).sum().to(self.logits.dtype)

    @torch.no_grad()
    def expectation(self, fn: Callable[[torch.Tensor], torch.Tensor], points_per_bin: int = 16) -> torch.Tensor:
        """``E_pi[fn(x)]`` by midpoint quadrature inside each bin (``fn``: ``[..., 1] -> [...]``).

        Examples:
            >>> round(HistogramPolicy(num_bins=10, low=0.0, high=1.0).expectation(lambda x: x[..., 0]).item(), 4)
            0.5
        """
        offsets = (torch.arange(points_per_bin) + 0.5) / points_per_bin
        points = self.low + self.width * (torch.arange(self.num_bins).unsqueeze(-1) + offsets)
        values = fn(points.unsqueeze(-1)).mean(-1)
        return (torch.softmax(self.logits, -1) * values).sum()

    @torch.no_grad()
    def density(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Bin centers and density values, for plots."""
        centers = self.low + self.width * (torch.arange(self.num_bins) + 0.5)
        return centers, torch.softmax(self.logits, -1) / self.width
