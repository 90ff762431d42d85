"""FlowSampler: runs a time grid from noise to data, one :meth:`FlowSampler.step` at a time, and
records the stochastic transitions."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import Tensor, nn

from torchrl_tmpo.checks import check_choice, check_integer
from torchrl_tmpo.data.keys import LOG_PROB_REDUCTION_CODES, TransitionKeys, record_log_prob, replace_keys
from torchrl_tmpo.data.shared_step_grouping import memoized_step_grouping
from torchrl_tmpo.modules.transition_kernels import EulerODE, TransitionKernel, gaussian_log_prob

__all__ = [
    "FlowSampler",
    "MomentGuard",
    "check_step_moments",
    "condition_batch_size",
    "format_time",
    "repeat_rows",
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


class MomentGuard:
    """Checks the moments of many steps with one host sync: verdicts stay on the device until :meth:`check`.

    ``bool(tensor)`` on an accelerator waits for every queued kernel, so a check per step
    would stall the sampler once per step. :meth:`observe` only queues the verdict of a step
    (a device tensor holding a failure code and the first bad value); :meth:`check` reads all
    verdicts at once and raises for the first step observed to fail, with the same message an
    immediate check gives (:func:`check_step_moments`). :class:`FlowSampler` keeps one guard per
    ``sample()`` and the tree collector one per tree.

    A NaN std passes a bare ``std <= 0`` test (every comparison with NaN is false), so
    finiteness is checked first.

    Examples:
        >>> guard = MomentGuard()
        >>> guard.observe(0, torch.tensor(1.0), torch.tensor(0.5), torch.zeros(3, 2), torch.ones(()), "FlowSDE")
        >>> guard.observe(1, torch.tensor(0.5), torch.tensor(0.0), torch.full((3, 2), float("nan")), None, "EulerODE")
        >>> guard.check()
        Traceback (most recent call last):
        ...
        ValueError: step 1 (t=0.5 -> 0) has a non-finite mean (nan) under EulerODE (dtype torch.float32); ...
    """

    # Failure codes, in the order an immediate check tests them.
    _NON_FINITE_STD, _ZERO_STD, _NON_FINITE_MEAN = 1, 2, 3

    def __init__(self) -> None:
        self._verdicts: list[Tensor] = []
        self._observed: list[tuple] = []

    def observe(
        self, step: int, t: Tensor | float, t_next: Tensor | float, mean: Tensor, std: Tensor | None, kernel_name: str
    ) -> None:
        """Queues the verdict on one step's moments (device work only, no host sync).

        Args:
            step: index of the step in the grid (for the message).
            t, t_next: times of the step (0-dim tensors or floats; formatted only on failure).
            mean: the step's mean.
            std: the step's std, or None for a deterministic step (only the mean is checked).
            kernel_name: the kernel that produced the moments (for the message).
        """
        bad_mean = ~torch.isfinite(mean)
        code = torch.where(bad_mean.any(), self._NON_FINITE_MEAN, 0)
        value = _first_flagged(mean, bad_mean)
        if std is not None:
            bad_std = ~torch.isfinite(std)
            any_bad_std = bad_std.any()
            code = torch.where(any_bad_std, self._NON_FINITE_STD, torch.where((std <= 0).any(), self._ZERO_STD, code))
            value = torch.where(any_bad_std, _first_flagged(std, bad_std), value)
        self._verdicts.append(torch.stack([code.to(torch.float32), value]))
        self._observed.append((step, t, t_next, kernel_name, mean.dtype, None if std is None else std.dtype))

    def check(self) -> None:
        """Reads every queued verdict (one host sync) and forgets them.

        Raises:
            ValueError: for the first observed step whose mean is not finite, or whose std is not
                finite or not > 0; the message gives the step, its times and the kernel.
        """
        verdicts, observed = self._verdicts, self._observed
        self._verdicts, self._observed = [], []
        if not verdicts:
            return
        for (code, value), (step, t, t_next, kernel_name, mean_dtype, std_dtype) in zip(
            torch.stack(verdicts).tolist(), observed
        ):
            if code == 0:
                continue
            where = f"step {step} (t={format_time(t)} -> {format_time(t_next)})"
            if code == self._NON_FINITE_STD:
                raise ValueError(
                    f"{where} has a non-finite std ({value!r}) under {kernel_name}: the kernel's "
                    f"moments lost precision in {std_dtype} (e.g. alpha_bar(t) rounds to 1 near t = 0); "
                    "leave the step out of stochastic_steps, use a coarser grid, or sample in float64 (.double())."
                )
            if code == self._ZERO_STD:
                raise ValueError(f"{where} has a zero std under {kernel_name}; leave it out of stochastic_steps.")
            raise ValueError(
                f"{where} has a non-finite mean ({value!r}) under {kernel_name} "
                f"(dtype {mean_dtype}); check the network output and the kernel's schedule at these times."
            )


def _first_flagged(values: Tensor, flags: Tensor) -> Tensor:
    """The first element of ``values`` where ``flags`` is true (element 0 if none), a 0-dim float32
    tensor, found on the device: argmax returns the first maximal index."""
    flat = values.reshape(-1)
    index = flags.reshape(-1).to(torch.int32).argmax().reshape(1)
    return flat.index_select(0, index).reshape(()).to(torch.float32)


def check_step_moments(
    step: int, t: Tensor, t_next: Tensor, mean: Tensor, std: Tensor | None, kernel_name: str
) -> None:
    """Raises ``ValueError`` if a step's mean is not finite, or its std (when given) is not finite and > 0.

    The immediate form of :class:`MomentGuard` (one host sync per call).

    Args:
        step: index of the step in the grid (for the message).
        t, t_next: 0-dim times of the step (for the message).
        mean: the step's mean.
        std: the step's std, or None for a deterministic step (only the mean is checked).
        kernel_name: the kernel that produced the moments (for the message).

    Examples:
        >>> check_step_moments(3, torch.tensor(0.25), torch.tensor(0.0), torch.zeros(2), torch.zeros(()), "DDIM")
        Traceback (most recent call last):
        ...
        ValueError: step 3 (t=0.25 -> 0) has a zero std under DDIM; leave it out of stochastic_steps.
    """
    guard = MomentGuard()
    guard.observe(step, t, t_next, mean, std, kernel_name)
    guard.check()


def repeat_rows(value, repeats: int):
    """Repeats each row ``repeats`` times in place (``[a, b] -> [a, a, b, b]``); tensors or TensorDicts.

    Examples:
        >>> repeat_rows(torch.tensor([1, 2]), 2)
        tensor([1, 1, 2, 2])
    """
    if repeats == 1:
        return value
    if isinstance(value, TensorDictBase):
        index = torch.arange(value.batch_size[0], device=value.device).repeat_interleave(repeats)
        return value[index]
    return value.repeat_interleave(repeats, dim=0)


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
    num_steps = check_integer("num_steps", num_steps, minimum=1)
    grid = torch.linspace(1.0, 0.0, num_steps + 1)
    if check_choice("grid", kind, ("uniform", "shifted")) == "uniform":
        return grid
    return shift * grid / (1 + (shift - 1) * grid)


class FlowSampler(nn.Module):
    """A stochastic flow/diffusion policy: velocity network + transition kernels + time grid.

    ``sample`` integrates from Gaussian noise at ``t = 1`` to a sample at ``t = 0`` by calling
    :meth:`step` once per grid step; the steps listed in ``stochastic_steps`` use ``kernel`` (a
    Gaussian transition whose log-density is recorded), the others use ``solver``
    (deterministic). :meth:`step` is the one sampler step, shared with
    :class:`~torchrl_tmpo.collectors.TreeCollector` (which branches a step into several
    children). ``log_prob`` recomputes the recorded transitions' log-densities under the
    current parameters: on-policy it equals the recorded ``log_prob``. It builds no groups:
    :class:`~torchrl_tmpo.collectors.IndependentGroupCollector` does.

    Recorded transitions (batch ``[B, number of stochastic steps]``), under ``keys``
    (:class:`~torchrl_tmpo.data.TransitionKeys`; defaults shown)::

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

    Per-step cost: the time a step shares across its batch is passed to the velocity network
    as an expanded view (nets embed one row), and as Python floats to kernels with
    ``scalar_times`` (coefficients computed once on the host); the non-finite / zero-std
    checks of all steps are read back once per ``sample()`` (:class:`MomentGuard`).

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
        keys: where transitions are recorded and read back (default
            :class:`~torchrl_tmpo.data.TransitionKeys`); :meth:`set_keys` renames some.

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
        >>> torch.equal(sampler.log_prob(transitions), transitions["log_prob"])  # on-policy: bit for bit
        True
        >>> transitions["log_prob_reduction"][0].tolist()  # LOG_PROB_REDUCTION_CODES["sum"]
        [0, 0, 0, 0]
        >>> x64, transitions64 = sampler.double().sample(batch_size=3)
        >>> x64.dtype, transitions64["log_prob"].dtype
        (torch.float64, torch.float64)
        >>> _, renamed = sampler.set_keys(log_prob="sample_log_prob").sample(batch_size=2)
        >>> "sample_log_prob" in renamed.keys(), renamed["sample_log_prob"].shape
        (True, torch.Size([2, 4]))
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
        keys: TransitionKeys | None = None,
    ) -> None:
        super().__init__()
        self.velocity_net = velocity_net
        self.kernel = kernel
        self.solver = solver if solver is not None else EulerODE()
        if not self.kernel.stochastic:
            raise ValueError(f"kernel must be stochastic; {type(kernel).__name__} is deterministic (use solver=).")
        if self.solver.stochastic:
            raise ValueError(f"solver must be deterministic; {type(self.solver).__name__} is stochastic.")
        num_steps = check_integer("num_steps", num_steps, minimum=1)
        reduction = check_choice("reduction", reduction, tuple(LOG_PROB_REDUCTION_CODES))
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
            steps = [check_integer(f"stochastic_steps[{i}]", k) for i, k in enumerate(stochastic_steps)]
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
        self.keys = keys if keys is not None else TransitionKeys()
        self._grid_cache: tuple[tuple, list[float]] | None = None

    def set_keys(self, **renamed: NestedKey) -> FlowSampler:
        """Renames recorded (and rescored) transition entries; returns ``self``.

        Args:
            **renamed: fields of :class:`~torchrl_tmpo.data.TransitionKeys` and their new keys,
                e.g. ``log_prob="sample_log_prob"``.

        Raises:
            ValueError: on a name that is not a field of ``TransitionKeys``.
        """
        self.keys = replace_keys(self.keys, **renamed)
        return self

    def _grid_values(self) -> list[float]:
        """The grid as Python floats (the buffer's values, exactly), read once per version of the buffer.

        The cache is keyed on the buffer's storage, in-place version, dtype and device, so
        ``.double()``, ``.to()``, ``load_state_dict`` and in-place edits all refresh it.
        """
        times = self.times
        key = (times.data_ptr(), times._version, times.dtype, times.device)
        if self._grid_cache is None or self._grid_cache[0] != key:
            self._grid_cache = (key, times.tolist())
        return self._grid_cache[1]

    def step_moments(
        self, x: Tensor, t: Tensor, t_next: Tensor, cond=None, *, stochastic: bool = True
    ) -> tuple[Tensor, Tensor]:
        """Mean and std of one step from ``x`` at ``t`` to ``t_next`` (batch ``[N]``, times ``[N]``)."""
        kernel = self.kernel if stochastic else self.solver
        return kernel.moments(x, t, t_next, self.velocity_net(x, t, cond), cond)

    def _shared_time_moments(
        self,
        kernel: TransitionKernel,
        x: Tensor,
        t: Tensor,
        t_next: Tensor,
        scalar_times: tuple[float, float] | None,
        cond=None,
    ) -> tuple[Tensor, Tensor]:
        """Mean and std of a step whose times (0-dim ``t``, ``t_next``) every row of ``x`` shares.

        The one evaluation of a step: :meth:`step` samples with it and :meth:`log_prob` /
        :meth:`transition_moments` rescore each recorded step with it, on the same rows in the
        same order, so that the recorded and recomputed log-densities are equal bit for bit.
        ``scalar_times`` holds the same times as Python floats, for a kernel with
        ``scalar_times`` (its coefficients are then computed on the host).
        """
        rows = x.shape[0]
        # An expanded view, not a copy: velocity nets see that the time is shared and embed one row.
        output = self.velocity_net(x, t.expand(rows), cond)
        if scalar_times is not None:
            return kernel.moments(x, scalar_times[0], scalar_times[1], output, cond)
        return kernel.moments(x, t.expand(rows), t_next.expand(rows), output, cond)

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
    def step(
        self,
        x: Tensor,
        k: int,
        cond=None,
        *,
        num_children: int = 1,
        stochastic: bool | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        guard: MomentGuard | None = None,
    ) -> tuple[Tensor, TensorDict | None]:
        """One step of the grid, from ``x`` at ``times[k]`` to ``times[k + 1]``.

        A stochastic step evaluates the model once per row and samples ``num_children``
        children per row (independent noise each; the tree collector's branching); a
        deterministic step takes the solver's mean and records nothing.

        Args:
            x: ``[N, *event]`` states at ``times[k]``.
            k: index of the step in the grid, in ``[0, num_steps)``.
            cond: ``[N, ...]`` condition (tensor or TensorDict) or None.
            num_children: children per row at a stochastic step (1 at a deterministic step).
            stochastic: use ``kernel`` (True) or ``solver`` (False); default: whether ``k`` is in
                ``stochastic_steps``.
            generator: for the children's noise (when ``noise`` is not given).
            noise: the standard-normal noise ``[N * num_children, *event]`` (children of row i at
                rows ``i * num_children ...``), in the sampler's dtype and on its device.
            guard: collects the moment checks to raise later (:meth:`MomentGuard.check`); without
                one the step checks, and syncs, at once.

        Returns:
            ``(x_next [N * num_children, *event], record)``: the transitions of batch
            ``[N * num_children]`` (schema in the class docstring, under ``keys``), or None for
            a deterministic step.

        Raises:
            ValueError: on a bad ``k`` or ``num_children``, noise of the wrong shape, or (without
                ``guard``) non-finite moments or a zero std.
            TypeError: if ``noise`` has another dtype or device than ``times``.

        Examples:
            >>> from torchrl_tmpo.modules import FlowSDE, MLPVelocity
            >>> sampler = FlowSampler(MLPVelocity(2, hidden=8), FlowSDE(0.7), event_shape=(2,), num_steps=4)
            >>> children, record = sampler.step(torch.zeros(3, 2), 1, num_children=2)
            >>> children.shape, record.batch_size, record["step"].tolist()
            (torch.Size([6, 2]), torch.Size([6]), [1, 1, 1, 1, 1, 1])
            >>> mean, none = sampler.step(torch.zeros(3, 2), 1, stochastic=False)
            >>> mean.shape, none
            (torch.Size([3, 2]), None)
        """
        k = check_integer("k", k)
        if not 0 <= k < self.num_steps:
            raise ValueError(f"k must lie in [0, {self.num_steps}), got {k}.")
        num_children = check_integer("num_children", num_children, minimum=1)
        if stochastic is None:
            stochastic = k in self.stochastic_steps
        if not stochastic and (num_children != 1 or noise is not None):
            raise ValueError(
                f"step {k} is deterministic: it takes no noise and has one child per row, got "
                f"num_children={num_children}{' and noise' if noise is not None else ''}."
            )
        kernel = self.kernel if stochastic else self.solver
        rows = x.shape[0]
        t, t_next = self.times[k], self.times[k + 1]
        grid = self._grid_values() if kernel.scalar_times else None
        scalar_times = (grid[k], grid[k + 1]) if kernel.scalar_times else None
        mean, std = self._shared_time_moments(kernel, x, t, t_next, scalar_times, cond)
        checks = guard if guard is not None else MomentGuard()
        checks.observe(k, t, t_next, mean, std if stochastic else None, type(kernel).__name__)
        if not stochastic:
            if guard is None:
                checks.check()
            return mean, None
        children = rows * num_children
        shape = (children, *self.event_shape)
        if noise is None:
            noise = torch.randn(shape, generator=generator, dtype=self.times.dtype, device=self.times.device)
        else:
            self._check_given_noise("noise", noise, shape)
        if num_children > 1:
            std = repeat_rows(std.expand_as(mean), num_children) if std.ndim else std
            mean = repeat_rows(mean, num_children)
        x_next = mean + std * noise
        keys = self.keys
        record = TensorDict(batch_size=[children])
        record.set(keys.x, repeat_rows(x, num_children))
        record.set(keys.x_next, x_next)
        record.set(keys.t, t.expand(children))
        record.set(keys.t_next, t_next.expand(children))
        record.set(keys.step, torch.full((children,), k, dtype=torch.long, device=x.device))
        if cond is not None:
            record.set(keys.cond, repeat_rows(cond, num_children))
        log_prob = gaussian_log_prob(x_next, mean, std, len(self.event_shape), self.reduction)
        record_log_prob(record, log_prob, self.reduction, keys)
        if guard is None:
            checks.check()
        return x_next, record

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
        """Samples ``[B, *event]`` and records its stochastic transitions (one :meth:`step` per grid step).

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
                zero std (the message gives the first such step and its times; checked once,
                after the last step), or on a shape mismatch.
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
        guard = MomentGuard()
        for k in range(self.num_steps):
            is_stochastic = k in stochastic
            given = step_noise[len(records)] if is_stochastic and step_noise is not None else None
            x, record = self.step(x, k, cond, stochastic=is_stochastic, generator=generator, noise=given, guard=guard)
            if record is not None:
                records.append(record)
        guard.check()
        if not records:
            return x, TensorDict(batch_size=[size, 0])
        return x, torch.stack(records, dim=1)

    def _rescored_steps(self, transitions: TensorDictBase) -> tuple[Tensor | None, list[tuple[Tensor, Tensor, Tensor]]]:
        """The recorded transitions' moments, evaluated one recorded step at a time, as sampling did.

        A BLAS may round a row of a matrix product differently for another number of rows (MKL
        rounds the rows of a 6-row product apart from the same rows of a 640-row one), a
        transcendental function differently in its vectorized body and in its scalar tail, and
        FlowSDE's shared-time coefficients (computed on the host in float64) apart from its
        per-row tensor ones. Evaluating all ``[B * n]`` transitions in one call with per-row
        times, as this method once did, therefore differed from sampling (``n`` calls of ``B``
        rows at a shared time) in the last bits. The rows are grouped by their recorded ``step``
        instead, and each group whose times are shared (as :meth:`step` records them) goes
        through :meth:`_shared_time_moments`, the function sampling used, on its rows in their
        recorded order: for the rows of one sampler step these are the rows sampling evaluated.

        Reads one summary of the steps and times back to the host (one sync). Rows without a
        ``step`` entry, with a step outside ``[0, num_steps)`` or with times that differ within
        their step are evaluated together with per-row times.

        Returns:
            ``(order, groups)``: ``groups`` holds ``(x_next, mean, std)`` of each group, its rows
            the flat rows ``order[start:end]`` of consecutive groups (``order`` None: one group of
            all rows, in order); ``std`` as the kernel returned it (broadcastable to ``mean``).
        """
        keys, rows = self.keys, transitions.batch_size.numel()
        # The entries read, each flattened to [rows, ...] (not the whole TensorDict: a loss forward scores a batch
        # twice, and reshaping every entry of it, the cached ones included, costs more than the few read here).
        x, x_next, t, t_next = (_flat_rows(transitions.get(key), transitions.batch_dims)
                                for key in (keys.x, keys.x_next, keys.t, keys.t_next))
        cond = _flat_rows(transitions.get(keys.cond, None), transitions.batch_dims)
        step = _flat_rows(transitions.get(keys.step, None), transitions.batch_dims)
        if step is None or rows == 0:
            mean, std = self.step_moments(x, t, t_next, cond)
            return None, [(x_next, mean, std)]
        order, step_groups = memoized_step_grouping(
            (x, x_next, t, t_next, step, cond), lambda: self._group_steps(x, x_next, t, t_next, step, cond),
            self.num_steps,
        )
        groups = []
        for k, times, sub_x, sub_next, sub_t, sub_t_next, sub_cond in step_groups:
            if times is not None:  # a step of this grid whose rows share their times
                scalar_times = times[2] if self.kernel.scalar_times else None
                mean, std = self._shared_time_moments(self.kernel, sub_x, times[0], times[1], scalar_times, sub_cond)
            else:
                mean, std = self.step_moments(sub_x, sub_t, sub_t_next, sub_cond)
            groups.append((sub_next, mean, std))
        return order, groups

    def _group_steps(self, x: Tensor, x_next: Tensor, t: Tensor, t_next: Tensor, step: Tensor, cond) -> tuple:
        """The rows of :meth:`_rescored_steps` grouped by recorded step: ``(order, groups)``, each group
        ``(k, times, x, x_next, t, t_next, cond)`` with ``times`` the shared times (0-dim tensors and
        Python floats) when the group is a step of this grid whose rows share them, else None.

        Depends on the transitions only (not on the network): the scorings of the same transitions
        inside :func:`~torchrl_tmpo.data.shared_step_grouping.shared_step_grouping` share it.
        """
        rows = x.shape[0]
        num_buckets = self.num_steps + 1  # the last: rows whose step is not one of this grid
        step = step.reshape(-1).long()
        bucket = torch.where((step >= 0) & (step < self.num_steps), step, self.num_steps)
        times = torch.stack([t.reshape(-1), t_next.reshape(-1)]).to(torch.float64)
        index = bucket.expand(2, rows)
        lowest = times.new_full((2, num_buckets), math.inf).scatter_reduce(1, index, times, "amin")
        highest = times.new_full((2, num_buckets), -math.inf).scatter_reduce(1, index, times, "amax")
        counts = torch.bincount(bucket, minlength=num_buckets).to(torch.float64)
        summary = torch.cat([counts[None], lowest, highest]).tolist()  # the one host sync
        present = [k for k in range(num_buckets) if summary[0][k] > 0]
        order = None if len(present) == 1 else torch.argsort(bucket, stable=True)
        groups, start = [], 0
        for k in present:
            count = int(summary[0][k])
            lo_t, lo_next, hi_t, hi_next = (summary[row][k] for row in (1, 2, 3, 4))
            if order is None:
                sub_x, sub_next, sub_t, sub_t_next, sub_cond = x, x_next, t, t_next, cond
            else:
                picked = order[start : start + count]
                sub_x, sub_next, sub_t, sub_t_next = (value.index_select(0, picked) for value in (x, x_next, t, t_next))
                sub_cond = None if cond is None else cond[picked]
            start += count
            shared = None
            if k < self.num_steps and lo_t == hi_t and lo_next == hi_next:
                shared = (sub_t.new_full((), lo_t), sub_t_next.new_full((), lo_next), (lo_t, lo_next))
                sub_x = sub_x.contiguous()
            groups.append((k, shared, sub_x, sub_next, sub_t, sub_t_next, sub_cond))
        return order, groups

    def _unsort(self, order: Tensor | None, pieces: list[Tensor]) -> Tensor:
        """The groups' values back in the flat row order (differentiable)."""
        if order is None:
            return pieces[0]
        values = torch.cat(pieces)
        return values.new_empty(values.shape).index_copy(0, order, values)

    def transition_moments(self, transitions: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Mean and std of the recorded steps under the current parameters, ``[*batch, *event]``.

        Evaluated one recorded step at a time, as sampling did (see :meth:`_rescored_steps`).
        """
        order, groups = self._rescored_steps(transitions)
        mean = self._unsort(order, [group_mean for _, group_mean, _ in groups])
        std = self._unsort(order, [group_std.expand_as(group_mean) for _, group_mean, group_std in groups])
        shape = (*transitions.batch_size, *self.event_shape)
        return mean.reshape(shape), std.reshape(shape)

    def log_prob(self, transitions: TensorDictBase, *, reduction: str | None = None) -> Tensor:
        """Log-density of each recorded transition under the current parameters, ``[*batch]``.

        Rescores one recorded step at a time with the function sampling used (see
        :meth:`_rescored_steps`). On-policy it equals the recorded ``log_prob`` bit for bit on
        CPU, in float32 and float64, whenever the rows of each step are the rows one
        ``sample()`` drew, in their order: the transitions as :meth:`sample`,
        :class:`~torchrl_tmpo.modules.ActionChunkPolicy` and
        :class:`~torchrl_tmpo.collectors.IndependentGroupCollector` emit them, any reshape or
        transpose of them, or any interleaving of the steps that keeps each step's rows in
        order. The on-policy importance ratio is then exactly 1.

        Rows scored in other batches (a loss's ``micro_batch`` chunks or ``used`` subset, a
        :class:`~torchrl_tmpo.collectors.TreeCollector`'s children, which share their parent's
        network call) run the network on another number of rows and agree only to rounding: in
        float64 to about 1e-13 (the ratio moves by less than 1e-12), in float32 by up to about
        6e-6 with FlowSDE / FlowNoise and 3e-4 with DDIM (whose ``x0`` divides by
        ``sqrt(alpha_bar(1))``, about 6.6e-3), measured on the shipped networks at random
        initialization; ``tests/test_flow_policies.py`` checks these bounds.
        """
        reduction = reduction or self.reduction
        order, groups = self._rescored_steps(transitions)
        event_ndim = len(self.event_shape)
        pieces = [gaussian_log_prob(x_next, mean, std, event_ndim, reduction) for x_next, mean, std in groups]
        return self._unsort(order, pieces).reshape(transitions.batch_size)


def _flat_rows(value, batch_dims: int):
    """``value`` (a tensor or a TensorDict of batch ``[*batch]``, or None) as ``[rows, ...]``, as ``reshape(-1)``
    of the TensorDict that holds it gives it."""
    if value is None:
        return None
    shape = value.batch_size if isinstance(value, TensorDictBase) else value.shape
    return value.reshape(-1, *shape[batch_dims:])
