"""The five-peak reward landscape of the paper's toy (Fig. "Five-mode distribution matching")."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = ["FivePeakReward"]

DEFAULT_HEIGHTS = (1.0, 0.95, 0.9, 0.85, 0.8)


class FivePeakReward:
    """``R(x) = max_m h_m exp(-|x - c_m|^2 / (2 width^2))``: Gaussian bumps of different heights.

    Taking the max (not the sum) keeps each peak's height exactly ``h_m``.

    Args:
        centers: ``[M, D]`` peak locations.
        heights: ``[M]`` peak heights.
        width: bump standard deviation.

    Examples:
        >>> reward = FivePeakReward.line()
        >>> [round(r, 4) for r in reward(reward.centers).tolist()]
        [1.0, 0.95, 0.9, 0.85, 0.8]
        >>> reward.mode_of(torch.tensor([[0.41], [0.6]]), radius=0.1).tolist()
        [3, -1]
    """

    def __init__(self, centers: torch.Tensor, heights: Sequence[float], width: float = 0.05) -> None:
        self.centers = torch.as_tensor(centers, dtype=torch.float32)
        self.heights = torch.as_tensor(heights, dtype=torch.float32)
        if self.centers.ndim != 2 or self.centers.shape[0] != self.heights.shape[0]:
            raise ValueError(
                f"centers must be [M, D] and heights [M]; got {tuple(self.centers.shape)} "
                f"and {tuple(self.heights.shape)}."
            )
        self.width = width

    @classmethod
    def line(cls, heights: Sequence[float] = DEFAULT_HEIGHTS, width: float = 0.05, span: float = 0.8):
        """Peaks evenly spaced on ``[-span, span]`` in 1-D."""
        centers = torch.linspace(-span, span, len(heights)).unsqueeze(-1)
        return cls(centers, heights, width)

    @classmethod
    def ring(cls, heights: Sequence[float] = DEFAULT_HEIGHTS, width: float = 0.1, radius: float = 1.0):
        """Peaks evenly spaced on a circle in 2-D."""
        angles = 2 * math.pi * torch.arange(len(heights)) / len(heights)
        centers = radius * torch.stack([angles.cos(), angles.sin()], -1)
        return cls(centers, heights, width)

    @property
    def num_modes(self) -> int:
        return self.centers.shape[0]

    def _squared_distance(self, x: torch.Tensor) -> torch.Tensor:
        return ((x.unsqueeze(-2) - self.centers.to(x)) ** 2).sum(-1)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Reward of points ``[..., D]`` -> ``[...]``."""
        bumps = self.heights.to(x) * torch.exp(-self._squared_distance(x) / (2 * self.width**2))
        return bumps.amax(-1)

    def mode_of(self, x: torch.Tensor, radius: float) -> torch.Tensor:
        """Index of the peak within ``radius`` of each point, ``-1`` if none."""
        distance, index = self._squared_distance(x).min(-1)
        return torch.where(distance.sqrt() <= radius, index, torch.full_like(index, -1))
