"""HistogramPolicy: a one-step 1-D policy with a piecewise-constant density (the five-peak toy)."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import Tensor, nn

from torchrl_tmpo.checks import check_choice, check_integer, check_number
from torchrl_tmpo.data.keys import LOG_PROB_REDUCTION_CODES, TransitionKeys, record_log_prob, replace_keys

__all__ = ["HistogramPolicy"]


class HistogramPolicy(nn.Module):
    """A one-step policy on ``[low, high]`` with a piecewise-constant density.

    ``x = low + (bin + u) * width`` with ``bin ~ Categorical(softmax(logits))`` and
    ``u ~ U(0, 1)``; ``log_prob(x) = log_softmax(logits)[bin] - log(width)``. Its score is
    one exact log-density and its mode masses are exact: the toy of the five-peak tests.

    A trajectory is one transition (``U = K``, ``L = 1``). Transitions hold, under ``keys``
    (:class:`~torchrl_tmpo.data.TransitionKeys`), ``x_next`` ``[*batch, 1]`` (the sample),
    ``log_prob`` and its reduction code ``log_prob_reduction`` (with one event dim ``"sum"`` and
    ``"mean"`` agree; the code records the reduction the policy was asked for).

    :meth:`sample` follows the collectors' policy protocol
    (:class:`~torchrl_tmpo.collectors.IndependentGroupCollector`); :meth:`sample_step` draws bare
    transitions.

    Args:
        num_bins: number of bins.
        low, high: support.

    Keyword Args:
        sample_key: key of the sample inside the transitions (default ``keys.x_next``).
        reduction: the reduction recorded by default (``"sum"`` or ``"mean"``).
        keys: the transition keys (default :class:`~torchrl_tmpo.data.TransitionKeys`).

    Examples:
        >>> policy = HistogramPolicy(num_bins=4, low=0.0, high=1.0)
        >>> step = policy.sample_step(3)
        >>> step["log_prob"]  # uniform start: density 1 on [0, 1]
        tensor([0., 0., 0.])
        >>> policy.interval_mass(0.0, 0.375).item()
        0.375
        >>> x, transitions = policy.sample(batch_size=5)
        >>> x.shape, transitions.batch_size
        (torch.Size([5, 1]), torch.Size([5, 1]))
    """

    event_shape = (1,)

    def __init__(
        self,
        num_bins: int = 200,
        low: float = -1.0,
        high: float = 1.0,
        *,
        sample_key: NestedKey | None = None,
        reduction: str = "sum",
        keys: TransitionKeys | None = None,
    ) -> None:
        super().__init__()
        num_bins = check_integer("num_bins", num_bins, minimum=1)
        low, high = check_number("low", low), check_number("high", high)
        if not high > low:
            raise ValueError(f"HistogramPolicy needs high > low, got low={low}, high={high}.")
        reduction = check_choice("reduction", reduction, tuple(LOG_PROB_REDUCTION_CODES))
        self.logits = nn.Parameter(torch.zeros(num_bins))
        self.low, self.high, self.num_bins = low, high, num_bins
        self.width = (high - low) / num_bins
        self.reduction = reduction
        self.keys = keys if keys is not None else TransitionKeys()
        if sample_key is not None:
            self.keys = replace_keys(self.keys, x_next=sample_key)

    @property
    def sample_key(self) -> NestedKey:
        """Key of the sample inside the transitions (``keys.x_next``)."""
        return self.keys.x_next

    def set_keys(self, **renamed: NestedKey) -> HistogramPolicy:
        """Renames transition entries (fields of :class:`~torchrl_tmpo.data.TransitionKeys`); returns ``self``."""
        self.keys = replace_keys(self.keys, **renamed)
        return self

    def _bin_of(self, x: Tensor) -> Tensor:
        index = torch.floor((x - self.low) / self.width).long()
        return index.clamp(0, self.num_bins - 1)

    def log_prob(self, transitions: TensorDictBase, *, reduction: str = "sum") -> Tensor:
        """Exact log-density of each sample (one event dim: reduction is moot)."""
        x = transitions.get(self.sample_key).squeeze(-1)
        return torch.log_softmax(self.logits, -1)[self._bin_of(x)] - math.log(self.width)

    @torch.no_grad()
    def sample_step(
        self, num_samples: int, generator: torch.Generator | None = None, *, reduction: str | None = None
    ) -> TensorDict:
        """``num_samples`` one-step transitions (batch ``[num_samples]``), recording ``log_prob`` and its code.

        Args:
            num_samples: how many.
            generator: for reproducible draws (on the logits' device).
            reduction: the recorded reduction (default: the policy's ``reduction``).
        """
        probs = torch.softmax(self.logits, -1)
        bins = torch.multinomial(probs, num_samples, replacement=True, generator=generator)
        jitter = torch.rand(num_samples, generator=generator, device=self.logits.device)
        x = self.low + (bins + jitter) * self.width
        step = TensorDict(batch_size=[num_samples])
        step.set(self.sample_key, x.unsqueeze(-1))
        reduction = reduction or self.reduction
        record_log_prob(step, self.log_prob(step, reduction=reduction), reduction, self.keys)
        return step

    @torch.no_grad()
    def sample(
        self,
        cond=None,
        *,
        batch_size: int | None = None,
        generator: torch.Generator | None = None,
        reduction: str | None = None,
    ) -> tuple[Tensor, TensorDict]:
        """The collectors' protocol: ``(samples [B, 1], transitions [B, 1])``.

        Args:
            cond: must be None (the policy is unconditional).
            batch_size: B.
            generator: for reproducible draws.
            reduction: the recorded reduction (default: the policy's ``reduction``).

        Raises:
            ValueError: if ``cond`` is given or ``batch_size`` is missing.
        """
        if cond is not None:
            raise ValueError("HistogramPolicy is unconditional: sample it with cond=None and batch_size=B.")
        if batch_size is None:
            raise ValueError("HistogramPolicy.sample needs batch_size.")
        transitions = self.sample_step(batch_size, generator, reduction=reduction)
        return transitions.get(self.sample_key), transitions.unsqueeze(1)

    @torch.no_grad()
    def interval_mass(self, low: float, high: float) -> Tensor:
        """Exact probability of ``[low, high]``."""
        edges = self.low + self.width * torch.arange(self.num_bins + 1, dtype=torch.float64)
        overlap = (edges[1:].clamp(max=high) - edges[:-1].clamp(min=low)).clamp(min=0) / self.width
        return (torch.softmax(self.logits.double(), -1) * overlap).sum().to(self.logits.dtype)

    @torch.no_grad()
    def expectation(self, fn: Callable[[Tensor], Tensor], points_per_bin: int = 16) -> Tensor:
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
    def density(self) -> tuple[Tensor, Tensor]:
        """Bin centers and density values, for plots."""
        centers = self.low + self.width * (torch.arange(self.num_bins) + 0.5)
        return centers, torch.softmax(self.logits, -1) / self.width
