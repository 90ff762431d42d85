"""Mode coverage: how much mass each mode holds and how evenly it is spread."""

from __future__ import annotations

import math

import torch

__all__ = ["MODE_KEPT_THRESHOLD", "mode_mass", "modes_kept", "normalized_entropy"]

MODE_KEPT_THRESHOLD = 0.08
"""A mode counts as kept when it holds at least this fraction of the samples (the paper's
five-mode criterion: 0.08 is 40% of an even share of five modes)."""


def mode_mass(mode_index: torch.Tensor, num_modes: int) -> torch.Tensor:
    """Fraction of samples in each mode, from per-sample labels (``-1`` = no mode).

    Examples:
        >>> mode_mass(torch.tensor([0, 0, 1, -1]), num_modes=3)
        tensor([0.5000, 0.2500, 0.0000])
    """
    counts = torch.bincount(mode_index[mode_index >= 0], minlength=num_modes)[:num_modes]
    return counts.to(torch.float32) / max(mode_index.numel(), 1)


def normalized_entropy(mass: torch.Tensor) -> torch.Tensor:
    """Entropy of ``mass / mass.sum()`` divided by ``log(M)``: 1 = even, 0 = one mode.

    Examples:
        >>> normalized_entropy(torch.tensor([0.5, 0.5])).item()
        1.0
        >>> normalized_entropy(torch.tensor([1.0, 0.0])).item()
        0.0
    """
    total = mass.sum()
    if total <= 0 or mass.numel() < 2:
        return torch.zeros((), dtype=mass.dtype)
    share = mass / total
    entropy = -torch.xlogy(share, share).sum()
    return entropy / math.log(mass.numel()) + 0.0  # + 0.0 turns -0.0 into 0.0


def modes_kept(mass: torch.Tensor | list[float], threshold: float = MODE_KEPT_THRESHOLD) -> int:
    """How many modes hold at least ``threshold`` of the samples.

    Examples:
        >>> modes_kept(torch.tensor([0.5, 0.3, 0.08, 0.07]))
        3
    """
    return int((torch.as_tensor(mass) >= threshold).sum())
