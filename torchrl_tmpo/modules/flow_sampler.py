"""FlowSampler: runs a time grid from noise to data and records the stochastic transitions."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from torchrl_tmpo.data.trajectory_groups import independent_groups
from torchrl_tmpo.modules.transition_kernels import EulerODE, TransitionKernel, gaussian_log_prob

__all__ = ["FlowSampler", "GroupSampling", "condition_batch_size", "sample_independent_groups", "time_grid"]


def condition_batch_size(cond, batch_size: int | None) -> int:
    """The batch size B given by a condition (tensor or TensorDict) or, without one, by ``batch_size``.

    Examples:
        >>> condition_batch_size(torch.zeros(3, 2), None), condition_batch_size(None, 5)
        (3, 5)
    """
    if cond is None:
        if batch_size is None:
            raise ValueError("sampling needs batch_size (or num_groups) when there is no condition.")
        return batch_size
    size = cond.batch_size[0] if isinstance(cond, TensorDictBase) else cond.shape[0]
    if batch_size is not None and batch_size != size:
        raise ValueError(f"batch_size={batch_size} but the condition has leading size {size}.")
    return size


def time_grid(num_steps: int, kind: str = "uniform", shift: float = 3.0) -> Tensor:
    """Times ``t_0 = 1 > t_1 > ... > t_S = 0`` of a sampler with S steps.

    ``"uniform"`` is linear; ``"shifted"`` is the SD3/FLUX grid
    ``t' = shift t / (1 + (shift - 1) t)``, which spends more steps at high noise.

    Examples:
        >>> time_grid(4)
        tensor([1.0000, 0.7500, 0.5000, 0.2500, 0.0000])
        >>> time_grid(2, "shifted", shift=3.0)
        tensor([1.0000, 0.7500, 0.0000])
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}.")
    grid = torch.linspace(1.0, 0.0, num_steps + 1)
    if kind == "uniform":
        return grid
    if kind == "shifted":
        return shift * grid / (1 + (shift - 1) * grid)
    raise ValueError(f"time grid kind must be 'uniform' or 'shifted', got {kind!r}.")


class GroupSampling:
    """Mixin: ``sample_groups(...)`` for policies with ``sample`` and ``event_shape``."""

    def sample_groups(
        self,
        cond=None,
        *,
        group_size: int,
        reward_fn: Callable[[Tensor], Tensor],
        num_groups: int | None = None,
        generator: torch.Generator | None = None,
    ) -> TensorDict:
        """K independent trajectories per context in the layout (:func:`sample_independent_groups`)."""
        return sample_independent_groups(self, cond, group_size=group_size, reward_fn=reward_fn,
                                         num_groups=num_groups, generator=generator)


