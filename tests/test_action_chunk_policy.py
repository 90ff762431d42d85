"""ActionChunkPolicy in a TorchRL env, and as an actor for the losses."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.transforms import MultiAction

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.data import independent_groups
from torchrl_tmpo.modules import FlowNoise, NoiseHead

import functools  # noqa: E402

from conftest import make_chunk_policy  # noqa: E402

_chunk_policy = functools.partial(make_chunk_policy, num_steps=3, hidden=32, generator=False)



def test_rollout_through_multi_action_keeps_chunks_and_transitions():
    env = TransformedEnv(GymEnv("Pendulum-v1"), MultiAction())
    env.set_seed(0)
    policy = _chunk_policy()
    rollout = env.rollout(3, policy)
    assert rollout["action"].shape == (3, 2, 1)
    assert rollout["vla_action", "chunk"].shape == (3, 4, 1)
    torch.testing.assert_close(rollout["action"], rollout["vla_action", "chunk"][:, :2])
    transitions = rollout["chunk_transitions"]
    assert transitions.batch_size == (3, 3)
    # The rollout stacks 3 sample() calls of one row each; log_prob scores each step's 3 rows in one
    # network call, which a BLAS may round apart from three 1-row calls: equal to rounding only.
    torch.testing.assert_close(policy.log_prob(transitions), transitions["log_prob"], atol=1e-5, rtol=0)


def test_instruction_conditions_the_chunk():
    policy = _chunk_policy(instruction_dim=2)
    obs = torch.zeros(4, 3)
    generator_seed = 3
    chunks = []
    for instruction in (torch.zeros(4, 2), torch.ones(4, 2)):
        policy.generator = torch.Generator().manual_seed(generator_seed)
        td = policy(TensorDict({"observation": obs, "instruction": instruction}, [4]))
        chunks.append(td["vla_action", "chunk"])
    assert not torch.allclose(chunks[0], chunks[1])


@pytest.mark.parametrize("loss_cls", [TrajectoryMatchingLoss, FlowGRPOLoss])
def test_gradient_reaches_the_action_expert_through_both_losses(loss_cls):
    policy = _chunk_policy(kernel=FlowNoise(NoiseHead((4, 1), hidden=8)))
    obs = torch.randn(3, 1, 3).expand(3, 5, 3).reshape(15, 3)  # 3 groups x 5 slots, shared observation
    td = policy(TensorDict({"observation": obs}, [15]))
    reward = -td["vla_action", "chunk"].pow(2).sum((-1, -2)).reshape(3, 5)
    groups = independent_groups(td["chunk_transitions"].reshape(3, 5, -1), reward)
    out = loss_cls(policy)(groups)
    next(value for key, value in out.items() if key.startswith("loss_")).backward()
    velocity = policy.sampler.velocity_net
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in velocity.parameters())
    assert any(p.grad is not None for p in policy.sampler.kernel.parameters())


def test_chunk_shorter_than_executed_prefix_raises():
    with pytest.raises(ValueError, match=r"execute_horizon=5 must lie in \[1, H=4\]"):
        _chunk_policy(horizon=4, execute=5)
    with pytest.raises(ValueError, match=r"execute_horizon must be an integer >= 1, got 0\."):
        _chunk_policy(horizon=4, execute=0)
    with pytest.raises(TypeError, match=r"execute_horizon must be an integer, got 2.0 \(float\)\."):
        _chunk_policy(horizon=4, execute=2.0)
