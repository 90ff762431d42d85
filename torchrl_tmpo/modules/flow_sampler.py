"""FlowSampler: runs a time grid from noise to data and records the stochastic transitions."""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from torchrl_tmpo.data.trajectory_groups import LOG_PROB_REDUCTION_CODES, independent_groups
from torchrl_tmpo.modules.transition_kernels import EulerODE, TransitionKernel, gaussian_log_prob

__all__ = [
    "FlowSampler",
    "GroupSampling",
    "check_step_moments",
    "checked_integer",
    "condition_batch_size",
    "format_time",
    "sample_independent_groups",
    "time_grid",
]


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


def checked_integer(name: str, value, minimum: int | None = None) -> int:
    """``value`` as an ``int`` if it is an integer (not a bool) ``>= minimum``; raises otherwise.

    Raises:
        TypeError: if ``value`` is not an integer (floats such as ``2.0`` and bools are refused).
        ValueError: if ``value < minimum``.

    Examples:
        >>> checked_integer("num_steps", 4, minimum=1)
        4
        >>> checked_integer("num_steps", 2.5)
        Traceback (most recent call last):
        ...
        TypeError: num_steps must be an integer, got 2.5 (float).
    """
    # bool is an Integral subclass, but True as a count or an index is almost always a bug.
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r} ({type(value).__name__}).")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}.")
    return int(value)


def format_time(value: Tensor | float) -> str:
    """A time with enough digits to tell neighbouring grid points apart.

    9 significant digits identify any float32, 17 any float64 (``.4f`` would print
    ``1e-7`` and ``1e-8`` both as ``0.0000``).

    Examples:
        >>> format_time(torch.tensor([1e-7])[0]), format_time(torch.tensor(1e-8, dtype=torch.float64))
        ('1.00000001e-07', '1e-08')
    """
    digits = 17 if isinstance(value, Tensor) and value.dtype == torch.float64 else 9
    return f"{float(value):.{digits}g}"


def check_step_moments(
    step: int, t: Tensor, t_next: Tensor, mean: Tensor, std: Tensor | None, kernel_name: str
) -> None:
    """Raises ``ValueError`` if a step's mean is not finite, or its std (when given) is not finite and > 0.

    A NaN std passes a bare ``std <= 0`` test (every comparison with NaN is false), so
    finiteness is checked first. Used by :class:`FlowSampler` and the tree collector.

    Args:
        step: index of the step in the grid (for the message).
        t, t_next: 0-dim times of the step (for the message).
        mean: the step's mean.
        std: the step's std, or None for a deterministic step (only the mean is checked).
        kernel_name: the kernel that produced the moments (for the message).
    """
    where = f"step {step} (t={format_time(t)} -> {format_time(t_next)})"
    if std is not None:
        if not torch.isfinite(std).all():
            raise ValueError(
                f"{where} has a non-finite std ({_bad_value(std)}) under {kernel_name}: the kernel's "
                f"moments lost precision in {std.dtype} (e.g. alpha_bar(t) rounds to 1 near t = 0); "
                "leave the step out of stochastic_steps, use a coarser grid, or sample in float64 (.double())."
            )
        if (std <= 0).any():
            raise ValueError(
                f"{where} has a zero std under {kernel_name}; leave it out of stochastic_steps."
            )
    if not torch.isfinite(mean).all():
        raise ValueError(
            f"{where} has a non-finite mean ({_bad_value(mean)}) under {kernel_name} "
            f"(dtype {mean.dtype}); check the network output and the kernel's schedule at these times."
        )


