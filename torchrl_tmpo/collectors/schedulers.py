"""Branch-level schedulers: which denoising steps a tree branches at, per training iteration.

Every scheduler is called as ``scheduler(progress=p, iteration=i) -> list[int]`` and
returns sorted, distinct step indices in ``[0, num_steps)``; ``progress`` runs from 0
to 1 over training. Each owns a ``torch.Generator`` and round-trips through
``state_dict`` / ``load_state_dict`` (generator state included). A custom scheduler
must keep the same contract: :class:`~torchrl_tmpo.collectors.TreeCollector` checks
every answer with :func:`validated_branch_levels` and refuses non-integer,
out-of-range or repeated levels.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch

from torchrl_tmpo.checks import check_integer

__all__ = [
    "BranchScheduler",
    "CoarseToFineScheduler",
    "RandomWindowScheduler",
    "SlidingWindowScheduler",
    "FixedScheduler",
    "truncated_geometric_pmf",
    "validated_branch_levels",
]


def validated_branch_levels(levels: Sequence[int] | torch.Tensor, num_steps: int, *, name: str = "levels") -> list[int]:
    """Branch levels as a sorted list of ints; refuses anything a tree cannot branch at.

    Repeated levels are refused rather than merged: ``[2, 2, 5]`` would silently give
    ``K = b^2`` leaves where the caller asked for three levels (``b^3``).

    Args:
        levels: step indices (a sequence of integers or a 1-D integer tensor), in any order.
        num_steps: S; levels must lie in ``[0, S)``.
        name: what the levels are called in error messages.

    Raises:
        TypeError: if a level is not an integer (floats and bools are refused).
        ValueError: if ``levels`` is empty, repeats a level or leaves ``[0, num_steps)``.

    Examples:
        >>> validated_branch_levels([4, 0, 2], num_steps=6)
        [0, 2, 4]
        >>> validated_branch_levels([1, 1], num_steps=6)
        Traceback (most recent call last):
        ...
        ValueError: levels must be distinct, got [1, 1].
    """
    if isinstance(levels, torch.Tensor):
        if levels.ndim != 1 or levels.is_floating_point() or levels.dtype == torch.bool:
            raise TypeError(f"{name} must be a 1-D integer tensor, got {levels.dtype} of shape {tuple(levels.shape)}.")
        levels = levels.tolist()
    if isinstance(levels, (str, bytes)) or not isinstance(levels, Sequence):
        raise TypeError(f"{name} must be a sequence of integers, got {levels!r} ({type(levels).__name__}).")
    levels = list(levels)
    for level in levels:
        # bool is an int subclass, but True as a step index is a bug, not step 1.
        if isinstance(level, bool) or not isinstance(level, numbers.Integral):
            raise TypeError(f"{name} must be integers, got {levels!r} (a {type(level).__name__}: {level!r}).")
    levels = [int(level) for level in levels]
    if not levels:
        raise ValueError(f"{name} must be non-empty: a tree needs at least one branch level.")
    if len(set(levels)) != len(levels):
        raise ValueError(f"{name} must be distinct, got {levels}.")
    if min(levels) < 0 or max(levels) >= num_steps:
        raise ValueError(f"{name} must lie in [0, {num_steps}), got {levels}.")
    return sorted(levels)


class BranchScheduler:
    """Base: holds ``num_steps``, ``num_levels`` and a seeded generator."""

    def __init__(self, num_steps: int, num_levels: int, seed: int = 0) -> None:
        num_steps = check_integer("num_steps", num_steps, minimum=1)
        num_levels = check_integer("num_levels", num_levels)
        if not 1 <= num_levels <= num_steps:
            raise ValueError(f"num_levels must lie in [1, num_steps={num_steps}], got {num_levels}.")
        self.num_steps, self.num_levels = num_steps, num_levels
        self.generator = torch.Generator().manual_seed(check_integer("seed", seed))

    def __call__(self, progress: float = 0.0, iteration: int = 0) -> list[int]:
        raise NotImplementedError

    def state_dict(self) -> dict:
        """``{"generator": ByteTensor}``: loadable with ``torch.load(..., weights_only=True)``."""
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


class FixedScheduler(BranchScheduler):
    """Always the given levels (distinct integers in ``[0, num_steps)``, in any order).

    Repeated levels are refused (see :func:`validated_branch_levels`), not merged.

    Examples:
        >>> FixedScheduler([4, 0, 2], num_steps=6)()
        [0, 2, 4]
    """

    def __init__(self, levels: Sequence[int], num_steps: int) -> None:
        num_steps = check_integer("num_steps", num_steps, minimum=1)
        levels = validated_branch_levels(levels, num_steps, name="FixedScheduler levels")
        super().__init__(num_steps, len(levels))
        self.levels = levels

    def __call__(self, progress: float = 0.0, iteration: int = 0) -> list[int]:
        return list(self.levels)


class CoarseToFineScheduler(BranchScheduler):
    """The paper's progress-conditioned bounded Beta scheduler.

    Branch positions are drawn, as denoising progress ``u`` in [0, 1] (0 = noise), from a
    Beta with concentration ``concentration`` and mean
    ``mean_start + (mean_end - mean_start) * progress``, confined to ``[low, high]``: the
    Beta density is evaluated at the midpoints of the allowed steps and ``num_levels``
    distinct steps are drawn from it without replacement. Early in training branches
    sit early (global structure), late in training they move late (local detail).

    Examples:
        >>> scheduler = CoarseToFineScheduler(num_steps=10, num_levels=3, seed=0)
        >>> levels = scheduler(progress=0.0)
        >>> len(levels) == 3 and levels == sorted(set(levels))
        True
    """

    def __init__(
        self,
        num_steps: int,
        num_levels: int,
        *,
        low: float = 0.0,
        high: float = 1.0,
        mean_start: float = 0.25,
        mean_end: float = 0.75,
        concentration: float = 6.0,
        seed: int = 0,
    ) -> None:
        super().__init__(num_steps, num_levels, seed)
        if not 0.0 <= low < high <= 1.0:
            raise ValueError(f"need 0 <= low < high <= 1, got low={low}, high={high}.")
        # A Beta needs positive, finite parameters mean * c and (1 - mean) * c.
        if not (math.isfinite(concentration) and concentration > 0):
            raise ValueError(f"concentration must be finite and > 0, got {concentration!r}.")
        for name, value in (("mean_start", mean_start), ("mean_end", mean_end)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} is a denoising position and must lie in [0, 1], got {value!r}.")
        self.allowed = [k for k in range(num_steps) if low <= (k + 0.5) / num_steps <= high]
        if len(self.allowed) < num_levels:
            raise ValueError(
                f"[low, high] = [{low}, {high}] leaves {len(self.allowed)} steps of {num_steps}; "
                f"{num_levels} levels are needed."
            )
        self.mean_start, self.mean_end, self.concentration = mean_start, mean_end, concentration

    def beta_mean(self, progress: float) -> float:
        """Mean denoising position of the Beta at a training progress."""
        return self.mean_start + (self.mean_end - self.mean_start) * min(max(progress, 0.0), 1.0)

    def step_probabilities(self, progress: float) -> torch.Tensor:
        """Probability of each allowed step being picked first, ``[len(allowed)]``."""
        mean = min(max(self.beta_mean(progress), 1e-3), 1 - 1e-3)
        beta = torch.distributions.Beta(mean * self.concentration, (1 - mean) * self.concentration)
        positions = (torch.tensor(self.allowed, dtype=torch.float64) + 0.5) / self.num_steps
        weights = beta.log_prob(positions.clamp(1e-6, 1 - 1e-6)).exp()
        return weights / weights.sum()

    def __call__(self, progress: float = 0.0, iteration: int = 0) -> list[int]:
        picks = torch.multinomial(
            self.step_probabilities(progress), self.num_levels, replacement=False, generator=self.generator
        )
        return sorted(self.allowed[i] for i in picks.tolist())


def truncated_geometric_pmf(success: float, num_values: int) -> torch.Tensor:
    """``P(s) ∝ (1 - success)^s`` on ``s = 0 .. num_values - 1``.

    Examples:
        >>> truncated_geometric_pmf(0.5, 3)
        tensor([0.5714, 0.2857, 0.1429], dtype=torch.float64)
    """
    weights = (1 - success) ** torch.arange(num_values, dtype=torch.float64)
    return weights / weights.sum()


class RandomWindowScheduler(BranchScheduler):
    """TreeGRPO as the paper describes it: one contiguous window, truncated-geometric start.

    The start ``s`` of the window ``[s, s + num_levels)`` follows
    :func:`truncated_geometric_pmf` over the feasible starts, independent of training.

    Examples:
        >>> RandomWindowScheduler(num_steps=10, num_levels=3, success=0.99, seed=0)()
        [0, 1, 2]
    """

    def __init__(self, num_steps: int, num_levels: int, *, success: float = 0.3, seed: int = 0) -> None:
        super().__init__(num_steps, num_levels, seed)
        if not 0 < success <= 1:
            raise ValueError(f"success must lie in (0, 1], got {success}.")
        self.pmf = truncated_geometric_pmf(success, num_steps - num_levels + 1)

    def __call__(self, progress: float = 0.0, iteration: int = 0) -> list[int]:
        start = int(torch.multinomial(self.pmf, 1, generator=self.generator))
        return list(range(start, start + self.num_levels))


class SlidingWindowScheduler(BranchScheduler):
    """TreeGRPO's public code (MixGRPO-like): a window that shifts by ``shift`` every ``every`` iterations.

    Examples:
        >>> scheduler = SlidingWindowScheduler(num_steps=6, num_levels=2, shift=1, every=10)
        >>> scheduler(iteration=0), scheduler(iteration=25), scheduler(iteration=50)
        ([0, 1], [2, 3], [0, 1])
    """

    def __init__(self, num_steps: int, num_levels: int, *, shift: int = 1, every: int = 10, seed: int = 0) -> None:
        super().__init__(num_steps, num_levels, seed)
        # every = 0 would divide by zero at the first call; a negative shift is a backwards
        # window (use a modular start instead) and is refused to keep the contract simple.
        self.shift = check_integer("shift", shift, minimum=0)
        self.every = check_integer("every", every, minimum=1)

    def __call__(self, progress: float = 0.0, iteration: int = 0) -> list[int]:
        start = (iteration // self.every * self.shift) % (self.num_steps - self.num_levels + 1)
        return list(range(start, start + self.num_levels))
