"""WallDetourEnv: specs, geometry, scripted routes, Block-Left, shared resets, and its use in the collector."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.tasks import ROUTE_LEFT, ROUTE_NONE, ROUTE_RIGHT, WallDetourEnv, scripted_rollout
from torchrl_tmpo.tasks.wall_detour.env import LEFT_BLOCK, WALL
from torchrl_tmpo.tasks.wall_detour.demonstrations import wall_detour_demonstrations
from torchrl_tmpo.metrics import route_coverage
from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE


def _routes(n):
    return torch.tensor([ROUTE_LEFT] * n + [ROUTE_RIGHT] * n)


@pytest.mark.parametrize("block_left", [False, True])
def test_specs(block_left):
    check_env_specs(WallDetourEnv(6, block_left=block_left))


def test_both_scripted_routes_succeed_and_left_is_shorter():
    env = WallDetourEnv(40)
    out = scripted_rollout(env, _routes(20), generator=torch.Generator().manual_seed(3))
    left, right = out[:20], out[20:]
    assert left["success"].all() and right["success"].all()
    assert (left["route"] == ROUTE_LEFT).all() and (right["route"] == ROUTE_RIGHT).all()
    assert left["num_steps"].float().mean() < right["num_steps"].float().mean()
    # Both succeed; the reward is 0.9 + 0.1 * efficiency, so LEFT earns slightly more.
    assert ((out["episode_reward"] > 0.9) & (out["episode_reward"] <= 1.0)).all()
    assert left["episode_reward"].mean() > right["episode_reward"].mean()


def test_reward_is_straight_distance_over_travelled_path():
    out = scripted_rollout(WallDetourEnv(4), _routes(2), seeds=torch.arange(4), action_noise=0.0)
    for row in range(4):
        # Replay the actions one slot at a time; measure the path from the positions.
        replay = WallDetourEnv(1)
        state = replay.reset(TensorDict({"group_seed": torch.tensor([row])}, [1]))
        positions = [state["observation"][0]]
        for action in out["steps", "action"][row, : int(out["num_steps"][row])]:
            state = replay.step(state.set("action", action.unsqueeze(0)))["next"]
            positions.append(state["observation"][0])
        positions = torch.stack(positions)
        length = (positions[1:] - positions[:-1]).norm(dim=-1).sum().item()
        straight = (torch.tensor([0.0, 0.8]) - positions[0]).norm().item()
        expected = 0.9 + 0.1 * straight / max(length, straight)
        assert out["episode_reward"][row].item() == pytest.approx(expected, abs=1e-5)


def test_block_left_blocks_left_only():
    env = WallDetourEnv(40, block_left=True)
    out = scripted_rollout(env, _routes(20), generator=torch.Generator().manual_seed(4))
    assert not out[:20]["success"].any() and (out[:20]["route"] == ROUTE_NONE).all()
    assert out[20:]["success"].all() and (out[20:]["route"] == ROUTE_RIGHT).all()


@settings(max_examples=30, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.integers(0, 1000))
def test_moves_never_enter_a_wall(ax, ay, seed):
    env = WallDetourEnv(1, block_left=True, max_steps=200)
    td = env.reset(TensorDict({"group_seed": torch.tensor([seed])}, [1]))
    generator = torch.Generator().manual_seed(seed)
    for _ in range(30):
        action = torch.tensor([[ax, ay]]) + 0.3 * torch.randn(1, 2, generator=generator)
        td = env.step(td.set("action", action))["next"]
        x, y = td["observation"][0].tolist()
        for x0, x1, y0, y1 in (WALL, LEFT_BLOCK):
            assert not (x0 <= x <= x1 and y0 <= y <= y1)
        assert abs(x) <= 1 and abs(y) <= 1


def test_shared_resets_identical_within_a_group_and_different_across():
    env = WallDetourEnv(6)
    seeds = torch.tensor([5, 5, 5, 9, 9, 9])
    first = env.reset(TensorDict({"group_seed": seeds}, [6]))["observation"]
    again = WallDetourEnv(6).reset(TensorDict({"group_seed": seeds}, [6]))["observation"]
    assert torch.equal(first, again)
    assert (first[:3] == first[0]).all() and (first[3:] == first[3]).all()
    assert not torch.equal(first[0], first[3])


def test_partial_steps_leave_waiting_slots_unchanged():
    env = WallDetourEnv(3)
    td = env.reset(TensorDict({"group_seed": torch.tensor([0, 0, 0])}, [3]))
    before = td["observation"].clone()
    td.set("action", torch.ones(3, 2)).set("_step", torch.tensor([True, False, True]))
    after = env.step(td)["next"]["observation"]
    assert torch.equal(after[1], before[1]) and not torch.equal(after[0], before[0])


def test_bad_action_shape_names_the_shape():
    env = WallDetourEnv(2)
    td = env.reset()
    with pytest.raises(ValueError, match=r"\[2, 2\]"):
        env._step(td.set("action", torch.zeros(2, 3)))


def test_demonstrations_cover_both_routes_with_chunks():
    data = wall_detour_demonstrations(5, horizon=6)
    assert data["x"].shape[1:] == (6, 2)
    assert set(data["route"].tolist()) == {ROUTE_LEFT, ROUTE_RIGHT}
    assert data["x"].abs().max() <= 1.0


def test_grouped_collector_records_routes_success_and_steps():
    torch.manual_seed(0)
    net = ChunkVelocity(4, 2, observation_dim=2, hidden=16, num_blocks=1)
    policy = ActionChunkPolicy(FlowSampler(net, FlowSDE(0.5), event_shape=(4, 2), num_steps=2), execute_horizon=2,
                               generator=torch.Generator().manual_seed(0))
    collector = GroupedCollector(WallDetourEnv(6), policy, groups_per_batch=3, group_size=2, max_steps=9, total_groups=3,
                                 record_keys=["observation", "success", "route"])
    td = next(iter(collector))
    first = td["transitions", "cond", "observation"].reshape(3, 2, -1, 2, 2)[:, :, 0, 0]
    assert torch.equal(first[:, 0], first[:, 1]) and not torch.equal(first[0, 0], first[1, 0])
    steps = td["steps"]
    assert steps.batch_size == (3, 2, 9)
    assert torch.equal(steps["valid"].sum(-1), td["trajectories", "env_steps"])
    # The final recorded entries are the last executed step's.
    last = td["trajectories", "env_steps"] - 1
    final = steps["observation"].reshape(6, 9, 2)[torch.arange(6), last.reshape(6)]
    assert torch.equal(final.reshape(3, 2, 2), td["trajectories", "observation"])
    # The episode reward (sum of step rewards) pays only successful episodes.
    success = td["trajectories", "success"].reshape(3, 2)
    assert ((td["trajectories", "episode_reward"] > 0) == success).all()
    coverage = route_coverage(td["trajectories", "route"], td["trajectories", "success"])
    assert 0.0 <= coverage["success"] <= 1.0 and math.isfinite(coverage["route_entropy"])


def test_shared_resets_reach_the_env_through_transforms():
    from torchrl.envs import StepCounter, TransformedEnv

    env = TransformedEnv(WallDetourEnv(4), StepCounter())
    start = env.reset(TensorDict({"group_seed": torch.tensor([1, 1, 2, 2])}, [4]))["observation"]
    assert torch.equal(start[0], start[1]) and torch.equal(start[2], start[3]) and not torch.equal(start[1], start[2])
    check_env_specs(env)
