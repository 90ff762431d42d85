"""WallDetour on MuJoCo: a gymnasium-robotics PointMaze with an asymmetric wall.

The maze (1 = wall, cells of size 1, the agent starts in ``r`` and must reach ``g``)::

    1 1 1 1 1 1 1 1
    1 0 0 g 0 0 0 1
    1 0 1 1 1 1 0 1      <- the wall; Block-Left closes the left gap too
    1 0 0 r 0 0 0 1
    1 1 1 1 1 1 1 1

The left gap is two cells from the start column, the right gap three: LEFT is shorter (a
scripted controller needs ~140 steps, RIGHT ~180). The point mass is driven by a force
``[-1, 1]^2``; gymnasium-robotics adds its uniform reset noise to the start and the goal (the
shared reset seed fixes both). The env is a :class:`GymnasiumGroupEnv` (seeded shared resets)
with ``"policy_observation"`` = position, velocity and goal (6 values) for the policy.
Success is the maze's ``info["success"]``; the episode reward is computed by the collector
(e.g. :class:`~torchrl_tmpo.rewards.SuccessEfficiencyReward`), and the route is labelled
from the recorded positions by :func:`~torchrl_tmpo.metrics.label_routes` with
:data:`MAZE_ROUTE_BOUNDARY`, for evaluation only.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import CatTensors, TransformedEnv

from torchrl_tmpo.tasks.wall_detour.env import ROUTE_LEFT, ROUTE_RIGHT

__all__ = [
    "MAZE_ROUTE_BOUNDARY",
    "POLICY_OBSERVATION_KEY",
    "make_wall_detour_maze",
    "scripted_maze_episode",
    "wall_detour_maze_demonstrations",
    "wall_detour_maze_env",
    "wall_detour_maze_map",
]

POLICY_OBSERVATION_KEY = "policy_observation"
#: The wall's row and its two ends in world coordinates (for ``label_routes``).
MAZE_ROUTE_BOUNDARY = {"boundary_y": 0.0, "left_x": -2.0, "right_x": 2.0}
_WAYPOINTS = {ROUTE_LEFT: ((-2.5, -1.0), (-2.5, 1.0)), ROUTE_RIGHT: ((2.5, -1.0), (2.5, 1.0))}


def wall_detour_maze_map(block_left: bool = False) -> list[list]:
    """The maze map (gymnasium-robotics ``maze_map`` format)."""
    return [
        [1, 1, 1, 1, 1, 1, 1, 1],
        [1, 0, 0, "g", 0, 0, 0, 1],
        [1, 1 if block_left else 0, 1, 1, 1, 1, 0, 1],
        [1, 0, 0, "r", 0, 0, 0, 1],
        [1, 1, 1, 1, 1, 1, 1, 1],
    ]


def make_wall_detour_maze(block_left: bool = False, max_episode_steps: int = 250):
    """One gymnasium PointMaze with the WallDetour map (ends on reaching the goal)."""
    import gymnasium

    from torchrl_tmpo.envs.shared_reset import register_gymnasium_robotics

    register_gymnasium_robotics()  # PointMaze is a gymnasium-robotics env

    return gymnasium.make("PointMaze_UMaze-v3", maze_map=wall_detour_maze_map(block_left), continuing_task=False,
                          max_episode_steps=max_episode_steps)


def wall_detour_maze_env(num_envs: int, *, block_left: bool = False, max_episode_steps: int = 250) -> TransformedEnv:
    """A batch of WallDetour mazes with seeded shared resets and the policy's observation.

    Examples:
        >>> env = wall_detour_maze_env(2)
        >>> td = env.reset(TensorDict({"group_seed": torch.tensor([3, 3])}, [2]))
        >>> td[POLICY_OBSERVATION_KEY].shape, bool((td["observation"][0] == td["observation"][1]).all())
        (torch.Size([2, 6]), True)
        >>> env.close()
    """
    from torchrl_tmpo.envs.gymnasium_group_env import GymnasiumGroupEnv

    make_env = functools.partial(make_wall_detour_maze, block_left, max_episode_steps)
    base = GymnasiumGroupEnv(make_env, num_envs)
    # sort=False: the policy sees [position, velocity, goal], the order of the demonstrations.
    observation = CatTensors(["observation", "desired_goal"], POLICY_OBSERVATION_KEY, del_keys=False, sort=False)
    return TransformedEnv(base, observation)


def _controller(position, velocity, waypoint):
    return np.clip(2.0 * (waypoint - position) - 0.5 * velocity, -1.0, 1.0)


def scripted_maze_episode(
    env, route: int, *, seed: int, max_steps: int, rng: np.random.Generator | None = None,
    action_noise: float = 0.0, waypoint_jitter: float = 0.0,
) -> dict:
    """One episode of a PD controller through the route's two waypoints, then to the goal.

    Args:
        env: a gymnasium maze (:func:`make_wall_detour_maze`).
        route: :data:`ROUTE_LEFT` or :data:`ROUTE_RIGHT`.
        seed: the reset seed; max_steps: the step limit.
        rng: for the waypoint jitter and the action noise (needed when either is non-zero).

    Returns:
        ``{"observations": [T, 6] (position, velocity, goal before each step), "actions": [T, 2],
        "positions": [T, 2] (after each step), "success": bool}`` as numpy arrays.
    """
    if (action_noise or waypoint_jitter) and rng is None:
        raise ValueError("scripted_maze_episode needs an rng for a non-zero action_noise or waypoint_jitter.")
    obs, _ = env.reset(seed=seed)
    waypoints = [np.array(w) + (rng.uniform(-waypoint_jitter, waypoint_jitter, 2) if waypoint_jitter else 0.0)
                 for w in _WAYPOINTS[route]]
    waypoints.append(obs["desired_goal"].copy())
    current, observations, actions, positions, success = 0, [], [], [], False
    for _ in range(max_steps):
        position, velocity = obs["observation"][:2], obs["observation"][2:]
        if current < len(waypoints) - 1 and np.linalg.norm(waypoints[current] - position) < 0.4:
            current += 1
        action = _controller(position, velocity, waypoints[current])
        if action_noise:
            action = np.clip(action + action_noise * rng.normal(size=2), -1.0, 1.0)
        observations.append(np.concatenate([obs["observation"], obs["desired_goal"]]))
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        positions.append(obs["observation"][:2].copy())
        if terminated or truncated:
            success = bool(info.get("success", False))
            break
    return {"observations": np.stack(observations), "actions": np.stack(actions), "positions": np.stack(positions),
            "success": success}


def wall_detour_maze_demonstrations(
    episodes_per_route: int, *, horizon: int, seed: int = 0, max_episode_steps: int = 250,
    action_noise: float = 0.1, waypoint_jitter: float = 0.2,
) -> TensorDict:
    """Chunked BC data from a scripted PD controller driving LEFT and RIGHT through the maze.

    Same layout as :func:`~torchrl_tmpo.tasks.wall_detour_demonstrations`: ``"x"`` ``[M, H, 2]``,
    ``("cond", "observation")`` ``[M, 6]`` (the policy observation), ``"route"`` ``[M]``; only
    successful episodes are kept.
    """
    rng = np.random.default_rng(seed)
    env = make_wall_detour_maze(False, max_episode_steps)
    chunks, observations, routes = [], [], []
    for episode in range(2 * episodes_per_route):
        route = ROUTE_LEFT if episode < episodes_per_route else ROUTE_RIGHT
        demo = scripted_maze_episode(env, route, seed=seed * 100_003 + episode, max_steps=max_episode_steps, rng=rng,
                                     action_noise=action_noise, waypoint_jitter=waypoint_jitter)
        if not demo["success"]:
            continue
        actions = np.concatenate([demo["actions"], np.zeros((horizon, 2))])
        for t in range(len(demo["actions"])):
            chunks.append(actions[t : t + horizon])
            observations.append(demo["observations"][t])
            routes.append(route)
    env.close()
    count = len(chunks)
    return TensorDict(
        {
            "x": torch.tensor(np.stack(chunks), dtype=torch.float32),
            "cond": TensorDict({"observation": torch.tensor(np.stack(observations), dtype=torch.float32)}, [count]),
            "route": torch.tensor(routes),
        },
        batch_size=[count],
    )
