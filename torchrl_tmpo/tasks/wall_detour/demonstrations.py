"""Scripted WallDetour demonstrations of both routes, as a flow-matching BC data set."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from torchrl_tmpo.tasks.wall_detour.env import ROUTE_LEFT, ROUTE_RIGHT, TARGET, WallDetourEnv

__all__ = ["scripted_rollout", "wall_detour_demonstrations"]

# Two waypoints beside the wall's end (0.12 clear of it), then the target.
_WAYPOINTS = {
    ROUTE_LEFT: ((-0.42, -0.12), (-0.42, 0.12), TARGET),
    ROUTE_RIGHT: ((0.82, -0.12), (0.82, 0.12), TARGET),
}


def scripted_rollout(
    env: WallDetourEnv,
    routes: torch.Tensor,
    *,
    seeds: torch.Tensor | None = None,
    waypoint_jitter: float = 0.04,
    action_noise: float = 0.1,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Runs a waypoint-following controller along the given routes, one episode per slot.

    Args:
        env: a WallDetourEnv of batch ``[N]``.
        routes: ``[N]`` route per slot (:data:`ROUTE_LEFT` or :data:`ROUTE_RIGHT`).
        seeds: reset seeds ``[N]`` (default ``0..N-1``).
        waypoint_jitter: half-width of the uniform jitter of each waypoint, per episode.
        action_noise: std of Gaussian noise added to the controller's actions.
        generator: for the jitter and the noise.

    Returns:
        TensorDict ``[N]`` with ``"success"``, ``"route"`` (the env's label), ``"num_steps"``,
        ``"episode_reward"`` and ``"steps"`` ``[N, T]``: ``"observation"`` (before the step),
        ``"action"``, ``"valid"`` (executed steps).

    Examples:
        >>> env = WallDetourEnv(2)
        >>> out = scripted_rollout(env, torch.tensor([ROUTE_LEFT, ROUTE_RIGHT]), generator=torch.Generator().manual_seed(0))
        >>> out["success"].tolist(), out["route"].tolist()
        ([True, True], [1, 2])
    """
    n = env.batch_size[0]
    routes = routes.reshape(n)
    if not ((routes == ROUTE_LEFT) | (routes == ROUTE_RIGHT)).all():
        raise ValueError(f"routes must be ROUTE_LEFT ({ROUTE_LEFT}) or ROUTE_RIGHT ({ROUTE_RIGHT}), got {routes.tolist()}.")
    seeds = torch.arange(n) if seeds is None else seeds.reshape(n)
    generator = generator if generator is not None else torch.Generator().manual_seed(0)
    base = torch.stack([torch.tensor(_WAYPOINTS[int(route)]) for route in routes.tolist()])  # [N, 3, 2]
    jitter = waypoint_jitter * (2 * torch.rand(base.shape, generator=generator) - 1)
    jitter[:, -1] = 0.0  # the target itself is fixed
    waypoints = base + jitter
    td = env.reset(TensorDict({env.group_seed_key: seeds}, [n]))
    current = torch.zeros(n, dtype=torch.long)
    observations, actions, valid = [], [], []
    episode_reward = torch.zeros(n)
    done = torch.zeros(n, dtype=torch.bool)
    for _ in range(env.max_steps):
        position = td.get(env.observation_key)
        goal = waypoints[torch.arange(n), current]
        near = (goal - position).norm(dim=-1) < 0.6 * env.step_size
        current = torch.where(near, (current + 1).clamp(max=waypoints.shape[1] - 1), current)
        goal = waypoints[torch.arange(n), current]
        offset = (goal - position) / env.step_size
        direction = offset / offset.norm(dim=-1, keepdim=True).clamp_min(1.0)  # full speed until close
        action = (direction + action_noise * torch.randn(n, 2, generator=generator)).clamp(-1.0, 1.0)
        observations.append(position.clone())
        actions.append(action)
        valid.append(~done)
        td = env.step(td.set("action", action))
        episode_reward += td.get(("next", "reward")).reshape(n) * (~done)
        done = done | td.get(("next", "done")).reshape(n)
        td = td.get("next").clone()
        if done.all():
            break
    steps = TensorDict(
        {"observation": torch.stack(observations, 1), "action": torch.stack(actions, 1), "valid": torch.stack(valid, 1)},
        batch_size=[n, len(actions)],
    )
    return TensorDict(
        {
            "steps": steps,
            "success": td.get(env.success_key).reshape(n),
            "route": td.get(env.route_key).reshape(n),
            "num_steps": steps.get("valid").sum(-1),
            "episode_reward": episode_reward,
        },
        batch_size=[n],
    )


def wall_detour_demonstrations(
    episodes_per_route: int, *, horizon: int, seed: int = 0, **env_kwargs
) -> TensorDict:
    """Chunked BC data from scripted LEFT and RIGHT episodes (equal numbers of each).

    Every executed step ``t`` of a successful episode gives one sample: the observation at
    ``t`` and the next ``horizon`` actions (zeros past the episode's end, i.e. stay), the
    layout :class:`~torchrl_tmpo.objectives.FlowMatchingBCLoss` reads (``"x"`` and
    ``("cond", "observation")``). The route of each sample is kept under ``"route"``
    (for checks; the BC loss does not read it).

    Examples:
        >>> data = wall_detour_demonstrations(4, horizon=8)
        >>> data["x"].shape[1:], data["cond", "observation"].shape[1:], sorted(set(data["route"].tolist()))
        (torch.Size([8, 2]), torch.Size([2]), [1, 2])
    """
    generator = torch.Generator().manual_seed(seed)
    routes = torch.tensor([ROUTE_LEFT] * episodes_per_route + [ROUTE_RIGHT] * episodes_per_route)
    env = WallDetourEnv(len(routes), **env_kwargs)
    seeds = seed * 100_003 + torch.arange(len(routes))
    rollout = scripted_rollout(env, routes, seeds=seeds, generator=generator)
    keep, steps = rollout.get("success"), rollout.get("steps")
    actions = torch.where(steps.get("valid").unsqueeze(-1), steps.get("action"), 0.0)
    padded = torch.cat([actions, actions.new_zeros(len(routes), horizon, 2)], 1)
    chunks = padded.unfold(1, horizon, 1)[:, : actions.shape[1]].transpose(-1, -2)  # [N, T, H, 2]
    mask = steps.get("valid") & keep.unsqueeze(-1)
    return TensorDict(
        {
            "x": chunks[mask],
            "cond": TensorDict({"observation": steps.get("observation")[mask]}, [int(mask.sum())]),
            "route": routes.unsqueeze(-1).expand_as(mask)[mask],
        },
        batch_size=[int(mask.sum())],
    )
