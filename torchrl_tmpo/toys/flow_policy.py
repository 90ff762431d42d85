"""The five-mode toy's flow policy (``examples/five_modes_flow.py``), built from plain data.

:func:`toy_flow_policy` is the builder a saved toy policy names, so that
:func:`torchrl_tmpo.trainers.load_policy` rebuilds it from ``policy.json``.
"""

from __future__ import annotations

from torch import nn

from torchrl_tmpo.checks import check_choice, check_integer
from torchrl_tmpo.modules.flow_sampler import FlowSampler
from torchrl_tmpo.modules.outcome_density_flow import OutcomeDensityFlow
from torchrl_tmpo.modules.transition_kernels import flow_transition_kernel
from torchrl_tmpo.modules.velocity_nets import MLPVelocity

__all__ = ["TOY_FLOW_KERNELS", "toy_flow_policy"]

TOY_FLOW_KERNELS = ("flow_sde", "memoryless", "flow_noise", "outcome_density")


def toy_flow_policy(
    event_dim: int = 2,
    *,
    hidden: int = 128,
    time_dim: int = 32,
    kernel: str = "flow_sde",
    noise_level: float = 0.7,
    num_steps: int = 10,
    reduction: str = "sum",
    noise_hidden: int = 32,
    sigma_min: float = 0.02,
    sigma_max: float = 0.3,
    velocity_net: nn.Module | None = None,
) -> FlowSampler | OutcomeDensityFlow:
    """An unconditional flow policy over ``R^event_dim`` on an :class:`~torchrl_tmpo.modules.MLPVelocity`.

    Args:
        event_dim: the size of a sample (the toy's 2-D plane).

    Keyword Args:
        hidden, time_dim: the :class:`~torchrl_tmpo.modules.MLPVelocity`'s width and time embedding.
        kernel: ``"flow_sde"`` (:class:`~torchrl_tmpo.modules.FlowSDE` at ``noise_level``),
            ``"memoryless"`` (``FlowSDE.memoryless()``, ``a = sqrt(2)``), ``"flow_noise"``
            (:class:`~torchrl_tmpo.modules.FlowNoise` with a ``NoiseHead`` of width
            ``noise_hidden``, the std in ``[sigma_min, sigma_max]``), or ``"outcome_density"``
            (:class:`~torchrl_tmpo.modules.OutcomeDensityFlow`, scored by the exact density of the
            final sample).
        noise_level: the Flow-SDE ``a`` (``"flow_sde"`` only).
        num_steps: denoising steps.
        reduction: how a :class:`~torchrl_tmpo.modules.FlowSampler` reduces log-densities over the
            event (``"sum"`` or ``"mean"``; unused by ``"outcome_density"``).
        noise_hidden, sigma_min, sigma_max: the Flow-Noise head (``"flow_noise"`` only).
        velocity_net: a trained velocity network to use (not copied) instead of a fresh
            ``MLPVelocity(event_dim, hidden, time_dim)``. The kernel is built first either way
            (a Flow-Noise head draws from the global RNG).

    Returns:
        The policy: ``samples, transitions = policy.sample(batch_size=n, generator=g)``.

    Raises:
        ValueError: an unknown ``kernel`` or a size below 1 (named).

    Examples:
        >>> import torch
        >>> policy = toy_flow_policy(kernel="flow_noise", hidden=16, num_steps=4)
        >>> samples, transitions = policy.sample(batch_size=3, generator=torch.Generator().manual_seed(0))
        >>> samples.shape, transitions.batch_size
        (torch.Size([3, 2]), torch.Size([3, 4]))
        >>> type(toy_flow_policy(kernel="outcome_density", hidden=16)).__name__
        'OutcomeDensityFlow'
    """
    event_dim = check_integer("event_dim", event_dim, minimum=1)
    num_steps = check_integer("num_steps", num_steps, minimum=1)
    kernel = check_choice("kernel", kernel, TOY_FLOW_KERNELS)
    if kernel != "outcome_density":  # built first either way: a Flow-Noise head draws from the global RNG
        transition = flow_transition_kernel(kernel, (event_dim,), noise_level=noise_level, noise_hidden=noise_hidden,
                                            sigma_min=sigma_min, sigma_max=sigma_max)
    if velocity_net is None:
        velocity_net = MLPVelocity(event_dim, hidden=check_integer("hidden", hidden, minimum=1), time_dim=time_dim)
    if kernel == "outcome_density":
        return OutcomeDensityFlow(velocity_net, event_dim=event_dim, num_steps=num_steps)
    return FlowSampler(velocity_net, transition, event_shape=(event_dim,), num_steps=num_steps, reduction=reduction)