def _bad_value(value: Tensor) -> str:
    """The first non-finite element of a tensor, for error messages."""
    return repr(float(value[~torch.isfinite(value)].reshape(-1)[0]))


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
    num_steps = checked_integer("num_steps", num_steps, minimum=1)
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

        "x", "x_next"          [B, n, *event]   state before / after the step
        "t", "t_next"          [B, n]           times of the step
        "step"                 [B, n] long      index of the step in the grid
        "cond"                 [B, n, ...]      the condition (if any), broadcast along n
        "log_prob"             [B, n]           log-density at sampling time (``reduction``)
        "log_prob_reduction"   [B, n] int8      code of that reduction
                                                (:data:`~torchrl_tmpo.data.LOG_PROB_REDUCTION_CODES`)

    The time grid is stored as a float32 buffer ``times`` (a float64 grid is cast, and
    must stay strictly decreasing after the cast); noise is drawn, and transitions are
    recorded, in that buffer's dtype and on its device, so ``sampler.double()`` samples
    and scores entirely in float64.

    Args:
        velocity_net: ``(x [N, *event], t [N], cond [N, ...] | None) -> [N, *event]``
            (a velocity ``noise - x_data`` for flow kernels, epsilon for DDIM).
        kernel: the stochastic :class:`~torchrl_tmpo.modules.TransitionKernel`.
        event_shape: shape of one sample.
        num_steps: S, an integer >= 1.
        solver: the deterministic step (default :class:`EulerODE`).
        stochastic_steps: distinct integer grid indices in ``[0, S)`` that use ``kernel``
            (default: all), in any order; duplicates are refused.
        grid: ``"uniform"`` or ``"shifted"`` (with ``shift``), or an explicit 1-D tensor of
            S + 1 finite, strictly decreasing times.
        reduction: how the recorded ``log_prob`` reduces event dims (``"sum"``: exact, or ``"mean"``).

    Raises:
        TypeError: if ``num_steps`` or a stochastic step is not an integer.
        ValueError: on a bad kernel/solver pair, grid, step index or reduction (the message
            names the argument and the value).

    Examples:
        >>> from torchrl_tmpo.modules import FlowSDE, MLPVelocity
        >>> sampler = FlowSampler(MLPVelocity(2), FlowSDE(0.7), event_shape=(2,), num_steps=4)
        >>> x, transitions = sampler.sample(batch_size=3, generator=torch.Generator().manual_seed(0))
        >>> x.shape, transitions.batch_size
        (torch.Size([3, 2]), torch.Size([3, 4]))
        >>> torch.allclose(sampler.log_prob(transitions), transitions["log_prob"], atol=1e-5)
        True
        >>> transitions["log_prob_reduction"][0].tolist()  # LOG_PROB_REDUCTION_CODES["sum"]
        [0, 0, 0, 0]
        >>> x64, transitions64 = sampler.double().sample(batch_size=3)
        >>> x64.dtype, transitions64["log_prob"].dtype
        (torch.float64, torch.float64)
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
        num_steps = checked_integer("num_steps", num_steps, minimum=1)
        if reduction not in LOG_PROB_REDUCTION_CODES:
            raise ValueError(f"reduction must be one of {sorted(LOG_PROB_REDUCTION_CODES)}, got {reduction!r}.")
        if isinstance(grid, Tensor):
            if not (grid.is_floating_point() or grid.dtype in (torch.int32, torch.int64)):
                raise TypeError(f"grid must be a real tensor of times, got dtype {grid.dtype}.")
            times = grid.detach().float()
        else:
            times = time_grid(num_steps, grid, shift)
        # Checked after the cast to float32: two float64 times closer than float32's spacing
        # become equal, and a zero-length step makes dt = 0 (FlowSDE, DDIM divide by it).
        if times.ndim != 1 or times.numel() != num_steps + 1:
            raise ValueError(
                f"grid must hold num_steps + 1 = {num_steps + 1} times in a 1-D tensor, got shape {tuple(times.shape)}."
            )
        if not torch.isfinite(times).all() or (times[1:] >= times[:-1]).any():
            shown = [format_time(value) for value in times]
            raise ValueError(
                f"grid must be {num_steps + 1} finite, strictly decreasing times after the cast to float32, "
                f"got [{', '.join(shown)}]."
            )
        self.register_buffer("times", times)
        if stochastic_steps is None:
            steps = list(range(num_steps))
        else:
            steps = [checked_integer(f"stochastic_steps[{i}]", k) for i, k in enumerate(stochastic_steps)]
            if len(set(steps)) != len(steps):
                # Deduplicating silently would change how many transitions (and step_noise entries) a sample has.
                raise ValueError(f"stochastic_steps must be distinct, got {steps}.")
            steps = sorted(steps)
        if any(not 0 <= k < num_steps for k in steps):
            raise ValueError(f"stochastic_steps must lie in [0, {num_steps}), got {steps}.")
        self.stochastic_steps = steps
        self.event_shape = tuple(event_shape)
        self.num_steps = num_steps
        self.reduction = reduction

    def step_moments(
        self, x: Tensor, t: Tensor, t_next: Tensor, cond=None, *, stochastic: bool = True
    ) -> tuple[Tensor, Tensor]:
        """Mean and std of one step from ``x`` at ``t`` to ``t_next`` (batch ``[N]``)."""
        kernel = self.kernel if stochastic else self.solver
        return kernel.moments(x, t, t_next, self.velocity_net(x, t, cond), cond)

    def _check_given_noise(self, name: str, value: Tensor, shape: tuple[int, ...]) -> None:
        """Given noise must match the shape, dtype and device the sampler would draw."""
        if tuple(value.shape) != shape:
            raise ValueError(f"{name} has shape {tuple(value.shape)}, expected {shape}.")
        if value.dtype != self.times.dtype or value.device != self.times.device:
            raise TypeError(
                f"{name} has dtype {value.dtype} on {value.device}, but the sampler runs in "
                f"{self.times.dtype} on {self.times.device} (the dtype/device of its times buffer)."
            )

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
            noise: the initial noise ``[B, *event]`` (default: drawn from ``generator``), in the
                sampler's dtype and on its device.
            generator: makes the whole trajectory deterministic.
            step_noise: the standard-normal noise ``[B, *event]`` of each stochastic step, in
                order (default: drawn from ``generator``); replays a given path.

        Returns:
            ``(x_final, transitions)`` with transitions of batch ``[B, n_stochastic]`` (schema in
            the class docstring).

        Raises:
            ValueError: if a step has a non-finite mean, or a stochastic step a non-finite or
                zero std (the message gives the step and its times), or on a shape mismatch.
            TypeError: if ``noise`` / ``step_noise`` have another dtype or device than ``times``.
        """
        size = condition_batch_size(cond, batch_size)
        dtype, device = self.times.dtype, self.times.device
        shape = (size, *self.event_shape)
        if noise is None:
            noise = torch.randn(shape, generator=generator, dtype=dtype, device=device)
        self._check_given_noise("noise", noise, shape)
        if step_noise is not None:
            if len(step_noise) != len(self.stochastic_steps):
                raise ValueError(
                    f"step_noise has {len(step_noise)} entries for {len(self.stochastic_steps)} stochastic steps."
                )
            for index, value in enumerate(step_noise):
                self._check_given_noise(f"step_noise[{index}]", value, shape)
        x = noise
        records = []
        stochastic = set(self.stochastic_steps)
        reduction_code = LOG_PROB_REDUCTION_CODES[self.reduction]
        for k in range(self.num_steps):
            t = self.times[k].expand(size)
            t_next = self.times[k + 1].expand(size)
            is_stochastic = k in stochastic
            mean, std = self.step_moments(x, t, t_next, cond, stochastic=is_stochastic)
            kernel_name = type(self.kernel if is_stochastic else self.solver).__name__
            check_step_moments(k, self.times[k], self.times[k + 1], mean, std if is_stochastic else None,
                               kernel_name)
            if not is_stochastic:
                x = mean
                continue
            eps = (step_noise[len(records)] if step_noise is not None
                   else torch.randn(mean.shape, generator=generator, dtype=dtype, device=device))
            x_next = mean + std * eps
            step = {"x": x, "x_next": x_next, "t": t, "t_next": t_next,
                    "step": torch.full((size,), k, dtype=torch.long, device=device),
                    "log_prob": gaussian_log_prob(x_next, mean, std, len(self.event_shape), self.reduction),
                    "log_prob_reduction": torch.full((size,), reduction_code, dtype=torch.int8, device=device)}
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
