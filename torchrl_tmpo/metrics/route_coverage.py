"""Route coverage: which strategy the successful episodes took, and how evenly."""

from __future__ import annotations

import torch

from torchrl_tmpo.metrics.mode_mass import normalized_entropy

__all__ = ["route_coverage"]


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
