"""Velocity networks ``v(x, t, cond)`` for the flow sampler.

Every network here maps ``x [N, *event]``, ``t [N]`` and an optional condition to a
tensor shaped like ``x``. :class:`~torchrl_tmpo.modules.DiffusersVelocity` adapts
diffusers' image transformers to the same call.
"""

from __future__ import annotations

import functools
import math

import torch
from tensordict import NestedKey, TensorDictBase
from torch import Tensor, nn

from torchrl_tmpo.checks import check_number

__all__ = ["sinusoidal_time_embedding", "MLPVelocity", "ChunkVelocity"]


@functools.lru_cache(maxsize=64)
def _cached_frequencies(dim: int, max_period: float, device: torch.device) -> Tensor:
    """The embedding's ``dim // 2`` frequencies (float32), built once per (dim, period, device)."""
    # A plain tensor even when first asked for under inference_mode: an inference tensor could
    # not take part in a later autograd graph.
    with torch.inference_mode(False), torch.no_grad():
        return _frequencies(dim, max_period, device)


def _frequencies(dim: int, max_period: float, device) -> Tensor:
    return torch.exp(-math.log(max_period) * torch.arange(dim // 2, device=device) / (dim // 2))


def sinusoidal_time_embedding(t: Tensor, dim: int, max_period: float = 1000.0) -> Tensor:
    """Sinusoidal features of a time in [0, 1]: ``[N] -> [N, dim]`` (dim even).

    The frequencies are computed once per ``(dim, max_period, device)`` and cached. A time
    shared by the whole batch, passed as an expanded view (stride 0, as
    :class:`~torchrl_tmpo.modules.FlowSampler` passes it), is embedded once and the row
    expanded: the same values, without N identical sines and cosines.

    Examples:
        >>> sinusoidal_time_embedding(torch.tensor([0.0, 1.0]), 4).shape
        torch.Size([2, 4])
        >>> shared = sinusoidal_time_embedding(torch.tensor(0.3).expand(5), 4)
        >>> shared.shape, shared.stride(), torch.equal(shared, sinusoidal_time_embedding(torch.full((5,), 0.3), 4))
        (torch.Size([5, 4]), (0, 1), True)
    """
    if dim % 2:
        raise ValueError(f"the time embedding dim must be even, got {dim}.")
    if torch.compiler.is_compiling():  # no Python-side cache of traced tensors
        frequencies = _frequencies(dim, max_period, t.device)
    else:
        frequencies = _cached_frequencies(dim, float(max_period), t.device)
    if t.ndim == 1 and t.shape[0] > 1 and t.stride(0) == 0:
        return _embed(t[:1], frequencies).expand(t.shape[0], dim)
    return _embed(t, frequencies)


def _embed(t: Tensor, frequencies: Tensor) -> Tensor:
    angles = (t.float() * 1000.0).unsqueeze(-1) * frequencies
    return torch.cat([angles.sin(), angles.cos()], -1)


class MLPVelocity(nn.Module):
    """The paper's toy velocity network: a three-layer MLP on ``[x, time embedding, cond]``.

    Args:
        event_dim: size of the (flat) state.
        hidden: width of the two hidden layers.
        time_dim: size of the sinusoidal time embedding.
        cond_dim: size of a flat tensor condition (0: unconditional).

    Examples:
        >>> net = MLPVelocity(event_dim=2, cond_dim=3)
        >>> net(torch.zeros(5, 2), torch.rand(5), torch.zeros(5, 3)).shape
        torch.Size([5, 2])
    """

    def __init__(self, event_dim: int, hidden: int = 128, time_dim: int = 32, cond_dim: int = 0) -> None:
        super().__init__()
        self.time_dim, self.cond_dim = time_dim, cond_dim
        self.net = nn.Sequential(
            nn.Linear(event_dim + time_dim + cond_dim, hidden),
            nn.SiLU(),
            nn.Linear(hidden, hidden),
            nn.SiLU(),
            nn.Linear(hidden, event_dim),
        )

    def forward(self, x: Tensor, t: Tensor, cond: Tensor | None = None) -> Tensor:
        inputs = [x, sinusoidal_time_embedding(t, self.time_dim).to(x.dtype)]
        if self.cond_dim:
            if cond is None:
                raise ValueError(f"MLPVelocity was built with cond_dim={self.cond_dim} but got cond=None.")
            inputs.append(cond)
        return self.net(torch.cat(inputs, -1))


class ChunkVelocity(nn.Module):
    """A small action expert: velocity of an action chunk ``[N, H, A]``.

    Conditioned on observation features and (optionally) an instruction embedding,
    read from a TensorDict condition (batch ``[N]``). The chunk is flattened, joined
    with the time embedding and the condition features, and passed through a
    residual MLP; every action of the chunk sees every other (like the attention
    of a transformer action expert, at toy scale).

    Args:
        horizon: H, actions per chunk.
        action_dim: A.
        observation_dim: size of the observation features.
        instruction_dim: size of the instruction embedding (0: none).
        hidden: width; num_blocks: residual blocks; time_dim: time embedding size.
        observation_key, instruction_key: keys inside the condition TensorDict.

    The observation is standardized by the buffers ``observation_loc`` and
    ``observation_scale`` (identity until :meth:`set_observation_normalization` sets them from
    the demonstrations). They live in the network, as Diffusion Policy keeps its normalizer in
    the policy, so a checkpoint, a frozen reference copy and every rollout use the same ones.
    Robot observations need it: Fetch's positions are metres in world frame (about 1.3, 0.75,
    0.42) that vary by centimetres, and an MLP fed them raw cannot tell one grasp from another.

    Examples:
        >>> from tensordict import TensorDict
        >>> net = ChunkVelocity(horizon=4, action_dim=2, observation_dim=6, instruction_dim=3)
        >>> cond = TensorDict({"observation": torch.zeros(5, 6), "instruction": torch.zeros(5, 3)}, [5])
        >>> net(torch.zeros(5, 4, 2), torch.rand(5), cond).shape
        torch.Size([5, 4, 2])
        >>> net.set_observation_normalization(torch.tensor([[1.0, 0, 0, 0, 0, 0], [5.0, 0, 0, 0, 0, 0]]))
        >>> net.observation_loc[0].item(), round(net.observation_scale[0].item(), 3), round(net.observation_scale[1].item(), 3)
        (3.0, 2.828, 0.01)
    """

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        observation_dim: int,
        instruction_dim: int = 0,
        hidden: int = 256,
        num_blocks: int = 2,
        time_dim: int = 32,
        *,
        observation_key: NestedKey = "observation",
        instruction_key: NestedKey = "instruction",
    ) -> None:
        super().__init__()
        self.horizon, self.action_dim, self.time_dim = horizon, action_dim, time_dim
        self.instruction_dim = instruction_dim
        self.observation_key, self.instruction_key = observation_key, instruction_key
        cond_size = observation_dim + instruction_dim + time_dim
        self.input = nn.Linear(horizon * action_dim + cond_size, hidden)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
            for _ in range(num_blocks)
        )
        self.output = nn.Linear(hidden, horizon * action_dim)
        self.register_buffer("observation_loc", torch.zeros(observation_dim))
        self.register_buffer("observation_scale", torch.ones(observation_dim))

    @torch.no_grad()
    def set_observation_normalization(self, observations: Tensor, *, min_scale: float = 1e-2) -> None:
        """Standardizes the observation input by the mean and std of ``observations``.

        Args:
            observations: ``[N, observation_dim]``, e.g. the BC demonstrations' observations.
            min_scale: the smallest std used; a feature that is constant in the demonstrations
                (a block's rotation, say) is divided by it instead of by zero.
        """
        if observations.ndim != 2 or observations.shape[-1] != self.observation_loc.numel():
            raise ValueError(
                f"set_observation_normalization expects observations [N, {self.observation_loc.numel()}], "
                f"got {tuple(observations.shape)}."
            )
        if observations.shape[0] < 2:
            raise ValueError(f"set_observation_normalization needs at least 2 observations, got {observations.shape[0]}.")
        min_scale = check_number("min_scale", min_scale, minimum=0, strict=True)
        observations = observations.to(self.observation_loc)
        self.observation_loc.copy_(observations.mean(0))
        self.observation_scale.copy_(observations.std(0).clamp_min(min_scale))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # A checkpoint from before the normalization buffers existed (torchrl_tmpo < 0.7) was
        # trained on raw observations: load it with the identity.
        for name, fill in (("observation_loc", torch.zeros_like), ("observation_scale", torch.ones_like)):
            state_dict.setdefault(prefix + name, fill(getattr(self, name)))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: Tensor, t: Tensor, cond: TensorDictBase) -> Tensor:
        if x.shape[-2:] != (self.horizon, self.action_dim):
            raise ValueError(
                f"ChunkVelocity expects chunks [N, {self.horizon}, {self.action_dim}], got {tuple(x.shape)}."
            )
        features = [x.flatten(-2), sinusoidal_time_embedding(t, self.time_dim).to(x.dtype),
                    (cond.get(self.observation_key) - self.observation_loc) / self.observation_scale]
        if self.instruction_dim:
            features.append(cond.get(self.instruction_key))
        hidden = self.input(torch.cat(features, -1))
        for block in self.blocks:
            hidden = hidden + block(hidden)
        return self.output(hidden).unflatten(-1, (self.horizon, self.action_dim))
