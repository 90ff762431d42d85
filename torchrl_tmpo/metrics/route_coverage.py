"""Route coverage: which strategy the successful episodes took, and how evenly."""

from __future__ import annotations

import torch

from torchrl_tmpo.metrics.mode_mass import normalized_entropy

__all__ = ["label_routes", "route_coverage"]


def route_coverage(route: torch.Tensor, success: torch.Tensor, num_routes: int = 2) -> dict[str, float | list[float]]:
    """Success rate, route mass among successful episodes and its normalized entropy.

    Args:
        route: ``[N]`` route labels in ``1..num_routes`` (0 = none).
        success: ``[N]`` bool, whether the episode reached the goal.
        num_routes: how many routes exist (the entropy is normalized by ``log(num_routes)``).

    Returns:
        ``{"success": rate, "route_mass": [mass of route 1, ...], "route_entropy": H}``; the mass
        of the successful episodes on each route (all zeros and entropy 0 when none succeeded).

    Examples:
        >>> out = route_coverage(torch.tensor([1, 1, 2, 2]), torch.tensor([True, True, True, False]))
        >>> out["success"], [round(m, 3) for m in out["route_mass"]], round(out["route_entropy"], 3)
        (0.75, [0.667, 0.333], 0.918)
    """
    route, success = route.reshape(-1), success.reshape(-1).bool()
    if route.shape != success.shape:
        raise ValueError(f"route {tuple(route.shape)} and success {tuple(success.shape)} must have the same size.")
    counts = torch.stack([(success & (route == label)).sum() for label in range(1, num_routes + 1)]).float()
    mass = counts / counts.sum().clamp_min(1.0)
    return {
        "success": success.float().mean().item() if success.numel() else 0.0,
        "route_mass": mass.tolist(),
        "route_entropy": normalized_entropy(mass).item(),
    }


def label_routes(
    positions: torch.Tensor, valid: torch.Tensor, *, boundary_y: float, left_x: float, right_x: float
) -> torch.Tensor:
    """Route labels from recorded 2-D paths: where each path first crosses ``y = boundary_y`` upward.

    A crossing at ``x < left_x`` is route 1 (LEFT), at ``x > right_x`` route 2 (RIGHT), elsewhere
    or never 0. For envs that do not label routes themselves (e.g. a MuJoCo maze).

    Args:
        positions: ``[N, L, 2]`` positions after each executed step.
        valid: ``[N, L]`` executed steps.
        boundary_y, left_x, right_x: the wall's row and its two ends.

    Examples:
        >>> paths = torch.tensor([[[-3.0, -0.5], [-3.0, 0.5]], [[3.0, -0.5], [3.0, 0.5]], [[0.0, -0.5], [0.0, -0.4]]])
        >>> label_routes(paths, torch.ones(3, 2, dtype=torch.bool), boundary_y=0.0, left_x=-2.0, right_x=2.0).tolist()
        [1, 2, 0]
    """
    if positions.ndim != 3 or positions.shape[-1] != 2 or valid.shape != positions.shape[:2]:
        raise ValueError(f"positions must be [N, L, 2] and valid [N, L]; got {tuple(positions.shape)}, {tuple(valid.shape)}.")
    y, x = positions[..., 1], positions[..., 0]
    previous_y = torch.cat([y[:, :1], y[:, :-1]], 1)
    crossing = valid & (previous_y < boundary_y) & (y >= boundary_y)
    first = crossing.long().argmax(-1)
    x_at = x[torch.arange(len(x)), first]
    label = torch.where(x_at < left_x, 1, torch.where(x_at > right_x, 2, 0))
    return torch.where(crossing.any(-1), label, 0)
