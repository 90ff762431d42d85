"""ActionChunkPolicy: a flow policy that acts in TorchRL envs with action chunks.

:func:`chunk_flow_policy` builds the experiments' chunk policy (a :class:`ChunkVelocity` sampled
with the Flow-SDE or the Flow-Noise kernel) from plain data, so that a saved one is rebuilt by
:func:`torchrl_tmpo.trainers.load_policy`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.data.vla.schema import ACTION_CHUNK_KEY

from torchrl_tmpo.checks import check_choice, check_integer
from torchrl_tmpo.modules.flow_sampler import FlowSampler
from torchrl_tmpo.modules.transition_kernels import flow_transition_kernel
from torchrl_tmpo.modules.velocity_nets import ChunkVelocity

__all__ = ["ActionChunkPolicy", "CHUNK_POLICY_KERNELS", "GENERATOR_STATE_KEY", "chunk_flow_policy"]

CHUNK_POLICY_KERNELS = ("flow_sde", "flow_noise")  # the kernels chunk_flow_policy builds

GENERATOR_STATE_KEY = "generator_state"  # the entry of ActionChunkPolicy.generator_state_dict()


class _PickledGenerator(NamedTuple):
    """A noise generator as it travels through pickle (see ``ActionChunkPolicy.__getstate__``)."""

    device: str
    state: bytes


class ActionChunkPolicy(TensorDictModuleBase):
    """Observation (+ instruction) -> a chunk of H actions through a :class:`FlowSampler`.

    Writes the full chunk ``[*B, H, A]`` at ``chunk_key`` (TorchRL's
    ``("vla_action", "chunk")``), its executed prefix ``[*B, H', A]`` at
    ``action_key`` (the layout TorchRL's ``MultiAction`` transform steps through),
    and the sampler's stochastic transitions (batch ``[*B, n_stochastic]``) at
    ``transitions_key`` so that a collector can store them. It is also an actor for
    the losses: ``log_prob`` and ``transition_moments`` delegate to the sampler.

    The velocity network receives a TensorDict condition with ``"observation"``
    (and ``"instruction"`` when ``instruction_key`` is set), e.g. a
    :class:`~torchrl_tmpo.modules.ChunkVelocity`.

    Args:
        sampler: a FlowSampler whose ``event_shape`` is ``(H, A)``.

    Keyword Args:
        execute_horizon: H', the number of actions executed per query (<= H).
        observation_key, instruction_key: inputs (``instruction_key=None``: none).
        action_key, chunk_key, transitions_key: outputs.
        generator: optional ``torch.Generator`` for reproducible action noise; None draws the
            noise from torch's global RNG (``torch.get_rng_state()`` then holds its state).
            :meth:`generator_state_dict` / :meth:`load_generator_state_dict` save and restore
            it (the module's ``state_dict`` holds the weights only).

    Examples:
        >>> from torchrl_tmpo.modules import ChunkVelocity, FlowSampler, FlowSDE
        >>> sampler = FlowSampler(ChunkVelocity(horizon=4, action_dim=2, observation_dim=3),
        ...                       FlowSDE(0.5), event_shape=(4, 2), num_steps=3)
        >>> policy = ActionChunkPolicy(sampler, execute_horizon=2)
        >>> td = policy(TensorDict({"observation": torch.zeros(5, 3)}, [5]))
        >>> td["action"].shape, td["vla_action", "chunk"].shape, td["chunk_transitions"].batch_size
        (torch.Size([5, 2, 2]), torch.Size([5, 4, 2]), torch.Size([5, 3]))
    """

    def __init__(
        self,
        sampler: FlowSampler,
        *,
        execute_horizon: int,
        observation_key: NestedKey = "observation",
        instruction_key: NestedKey | None = None,
        action_key: NestedKey = "action",
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        transitions_key: NestedKey = "chunk_transitions",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if len(sampler.event_shape) != 2:
            raise ValueError(
                f"ActionChunkPolicy needs a sampler with event_shape (H, A), got {sampler.event_shape}."
            )
        horizon = sampler.event_shape[0]
        execute_horizon = check_integer("execute_horizon", execute_horizon, minimum=1)
        if execute_horizon > horizon:
            raise ValueError(
                f"execute_horizon={execute_horizon} must lie in [1, H={horizon}]: the policy's chunk "
                "cannot be shorter than the executed prefix."
            )
        self.sampler = sampler
        self.horizon, self.execute_horizon = horizon, execute_horizon
        self.observation_key, self.instruction_key = observation_key, instruction_key
        self.action_key, self.chunk_key, self.transitions_key = action_key, chunk_key, transitions_key
        self.generator = generator
        self.in_keys = [observation_key] + ([instruction_key] if instruction_key is not None else [])
        self.out_keys = [action_key, chunk_key, transitions_key]

    def __getstate__(self) -> dict:
        # A torch.Generator's own pickling sends its state as a tensor, which torch's
        # multiprocessing pickler moves to shared memory, and TorchRL's worker processes then
        # fail to start ("unable to resize file"): send the generator as plain bytes instead.
        state = dict(super().__getstate__())
        generator = state.get("generator")
        if generator is not None:
            state["generator"] = _PickledGenerator(str(generator.device), bytes(generator.get_state().numpy()))
        return state

    def __setstate__(self, state: dict) -> None:
        generator = state.get("generator")
        if isinstance(generator, _PickledGenerator):
            rebuilt = torch.Generator(device=generator.device)
            rebuilt.set_state(torch.frombuffer(bytearray(generator.state), dtype=torch.uint8))
            state = {**state, "generator": rebuilt}
        super().__setstate__(state)

    def generator_state_dict(self) -> dict[str, Tensor]:
        """The noise generator's state: ``{GENERATOR_STATE_KEY: uint8 tensor}``, ``{}`` without one.

        Plain tensors only (``torch.load(..., weights_only=True)`` reads it back).

        Examples:
            >>> from torchrl_tmpo.modules import ChunkVelocity, FlowSampler, FlowSDE
            >>> sampler = FlowSampler(ChunkVelocity(horizon=2, action_dim=1, observation_dim=1),
            ...                       FlowSDE(0.5), event_shape=(2, 1), num_steps=2)
            >>> policy = ActionChunkPolicy(sampler, execute_horizon=1, generator=torch.Generator().manual_seed(0))
            >>> saved = policy.generator_state_dict()
            >>> first = policy(TensorDict({"observation": torch.zeros(3, 1)}, [3]))["action"]
            >>> policy.load_generator_state_dict(saved)  # replays the same noise
            >>> torch.equal(first, policy(TensorDict({"observation": torch.zeros(3, 1)}, [3]))["action"])
            True
        """
        if self.generator is None:
            return {}
        return {GENERATOR_STATE_KEY: self.generator.get_state()}

    def load_generator_state_dict(self, state_dict: dict[str, Tensor]) -> None:
        """Restores :meth:`generator_state_dict`; the noise source must match (generator or global RNG)."""
        saved = state_dict.get(GENERATOR_STATE_KEY)
        if saved is None and self.generator is not None:
            raise ValueError(
                f"the state has no {GENERATOR_STATE_KEY!r} (the saved policy drew its noise from torch's global "
                "RNG) but this policy has a generator: build it with generator=None and restore the RNG with "
                "torch.set_rng_state."
            )
        if saved is not None and self.generator is None:
            raise ValueError(
                f"the state holds {GENERATOR_STATE_KEY!r} (the saved policy had a noise generator) but this "
                "policy has generator=None: build it with a torch.Generator to restore the noise stream."
            )
        if saved is not None:
            self.generator.set_state(saved.to(torch.uint8).cpu())

    def condition(self, tensordict: TensorDictBase) -> TensorDict:
        """The velocity network's condition, flattened to batch ``[N]``, in the policy's dtype.

        Simulators often emit float64 observations; they are cast to the sampler's dtype.
        """
        entries = {"observation": tensordict.get(self.observation_key)}
        if self.instruction_key is not None:
            entries["instruction"] = tensordict.get(self.instruction_key)
        dtype = self.sampler.times.dtype
        entries = {key: value.to(dtype) if value.is_floating_point() else value for key, value in entries.items()}
        return TensorDict(entries, batch_size=tensordict.batch_size).reshape(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_size = tensordict.batch_size
        cond = self.condition(tensordict)
        chunk, transitions = self.sampler.sample(cond, generator=self.generator)
        chunk = chunk.reshape(*batch_size, *chunk.shape[1:])
        tensordict.set(self.chunk_key, chunk)
        tensordict.set(self.action_key, chunk[..., : self.execute_horizon, :])
        tensordict.set(self.transitions_key, transitions.reshape(*batch_size, transitions.batch_size[-1]))
        return tensordict

    def log_prob(self, transitions: TensorDictBase, *, reduction: str | None = None) -> Tensor:
        """Log-density of recorded chunk transitions under the current parameters."""
        return self.sampler.log_prob(transitions, reduction=reduction)

    def transition_moments(self, transitions: TensorDictBase) -> tuple[Tensor, Tensor]:
        return self.sampler.transition_moments(transitions)


def chunk_flow_policy(
    horizon: int,
    action_dim: int,
    observation_dim: int,
    *,
    execute_horizon: int,
    hidden: int = 256,
    num_blocks: int = 2,
    time_dim: int = 32,
    kernel: str = "flow_sde",
    noise_level: float = 0.5,
    noise_hidden: int = 64,
    sigma_min: float = 0.02,
    sigma_max: float = 0.3,
    flow_steps: int = 4,
    observation_key: NestedKey | Sequence[str] = "observation",
    seed: int | None = None,
    velocity_net: ChunkVelocity | None = None,
) -> ActionChunkPolicy:
    """An :class:`ActionChunkPolicy` over a :class:`ChunkVelocity`, built from plain data.

    The strategy-coverage experiments' policy (``examples/wall_detour.py``,
    ``examples/dual_target.py``), and the builder their saved policies name: every argument but
    ``velocity_net`` is JSON data, so ``torchrl_tmpo.trainers.load_policy`` rebuilds the module
    from ``policy.json`` and loads its weights (the velocity network's observation-normalization
    buffers and a Flow-Noise head's parameters included: they are in the ``state_dict``).

    Args:
        horizon: H, actions per chunk.
        action_dim: A.
        observation_dim: size of the observation the policy reads.

    Keyword Args:
        execute_horizon: H', actions executed per query (``1 <= H' <= H``).
        hidden, num_blocks, time_dim: the :class:`ChunkVelocity`'s width, residual blocks and
            time-embedding size.
        kernel: ``"flow_sde"`` (:class:`FlowSDE` at ``noise_level``) or ``"flow_noise"``
            (:class:`FlowNoise` with a :class:`NoiseHead` of width ``noise_hidden``, the std
            bounded to ``[sigma_min, sigma_max]``).
        noise_level: the Flow-SDE ``a`` (unused by ``"flow_noise"``).
        noise_hidden, sigma_min, sigma_max: the Flow-Noise head (unused by ``"flow_sde"``).
        flow_steps: denoising steps per chunk (all stochastic).
        observation_key: the entry the policy reads (a nested key may be given as a list, as
            JSON stores a tuple).
        seed: seeds the policy's own noise generator (``None``: torch's global RNG).
        velocity_net: a trained :class:`ChunkVelocity` to use (not copied) instead of a freshly
            initialized one; its sizes must match ``horizon``, ``action_dim`` and
            ``observation_dim``. Building the kernel draws from the global RNG first either way.

    Returns:
        The policy: ``policy(td)`` writes the executed actions ``[*B, H', A]`` at ``"action"``
        and the chunk ``[*B, H, A]`` at ``("vla_action", "chunk")``.

    Raises:
        ValueError: an unknown ``kernel``, a size below 1, or a ``velocity_net`` of other sizes
            (the mismatched argument is named).

    Examples:
        >>> policy = chunk_flow_policy(4, 2, 3, execute_horizon=2, hidden=16, kernel="flow_noise", seed=0)
        >>> td = policy(TensorDict({"observation": torch.zeros(5, 3)}, [5]))
        >>> td["action"].shape, td["vla_action", "chunk"].shape
        (torch.Size([5, 2, 2]), torch.Size([5, 4, 2]))
        >>> trained = ChunkVelocity(4, 2, observation_dim=3, hidden=16)
        >>> policy = chunk_flow_policy(4, 2, 3, execute_horizon=2, hidden=16, velocity_net=trained)
        >>> policy.sampler.velocity_net is trained
        True
    """
    sizes = {"horizon": horizon, "action_dim": action_dim, "observation_dim": observation_dim, "hidden": hidden,
             "flow_steps": flow_steps}
    sizes = {name: check_integer(name, value, minimum=1) for name, value in sizes.items()}
    kernel = check_choice("kernel", kernel, CHUNK_POLICY_KERNELS)
    event_shape = (sizes["horizon"], sizes["action_dim"])
    transition = flow_transition_kernel(kernel, event_shape, noise_level=noise_level, noise_hidden=noise_hidden,
                                        sigma_min=sigma_min, sigma_max=sigma_max)
    if velocity_net is None:
        velocity_net = ChunkVelocity(sizes["horizon"], sizes["action_dim"], observation_dim=sizes["observation_dim"],
                                     hidden=sizes["hidden"], num_blocks=num_blocks, time_dim=time_dim)
    else:
        given = {"horizon": velocity_net.horizon, "action_dim": velocity_net.action_dim,
                 "observation_dim": velocity_net.observation_loc.numel()}
        for name, value in given.items():
            if value != sizes[name]:
                raise ValueError(f"velocity_net has {name}={value}, but the policy is built with {name}={sizes[name]}.")
    if isinstance(observation_key, list):  # JSON's form of a nested key
        observation_key = tuple(observation_key)
    sampler = FlowSampler(velocity_net, transition, event_shape=event_shape, num_steps=sizes["flow_steps"])
    generator = None if seed is None else torch.Generator().manual_seed(seed)
    return ActionChunkPolicy(sampler, execute_horizon=execute_horizon, observation_key=observation_key,
                             generator=generator)
