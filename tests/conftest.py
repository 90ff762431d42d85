"""Shared test helpers: one small action-chunk flow policy for every collector and env test."""

import torch

from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE


def make_chunk_policy(observation_dim: int = 3, action_dim: int = 1, *, horizon: int = 4, execute: int = 2,
                      seed: int = 0, num_steps: int = 2, hidden: int = 16, instruction_dim: int = 0, kernel=None,
                      generator: bool = True, **policy_kwargs) -> ActionChunkPolicy:
    """A seeded ``ActionChunkPolicy`` over a one-block ``ChunkVelocity`` and a Flow-SDE sampler.

    ``generator=False`` draws the action noise from torch's global generator (a
    ``torch.Generator`` does not pickle into worker processes). ``policy_kwargs`` go to
    ``ActionChunkPolicy`` (e.g. ``observation_key``).
    """
    torch.manual_seed(seed)
    net = ChunkVelocity(horizon, action_dim, observation_dim, instruction_dim, hidden=hidden, num_blocks=1)
    sampler = FlowSampler(net, kernel or FlowSDE(0.5), event_shape=(horizon, action_dim), num_steps=num_steps)
    return ActionChunkPolicy(sampler, execute_horizon=execute,
                             instruction_key="instruction" if instruction_dim else None,
                             generator=torch.Generator().manual_seed(seed) if generator else None, **policy_kwargs)