class FlowSampler(GroupSampling, nn.Module):
    """A stochastic flow/diffusion policy: velocity network + transition kernels + time grid.

    ``sample`` integrates from Gaussian noise at ``t = 1`` to a sample at ``t = 0``;
    the steps listed in ``stochastic_steps`` use ``kernel`` (a Gaussian transition
    whose log-density is recorded), the others use ``solver`` (deterministic).
    ``log_prob`` recomputes the recorded transitions' log-densities under the
    current parameters: on-policy it equals the recorded ``log_prob``.

    Recorded transitions (batch ``[B, number of stochastic steps]``)::

        "x", "x_next"   [B, n, *event]   state before / after the step
        "t", "t_next"   [B, n]           times of the step
        "step"          [B, n] long      index of the step in the grid
        "cond"          [B, n, ...]      the condition (if any), broadcast along n
        "log_prob"      [B, n]           log-density at sampling time (``reduction``)

    Args:
        velocity_net: ``(x [N, *event], t [N], cond [N, ...] | None) -> [N, *event]``
            (a velocity ``noise - x_data`` for flow kernels, epsilon for DDIM).
        kernel: the stochastic :class:`~torchrl_tmpo.modules.TransitionKernel`.
        event_shape: shape of one sample.
        num_steps: S.
        solver: the deterministic step (default :class:`EulerODE`).
        stochastic_steps: grid indices that use ``kernel`` (default: all).
        grid: ``"uniform"`` or ``"shifted"`` (with ``shift``), or an explicit 1-D tensor.
        reduction: how the recorded ``log_prob`` reduces event dims (``"sum"``: exact).

    Examples:
        >>> from torchrl_tmpo.modules import FlowSDE, MLPVelocity
        >>> sampler = FlowSampler(MLPVelocity(2), FlowSDE(0.7), event_shape=(2,), num_steps=4)
        >>> x, transitions = sampler.sample(batch_size=3, generator=torch.Generator().manual_seed(0))
        >>> x.shape, transitions.batch_size
        (torch.Size([3, 2]), torch.Size([3, 4]))
        >>> torch.allclose(sampler.log_prob(transitions), transitions["log_prob"], atol=1e-5)
        True
    """

    def __init__(
        self,
        velocity_net: nn.Module,
        kernel: TransitionKernel,
        *,
        event_shape: Sequence[int],
        num_steps: int = 10,
        solver: TransitionKernel | None = None,
        stochastic_steps: Sequence[int] | None = None,
        grid: str | Tensor = "uniform",
        shift: float = 3.0,
        reduction: str = "sum",
    ) -> None:
        super().__init__()
        self.velocity_net = velocity_net
        self.kernel = kernel
        self.solver = solver if solver is not None else EulerODE()
        if not self.kernel.stochastic:
            raise ValueError(f"kernel must be stochastic; {type(kernel).__name__} is deterministic (use solver=).")
        if self.solver.stochastic:
            raise ValueError(f"solver must be deterministic; {type(self.solver).__name__} is stochastic.")
        times = grid if isinstance(grid, Tensor) else time_grid(num_steps, grid, shift)
        if times.ndim != 1 or times.numel() != num_steps + 1 or (times[1:] >= times[:-1]).any():
            raise ValueError(f"the time grid must be {num_steps + 1} strictly decreasing times, got {times}.")
        self.register_buffer("times", times.float())
        steps = range(num_steps) if stochastic_steps is None else sorted(set(stochastic_steps))
        if any(not 0 <= k < num_steps for k in steps):
            raise ValueError(f"stochastic_steps must lie in [0, {num_steps}), got {list(steps)}.")
        self.stochastic_steps = list(steps)
        self.event_shape = tuple(event_shape)
        self.num_steps = num_steps
        self.reduction = reduction

    def step_moments(
        self, x: Tensor, t: Tensor, t_next: Tensor, cond=None, *, stochastic: bool = True
    ) -> tuple[Tensor, Tensor]:
        """Mean and std of one step from ``x`` at ``t`` to ``t_next`` (batch ``[N]``)."""
        kernel = self.kernel if stochastic else self.solver
        return kernel.moments(x, t, t_next, self.velocity_net(x, t, cond), cond)

    @torch.no_grad()
    def sample(
        self,
        cond=None,
        *,
        batch_size: int | None = None,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        step_noise: Sequence[Tensor] | None = None,
    ) -> tuple[Tensor, TensorDict]:
        """Samples ``[B, *event]`` and records its stochastic transitions.

        Args:
            cond: ``[B, ...]`` tensor or TensorDict of batch ``[B]`` (or None).
            batch_size: B when there is no condition.
            noise: the initial noise ``[B, *event]`` (default: drawn from ``generator``).
            generator: makes the whole trajectory deterministic.
            step_noise: the standard-normal noise of each stochastic step, in order
                (default: drawn from ``generator``); replays a given path.

        Returns:
            ``(x_final, transitions)`` with transitions of batch ``[B, n_stochastic]``.
        """
        size = condition_batch_size(cond, batch_size)
        device = self.times.device
        shape = (size, *self.event_shape)
        x = noise if noise is not None else torch.randn(shape, generator=generator, device=device)
        if tuple(x.shape) != shape:
            raise ValueError(f"noise has shape {tuple(x.shape)}, expected {shape}.")
        records = []
        stochastic = set(self.stochastic_steps)
        if step_noise is not None and len(step_noise) != len(self.stochastic_steps):
            raise ValueError(
                f"step_noise has {len(step_noise)} entries for {len(self.stochastic_steps)} stochastic steps."
            )
        for k in range(self.num_steps):
            t = self.times[k].expand(size)
            t_next = self.times[k + 1].expand(size)
            mean, std = self.step_moments(x, t, t_next, cond, stochastic=k in stochastic)
            if k not in stochastic:
                x = mean
                continue
            if (std <= 0).any():
                raise ValueError(
                    f"step {k} (t={self.times[k]:.4f} -> {self.times[k + 1]:.4f}) has a zero std under "
                    f"{type(self.kernel).__name__}; leave it out of stochastic_steps."
                )
            eps = (step_noise[len(records)] if step_noise is not None
                   else torch.randn(mean.shape, generator=generator, device=device))
            x_next = mean + std * eps
            step = {"x": x, "x_next": x_next, "t": t, "t_next": t_next,
                    "step": torch.full((size,), k, dtype=torch.long, device=device),
                    "log_prob": gaussian_log_prob(x_next, mean, std, len(self.event_shape), self.reduction)}
            if cond is not None:
                step["cond"] = cond
            records.append(TensorDict(step, batch_size=[size]))
            x = x_next
        if not records:
            return x, TensorDict(batch_size=[size, 0])
        return x, torch.stack(records, dim=1)

    def transition_moments(self, transitions: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Mean and std of the recorded steps under the current parameters, ``[*batch, *event]``."""
        flat = transitions.reshape(-1)
        mean, std = self.step_moments(flat["x"], flat["t"], flat["t_next"], flat.get("cond", None))
        std = std.expand_as(mean)
        return mean.reshape(*transitions.batch_size, *self.event_shape), std.reshape(
            *transitions.batch_size, *self.event_shape
        )

    def log_prob(self, transitions: TensorDictBase, *, reduction: str | None = None) -> Tensor:
        """Log-density of each recorded transition under the current parameters, ``[*batch]``."""
        mean, std = self.transition_moments(transitions)
        return gaussian_log_prob(
            transitions["x_next"], mean, std, len(self.event_shape), reduction or self.reduction
        )

@torch.no_grad()
def sample_independent_groups(
    policy: nn.Module,
    cond=None,
    *,
    group_size: int,
    reward_fn: Callable[[Tensor], Tensor],
    num_groups: int | None = None,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Samples K independent trajectories per context into the trajectory-group layout.

    Works with any policy whose ``sample(cond, batch_size=, generator=)`` returns
    ``(outcome [B, *event], transitions [B, n])`` and that has ``event_shape``.

    Args:
        policy: e.g. a :class:`FlowSampler`.
        cond: ``[G, ...]`` contexts, a tensor or a TensorDict (or None with ``num_groups``).
        group_size: K.
        reward_fn: final samples ``[G, K, *event]`` -> rewards ``[G, K]``.
        num_groups: G when there is no condition.
        generator: for reproducible sampling.

    Returns:
        TensorDict of batch ``[G]`` (see :mod:`torchrl_tmpo.data`) with the final
        samples at ``("trajectories", "sample")``.

    Examples:
        >>> from torchrl_tmpo.modules import FlowSDE, MLPVelocity
        >>> sampler = FlowSampler(MLPVelocity(2, hidden=8), FlowSDE(0.7), event_shape=(2,), num_steps=3)
        >>> td = sample_independent_groups(sampler, group_size=4, reward_fn=lambda x: x[..., 0], num_groups=2)
        >>> td["trajectories", "sample"].shape, td["transitions"].batch_size
        (torch.Size([2, 4, 2]), torch.Size([2, 12]))
    """
    num_groups = condition_batch_size(cond, num_groups)
    repeated = None
    if cond is not None:
        repeated = cond.unsqueeze(1).expand(num_groups, group_size, *cond.shape[1:])
        repeated = repeated.reshape(num_groups * group_size, *cond.shape[1:])
    outcome, transitions = policy.sample(repeated, batch_size=num_groups * group_size, generator=generator)
    outcome = outcome.reshape(num_groups, group_size, *policy.event_shape)
    transitions = transitions.reshape(num_groups, group_size, -1)
    td = independent_groups(transitions, reward_fn(outcome))
    td.set(("trajectories", "sample"), outcome)
    return td
