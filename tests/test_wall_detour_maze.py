"""The MuJoCo WallDetour variant: a gymnasium-robotics PointMaze with the asymmetric wall."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_tmpo.envs import HAS_GYMNASIUM_ROBOTICS
from torchrl_tmpo.tasks import ROUTE_LEFT, ROUTE_RIGHT

pytestmark = pytest.mark.skipif(not HAS_GYMNASIUM_ROBOTICS, reason="gymnasium-robotics is not installed")


def _drive(block_left, route, seed=0, steps=250):
    """The scripted PD controller (no noise, no jitter) in a raw gymnasium maze."""
    from torchrl_tmpo.tasks.wall_detour.maze import make_wall_detour_maze, scripted_maze_episode

    env = make_wall_detour_maze(block_left, steps)
    episode = scripted_maze_episode(env, route, seed=seed, max_steps=steps)
    env.close()
    return episode["success"], episode["positions"]


def test_both_routes_succeed_left_is_shorter_and_block_left_blocks_left_only():
    from torchrl_tmpo.tasks.wall_detour.maze import MAZE_ROUTE_BOUNDARY
    from torchrl_tmpo.metrics import label_routes

    left_ok, left_path = _drive(False, ROUTE_LEFT)
    right_ok, right_path = _drive(False, ROUTE_RIGHT)
    assert left_ok and right_ok and len(left_path) < len(right_path)
    blocked_left_ok, _ = _drive(True, ROUTE_LEFT)
    blocked_right_ok, _ = _drive(True, ROUTE_RIGHT)
    assert not blocked_left_ok and blocked_right_ok
    paths = [torch.tensor(p[: len(left_path)], dtype=torch.float32) for p in (left_path, right_path[: len(left_path)])]
    labels = label_routes(torch.stack(paths), torch.ones(2, len(left_path), dtype=torch.bool), **MAZE_ROUTE_BOUNDARY)
    assert labels.tolist()[0] == ROUTE_LEFT


def test_maze_demonstrations_hold_both_routes():
    from torchrl_tmpo.tasks.wall_detour.maze import wall_detour_maze_demonstrations

    data = wall_detour_maze_demonstrations(2, horizon=8)
    assert set(data["route"].tolist()) == {ROUTE_LEFT, ROUTE_RIGHT}
    assert data["x"].shape[1:] == (8, 2) and data["cond", "observation"].shape[-1] == 6


def test_maze_groups_share_resets_through_the_transform():
    from torchrl_tmpo.tasks.wall_detour.maze import POLICY_OBSERVATION_KEY, wall_detour_maze_env

    env = wall_detour_maze_env(4)
    start = env.reset(TensorDict({"group_seed": torch.tensor([7, 7, 8, 8])}, [4]))[POLICY_OBSERVATION_KEY]
    env.close()
    assert torch.equal(start[0], start[1]) and torch.equal(start[2], start[3]) and not torch.equal(start[1], start[2])


def test_policy_observation_is_position_velocity_then_goal_like_the_demonstrations():
    from torchrl_tmpo.tasks.wall_detour.maze import POLICY_OBSERVATION_KEY, wall_detour_maze_env

    env = wall_detour_maze_env(2)
    td = env.reset(TensorDict({"group_seed": torch.tensor([1, 2])}, [2]))
    env.close()
    expected = torch.cat([td["observation"], td["desired_goal"]], -1)
    assert torch.equal(td[POLICY_OBSERVATION_KEY], expected)
