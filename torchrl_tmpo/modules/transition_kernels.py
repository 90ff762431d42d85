"""Gaussian transition kernels of stochastic flow and diffusion samplers.

A kernel turns the network output at ``(x, t)`` into the law of the next state
``x_next ~ N(mean, std^2 I)`` at ``t_next``. Every kernel has one interface::

    mean, std = kernel.moments(x, t, t_next, model_output, cond)
    log_prob  = gaussian_log_prob(x_next, mean, std, event_ndim, reduction)

Times follow the rectified-flow convention: ``x_t = (1 - t) x_data + t noise``,
sampling goes from ``t = 1`` (noise) to ``t = 0`` (data), so ``dt = t_next - t < 0``.
Flow kernels read a velocity ``v = noise - x_data``; :class:`DDIM` reads an
epsilon prediction and a schedule ``alpha_bar(t)``.

Deterministic kernels (:class:`EulerODE`, ``DDIM(eta=0)``) have ``stochastic = False``
and ``std = 0``; samplers record no log-density for their steps.

Times are ``[N]`` tensors. A kernel with ``scalar_times = True`` (:class:`EulerODE`,
:class:`FlowSDE`) also takes Python floats for a time shared by the whole batch: the sampler
then passes its grid points as floats, so the step's coefficients are computed once on the host
instead of once per row on the device, and their checks need no device sync.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable

import torch
from torch import Tensor, nn

from torchrl_tmpo.checks import check_choice, check_number

__all__ = [
    "TransitionKernel",
    "FlowSDE",
    "FlowNoise",
    "DDIM",
    "EulerODE",
    "gaussian_log_prob",
    "vp_alpha_bar",
    "NoiseHead",
    "FLOW_TRANSITION_KERNELS",
    "flow_transition_kernel",
]

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _per_sample(value: Tensor, like: Tensor) -> Tensor:
    """Reshapes a ``[B]`` time to broadcast against ``[B, *event]``."""
    return value.reshape(value.shape + (1,) * (like.ndim - value.ndim))


def gaussian_log_prob(
    x_next: Tensor, mean: Tensor, std: Tensor, event_ndim: int, reduction: str = "sum"
) -> Tensor:
    """Log-density of ``N(mean, std^2)`` at ``x_next``, reduced over the last ``event_ndim`` dims.

    Args:
        x_next: ``[*batch, *event]``.
        mean: same shape.
        std: broadcastable to ``mean``, > 0.
        event_ndim: number of trailing event dimensions.
        reduction: ``"sum"`` (the exact density of the step) or ``"mean"`` (per element).

    Examples:
        >>> gaussian_log_prob(torch.zeros(2, 3), torch.zeros(2, 3), torch.ones(()), 1).shape
        torch.Size([2])
    """
    z = (x_next - mean) / std
    elementwise = -0.5 * z**2 - torch.log(std).expand_as(z) - _HALF_LOG_2PI
    dims = tuple(range(elementwise.ndim - event_ndim, elementwise.ndim))
    if reduction == "sum":
        return elementwise.sum(dims)
    check_choice("reduction", reduction, ("sum", "mean"))
    return elementwise.mean(dims)


def _is_scalar_time(*times) -> bool:
    """True when every time is a Python real (a time shared by the batch), not a tensor."""
    return all(isinstance(time, numbers.Real) for time in times)


class TransitionKernel(nn.Module):
    """Base class: ``moments(x, t, t_next, model_output, cond) -> (mean, std)``.

    ``t`` and ``t_next`` are ``[N]`` tensors; a subclass that sets ``scalar_times = True`` also
    accepts Python floats (one time for the whole batch). ``std`` is a tensor broadcastable to
    ``mean``.
    """

    stochastic: bool = True
    scalar_times: bool = False

    def moments(
        self, x: Tensor, t: Tensor, t_next: Tensor, model_output: Tensor, cond=None
    ) -> tuple[Tensor, Tensor]:
        raise NotImplementedError


class EulerODE(TransitionKernel):
    """The deterministic probability-flow step ``x + v dt`` (std 0).

    Examples:
        >>> mean, std = EulerODE().moments(torch.ones(1, 2), torch.tensor([1.0]), torch.tensor([0.5]), torch.ones(1, 2))
        >>> mean, std
        (tensor([[0.5000, 0.5000]]), tensor(0.))
        >>> EulerODE().moments(torch.ones(1, 2), 1.0, 0.5, torch.ones(1, 2))[0]  # a shared time as a float
        tensor([[0.5000, 0.5000]])
    """

    stochastic = False
    scalar_times = True

    def moments(self, x, t, t_next, model_output, cond=None):
        dt = t_next - t if _is_scalar_time(t, t_next) else _per_sample(t_next - t, x)
        return x + model_output * dt, x.new_zeros(())


class FlowSDE(TransitionKernel):
    """Flow-GRPO's SDE step (algebraically pi_RL's Flow-SDE), noise level ``a``.

    With ``s_t = a * sqrt(t / (1 - t))`` and ``dt = t_next - t < 0``::

        mean = x (1 + s_t^2 dt / (2 t)) + v (1 + s_t^2 (1 - t) / (2 t)) dt
        std  = s_t sqrt(-dt)

    ``s_t`` is singular at ``t = 1``: as in Flow-GRPO, ``1 - t`` in its denominator
    is then replaced by ``1 - t_next`` (the next grid point). As ``a -> 0`` the mean
    tends to the Euler ODE mean ``x + v dt``.

    Memoryless level: at ``a = sqrt(2)`` (``s_t^2 = 2 t / (1 - t)``, :attr:`MEMORYLESS_NOISE_LEVEL`,
    :meth:`memoryless`) the final sample of the reference is independent of its initial noise
    (Adjoint Matching, Domingo-Enrich et al., ICLR 2025). Only then is the KL-regularized optimum over
    paths from a fixed initial-noise distribution the tilted marginal ``p_ref(x) exp(beta R(x)) / Z``;
    at lower levels (Flow-GRPO's 0.7) it tilts each initial noise's completions separately.

    Args:
        noise_level: ``a`` (Flow-GRPO uses 0.7 for SD3).

    Examples:
        >>> FlowSDE.memoryless().noise_level == FlowSDE.MEMORYLESS_NOISE_LEVEL == math.sqrt(2)
        True
        >>> kernel = FlowSDE(noise_level=0.7)
        >>> x, v = torch.zeros(1, 2), torch.ones(1, 2)
        >>> mean, std = kernel.moments(x, torch.tensor([0.5]), torch.tensor([0.4]), v)
        >>> mean.shape, std.shape
        (torch.Size([1, 2]), torch.Size([1, 1]))
        >>> scalar_mean, scalar_std = kernel.moments(x, 0.5, 0.4, v)  # coefficients on the host
        >>> torch.allclose(scalar_mean, mean), torch.allclose(scalar_std, std)
        (True, True)
    """

    scalar_times = True
    MEMORYLESS_NOISE_LEVEL = math.sqrt(2.0)

    def __init__(self, noise_level: float = 0.7) -> None:
        super().__init__()
        self.noise_level = check_number("noise_level", noise_level, minimum=0, strict=True)

    @classmethod
    def memoryless(cls) -> FlowSDE:
        """The memoryless Flow-SDE, ``a = sqrt(2)``: its final sample forgets the initial noise."""
        return cls(cls.MEMORYLESS_NOISE_LEVEL)

    def moments(self, x, t, t_next, model_output, cond=None):
        if _is_scalar_time(t, t_next):
            return self._scalar_moments(x, float(t), float(t_next), model_output)
        if (t_next >= t).any():
            raise ValueError("FlowSDE steps go from noise to data: t_next must be < t.")
        one_minus_t = torch.where(t >= 1.0, 1.0 - t_next, 1.0 - t)
        noise_scale = self.noise_level * torch.sqrt(t / one_minus_t)
        t_, dt, s2 = (_per_sample(value, x) for value in (t, t_next - t, noise_scale**2))
        mean = x * (1 + s2 * dt / (2 * t_)) + model_output * (1 + s2 * (1 - t_) / (2 * t_)) * dt
        return mean, torch.sqrt(s2) * torch.sqrt(-dt)

    def _scalar_moments(self, x: Tensor, t: float, t_next: float, model_output: Tensor) -> tuple[Tensor, Tensor]:
        """The same step for one time shared by the batch: coefficients in float64 on the host."""
        if not t_next < t:
            raise ValueError("FlowSDE steps go from noise to data: t_next must be < t.")
        one_minus_t = 1.0 - t_next if t >= 1.0 else 1.0 - t
        s2 = self.noise_level**2 * t / one_minus_t
        dt = t_next - t
        x_coefficient = 1 + s2 * dt / (2 * t)
        velocity_coefficient = (1 + s2 * (1 - t) / (2 * t)) * dt
        std = math.sqrt(s2) * math.sqrt(-dt)
        # new_full writes the value on the device without a host-to-device copy.
        return x * x_coefficient + model_output * velocity_coefficient, x.new_full((), std)


class NoiseHead(nn.Module):
    """A small MLP ``[x, t] -> raw`` per event element, the default FlowNoise std head.

    Args:
        event_shape: shape of one state.
        hidden: width.
        cond_dim: width of a flat tensor condition appended to the input (0: none).
    """

    def __init__(self, event_shape: tuple[int, ...], hidden: int = 64, cond_dim: int = 0) -> None:
        super().__init__()
        self.event_shape = tuple(event_shape)
        size = math.prod(self.event_shape)
        self.cond_dim = cond_dim
        self.net = nn.Sequential(nn.Linear(size + 1 + cond_dim, hidden), nn.SiLU(), nn.Linear(hidden, size))

    def forward(self, x: Tensor, t: Tensor, cond=None) -> Tensor:
        batch_shape = x.shape[: x.ndim - len(self.event_shape)]
        inputs = [x.reshape(*batch_shape, -1), t.reshape(*batch_shape, 1)]
        if self.cond_dim:
            inputs.append(cond.reshape(*batch_shape, -1))
        return self.net(torch.cat(inputs, -1)).reshape(x.shape)


class FlowNoise(TransitionKernel):
    """pi_RL's Flow-Noise step: the Euler ODE mean plus a learned, bounded std.

    ``log std = log sigma_min + (log sigma_max - log sigma_min) * sigmoid(head(x, t, cond))``,
    so ``std`` stays inside ``[sigma_min, sigma_max]``.

    Args:
        noise_head: module ``(x, t, cond) -> raw`` shaped like ``x`` (e.g. :class:`NoiseHead`).
        sigma_min, sigma_max: bounds of the std.

    Examples:
        >>> kernel = FlowNoise(NoiseHead((2,)), sigma_min=0.05, sigma_max=0.5)
        >>> _, std = kernel.moments(torch.zeros(4, 2), torch.ones(4), torch.full((4,), 0.9), torch.zeros(4, 2))
        >>> bool(((std >= 0.05) & (std <= 0.5)).all())
        True
    """

    def __init__(self, noise_head: nn.Module, sigma_min: float = 0.05, sigma_max: float = 0.5) -> None:
        super().__init__()
        sigma_min = check_number("sigma_min", sigma_min, minimum=0, strict=True)
        sigma_max = check_number("sigma_max", sigma_max, minimum=0, strict=True)
        if not sigma_min < sigma_max:
            raise ValueError(f"FlowNoise needs sigma_min < sigma_max, got {sigma_min!r}, {sigma_max!r}.")
        self.noise_head = noise_head
        self.log_sigma_min, self.log_sigma_max = math.log(sigma_min), math.log(sigma_max)

    def moments(self, x, t, t_next, model_output, cond=None):
        mean = x + model_output * _per_sample(t_next - t, x)
        raw = self.noise_head(x, t, cond)
        log_std = self.log_sigma_min + (self.log_sigma_max - self.log_sigma_min) * torch.sigmoid(raw)
        return mean, log_std.exp()


def vp_alpha_bar(t: Tensor, beta_min: float = 0.1, beta_max: float = 20.0) -> Tensor:
    """The variance-preserving (DDPM linear-beta) schedule in continuous time.

    ``alpha_bar(t) = exp(-(beta_min t + (beta_max - beta_min) t^2 / 2))``: 1 at ``t = 0``,
    about 4e-5 at ``t = 1``.

    Examples:
        >>> vp_alpha_bar(torch.tensor([0.0, 1.0]))
        tensor([1.0000e+00, 4.3186e-05])
    """
    return torch.exp(-(beta_min * t + 0.5 * (beta_max - beta_min) * t**2))


class DDIM(TransitionKernel):
    """DDIM step for epsilon-prediction diffusion, with DDPO's stochastic ``eta > 0``.

    With ``a = alpha_bar(t)``, ``a' = alpha_bar(t_next)``::

        x0   = (x - sqrt(1 - a) eps) / sqrt(a)
        std  = eta * sqrt((1 - a') / (1 - a) * (1 - a / a'))
        mean = sqrt(a') x0 + sqrt(1 - a' - std^2) eps

    ``eta = 0`` is the deterministic DDIM step (``stochastic = False``, ``std = 0`` without
    evaluating the variance). In float32, ``alpha_bar(t)`` rounds to 1 for ``t`` below about
    ``1e-7`` (with :func:`vp_alpha_bar`), so a stochastic step there has a NaN std;
    :class:`~torchrl_tmpo.modules.FlowSampler` refuses it (sample in float64 instead).

    ``eta = 1`` (the default, DDPM's posterior variance) is the memoryless level: the final sample
    of the reference is independent of its initial noise (see :class:`FlowSDE`).

    Args:
        eta: stochasticity (DDPO uses 1.0).
        alpha_bar: schedule ``t -> alpha_bar(t)`` (default :func:`vp_alpha_bar`).

    Examples:
        >>> kernel = DDIM(eta=1.0)
        >>> mean, std = kernel.moments(torch.zeros(1, 2), torch.tensor([0.5]), torch.tensor([0.4]), torch.zeros(1, 2))
        >>> float(std.squeeze()) > 0
        True
    """

    def __init__(self, eta: float = 1.0, alpha_bar: Callable[[Tensor], Tensor] = vp_alpha_bar) -> None:
        super().__init__()
        self.eta = check_number("eta", eta, minimum=0)
        self.alpha_bar = alpha_bar
        self.stochastic = eta > 0

    def moments(self, x, t, t_next, model_output, cond=None):
        a, a_next = (_per_sample(self.alpha_bar(time), x) for time in (t, t_next))
        x0 = (x - torch.sqrt(1 - a) * model_output) / torch.sqrt(a)
        if self.eta == 0:
            # The deterministic step needs no variance: near t = 0, 1 - alpha_bar(t) can round to 0
            # and the variance to 0 / 0 = NaN, which eta * NaN would carry into the mean.
            std = torch.zeros_like(a)
        else:
            variance = (1 - a_next) / (1 - a) * (1 - a / a_next)
            std = self.eta * torch.sqrt(variance.clamp_min(0))
        direction = torch.sqrt((1 - a_next - std**2).clamp_min(0)) * model_output
        return torch.sqrt(a_next) * x0 + direction, std


FLOW_TRANSITION_KERNELS = ("flow_sde", "memoryless", "flow_noise")


def flow_transition_kernel(
    kernel: str,
    event_shape: tuple[int, ...],
    *,
    noise_level: float = 0.7,
    noise_hidden: int = 64,
    sigma_min: float = 0.02,
    sigma_max: float = 0.3,
) -> TransitionKernel:
    """A stochastic flow kernel by name, as the policy constructors build it from plain data.

    Args:
        kernel: ``"flow_sde"`` (:class:`FlowSDE` at ``noise_level``), ``"memoryless"``
            (``FlowSDE.memoryless()``, ``a = sqrt(2)``) or ``"flow_noise"`` (:class:`FlowNoise` with a
            :class:`NoiseHead` of width ``noise_hidden`` over ``event_shape``, the std in
            ``[sigma_min, sigma_max]``; its head draws its initial weights from the global RNG).
        event_shape: the shape of one sample (read by ``"flow_noise"`` only).

    Raises:
        ValueError: an unknown ``kernel`` (the known names are listed).

    Examples:
        >>> type(flow_transition_kernel("flow_noise", (4, 2))).__name__, flow_transition_kernel("flow_sde", (2,)).noise_level
        ('FlowNoise', 0.7)
    """
    if kernel == "flow_sde":
        return FlowSDE(noise_level)
    if kernel == "memoryless":  # the reference's final sample forgets its initial noise
        return FlowSDE.memoryless()
    if kernel == "flow_noise":
        return FlowNoise(NoiseHead(tuple(event_shape), hidden=noise_hidden), sigma_min=sigma_min, sigma_max=sigma_max)
    raise ValueError(f"kernel must be one of {FLOW_TRANSITION_KERNELS}, got {kernel!r}.")
