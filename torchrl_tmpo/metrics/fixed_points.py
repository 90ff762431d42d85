"""The fixed point a KL-regularized post-training run can reach, predicted from reference samples.

With a fixed initial-noise distribution the KL-regularized optimum over sampling paths is
``P*(tau | x_init) ∝ P_ref(tau | x_init) exp(beta R(x_final))``: the completions of each initial
noise are tilted separately, the initial noise is not. Its final marginal is the *marginal tilt*
``p_ref(x) exp(beta R(x)) / Z`` only when the reference's final sample is independent of its
initial noise (a memoryless kernel; Adjoint Matching, Domingo-Enrich et al., ICLR 2025).

Both predictions are read off the same reference draw: ``N`` initial noises, ``M`` completions of
each, rewards ``[N, M]``. The marginal tilt weights all ``N * M`` samples by one
``softmax(beta R)`` (:func:`marginal_tilt_weights`); the *per-noise tilt* weights the completions of
each noise by a softmax over its own ``M`` and gives every noise ``1 / N``
(:func:`per_noise_tilt_weights`). With a memoryless kernel the two agree up to sampling error.
All computations run in float64 (log-sum-exp), so large ``beta`` stays finite.
"""

from __future__ import annotations

import torch

from torchrl_tmpo.checks import check_integer, check_number

__all__ = [
    "marginal_tilt_weights",
    "mode_mass_total_variation",
    "per_noise_tilt_weights",
    "predicted_fixed_point",
    "tilted_mode_mass",
]


def _finite_rewards(rewards: torch.Tensor, *, grid: bool) -> torch.Tensor:
    if not isinstance(rewards, torch.Tensor):
        raise TypeError(f"rewards must be a tensor, got {type(rewards).__name__}.")
    if grid and rewards.dim() != 2:
        raise ValueError(f"rewards must be [N, M] (N initial noises, M completions of each), got shape "
                         f"{tuple(rewards.shape)}.")
    if rewards.numel() == 0:
        raise ValueError(f"rewards must hold at least one sample, got shape {tuple(rewards.shape)}.")
    if rewards.is_complex() or not torch.isfinite(rewards).all():
        raise ValueError(f"rewards must be finite real numbers (shape {tuple(rewards.shape)}).")
    return rewards.to(torch.float64)


def marginal_tilt_weights(rewards: torch.Tensor, beta: float) -> torch.Tensor:
    """Self-normalized weights ``softmax(beta R)`` over every sample: the marginal tilt.

    The weights of ``p_ref(x) exp(beta R(x)) / Z`` on samples of ``p_ref``, pooled over all
    initial noises. It is the KL-regularized fixed point only for a memoryless kernel.

    Args:
        rewards: rewards of reference samples, any shape (``[N * M]`` or ``[N, M]``).
        beta: the inverse temperature, ``>= 0`` (``0``: uniform weights).

    Returns:
        float64 weights of the shape of ``rewards``, summing to 1.

    Raises:
        TypeError: ``rewards`` is not a tensor or ``beta`` is not a number.
        ValueError: ``rewards`` is empty or not finite, or ``beta`` is negative or not finite.

    Examples:
        >>> marginal_tilt_weights(torch.tensor([0.0, 0.0, 1.0]), beta=0.0)
        tensor([0.3333, 0.3333, 0.3333], dtype=torch.float64)
        >>> marginal_tilt_weights(torch.tensor([[0.0, 1.0], [0.0, 0.0]]), beta=1e6)  # finite at huge beta
        tensor([[0., 1.],
                [0., 0.]], dtype=torch.float64)
    """
    beta = check_number("beta", beta, minimum=0)
    rewards = _finite_rewards(rewards, grid=False)
    return torch.softmax(beta * rewards.flatten(), dim=0).reshape(rewards.shape)


def per_noise_tilt_weights(rewards: torch.Tensor, beta: float) -> torch.Tensor:
    """Weights of the per-noise tilt: ``softmax(beta R)`` within each initial noise, ``1 / N`` per noise.

    The path-space optimum ``P_ref(tau | x_init) exp(beta R) / Z(x_init)`` from a fixed
    initial-noise distribution: each noise's ``M`` completions are tilted among themselves and
    the initial noises keep their reference weights.

    Args:
        rewards: ``[N, M]``, the rewards of ``M`` reference completions of each of ``N`` initial noises.
        beta: the inverse temperature, ``>= 0``.

    Returns:
        float64 weights ``[N, M]``; each row sums to ``1 / N`` (all of them to 1).

    Raises:
        TypeError: ``rewards`` is not a tensor or ``beta`` is not a number.
        ValueError: ``rewards`` is not ``[N, M]``, is empty or not finite, or ``beta`` is negative
            or not finite.

    Examples:
        >>> per_noise_tilt_weights(torch.tensor([[0.0, 1e3], [0.0, 0.0]]), beta=1.0)
        tensor([[0.0000, 0.5000],
                [0.2500, 0.2500]], dtype=torch.float64)
        >>> per_noise_tilt_weights(torch.tensor([1.0, 2.0]), beta=1.0)
        Traceback (most recent call last):
        ...
        ValueError: rewards must be [N, M] (N initial noises, M completions of each), got shape (2,).
    """
    beta = check_number("beta", beta, minimum=0)
    rewards = _finite_rewards(rewards, grid=True)
    return torch.softmax(beta * rewards, dim=1) / rewards.shape[0]


def tilted_mode_mass(weights: torch.Tensor, modes: torch.Tensor, num_modes: int) -> torch.Tensor:
    """The weighted mass of each mode: ``sum of weights[modes == k]`` for ``k < num_modes``.

    Samples labelled ``-1`` (in no mode) count towards no mode, so the masses sum to at most
    the total weight.

    Args:
        weights: non-negative sample weights (e.g. from :func:`marginal_tilt_weights`).
        modes: integer mode labels of the same shape, in ``[-1, num_modes)``.
        num_modes: how many modes.

    Returns:
        float64 ``[num_modes]``.

    Raises:
        TypeError: ``modes`` is not an integer tensor, or ``num_modes`` not an integer.
        ValueError: the shapes differ, a label lies outside ``[-1, num_modes)``, or a weight
            is negative or not finite.

    Examples:
        >>> tilted_mode_mass(torch.tensor([0.5, 0.25, 0.25]), torch.tensor([1, -1, 1]), num_modes=3)
        tensor([0.0000, 0.7500, 0.0000], dtype=torch.float64)
    """
    num_modes = check_integer("num_modes", num_modes, minimum=1)
    if not isinstance(weights, torch.Tensor) or not isinstance(modes, torch.Tensor):
        raise TypeError("weights and modes must be tensors.")
    if weights.shape != modes.shape:
        raise ValueError(f"weights {tuple(weights.shape)} and modes {tuple(modes.shape)} must have the same shape.")
    if modes.is_floating_point() or modes.is_complex() or modes.dtype == torch.bool:
        raise TypeError(f"modes must be integer labels, got dtype {modes.dtype}.")
    if modes.numel() and (modes.min() < -1 or modes.max() >= num_modes):
        raise ValueError(f"modes must lie in [-1, {num_modes}) (-1: no mode), got values in "
                         f"[{modes.min().item()}, {modes.max().item()}].")
    weights = weights.to(torch.float64)
    if not torch.isfinite(weights).all() or (weights < 0).any():
        raise ValueError(f"weights must be finite and >= 0 (shape {tuple(weights.shape)}).")
    inside = modes >= 0
    mass = torch.zeros(num_modes, dtype=torch.float64, device=weights.device)
    return mass.index_add_(0, modes[inside].long(), weights[inside])


def mode_mass_total_variation(mass: torch.Tensor | list[float], other: torch.Tensor | list[float]) -> float:
    """Total-variation distance between two mode-mass vectors, the mass in no mode as one more outcome.

    ``0.5 * (sum_k |p_k - q_k| + |(1 - sum p) - (1 - sum q)|)``: the distance between the two
    distributions over ``{mode 0, ..., mode K-1, no mode}``, in ``[0, 1]``.

    Args:
        mass: ``[K]`` mode masses (summing to at most 1), a tensor or a list.
        other: ``[K]`` mode masses to compare with.

    Raises:
        ValueError: the two have different shapes, are not 1-D, or sum to more than 1.

    Examples:
        >>> mode_mass_total_variation([0.5, 0.5], [1.0, 0.0])
        0.5
        >>> round(mode_mass_total_variation([0.4, 0.4], [0.5, 0.5]), 6)  # 0.2 in no mode against 0
        0.2
    """
    p = torch.as_tensor(mass, dtype=torch.float64)
    q = torch.as_tensor(other, dtype=torch.float64)
    if p.dim() != 1 or p.shape != q.shape:
        raise ValueError(f"mode masses must be two [K] vectors of the same K, got shapes {tuple(p.shape)} and "
                         f"{tuple(q.shape)}.")
    for name, value in (("mass", p), ("other", q)):
        if not torch.isfinite(value).all() or (value < 0).any() or value.sum() > 1 + 1e-6:
            raise ValueError(f"{name} must hold masses >= 0 summing to at most 1, got {value.tolist()}.")
    outside = (1 - p.sum()).clamp_min(0) - (1 - q.sum()).clamp_min(0)
    return 0.5 * ((p - q).abs().sum() + outside.abs()).item()


def predicted_fixed_point(
    rewards: torch.Tensor,
    modes: torch.Tensor,
    beta: float,
    num_modes: int,
    *,
    per_noise: bool,
) -> dict[str, torch.Tensor]:
    """The fixed point of a KL-regularized run, from ``N x M`` reference samples.

    Args:
        rewards: ``[N, M]`` rewards of ``M`` reference completions of each of ``N`` initial noises
            (row ``n`` shares one initial noise).
        modes: ``[N, M]`` integer mode labels of the same samples (``-1``: no mode).
        beta: the inverse temperature of the tilt, ``>= 0``.
        num_modes: how many modes.

    Keyword Args:
        per_noise: True: the path-space optimum from a fixed initial-noise distribution (each
            noise's completions tilted separately, :func:`per_noise_tilt_weights`); False: the
            marginal tilt ``p_ref exp(beta R) / Z`` (:func:`marginal_tilt_weights`). They agree for
            a memoryless kernel.

    Returns:
        A dict of float64 tensors: ``mode_mass`` ``[num_modes]``, ``reward`` (the weighted mean
        reward), ``kl_to_reference`` (``KL(weights || uniform)`` over the ``N * M`` samples, an
        estimate of the fixed point's KL to the reference), ``effective_sample_size``
        (``1 / sum w^2``) and ``effective_completions_per_noise`` (the mean over the noises of
        ``1 / sum_m s_nm^2``, ``s_n = softmax(beta R_n)``; the same for both predictions).

    The per-noise estimate is a self-normalized average over only ``M`` completions: when
    ``effective_completions_per_noise`` is near 1 it is the best-of-``M`` distribution rather
    than the tilt, biased towards the reference even for a memoryless kernel; raise ``M`` (or
    lower ``beta``) until it no longer moves.

    Raises:
        ValueError: ``rewards`` is not ``[N, M]`` or not finite, ``modes`` has another shape or
            labels outside ``[-1, num_modes)``, or ``beta`` is negative.

    Examples:
        >>> rewards = torch.tensor([[1.0, 1.0], [0.0, 0.0]])  # the noise alone decides the reward
        >>> modes = torch.tensor([[1, 1], [0, 0]])
        >>> predicted_fixed_point(rewards, modes, 2.0, 2, per_noise=True)["mode_mass"]  # nothing to tilt
        tensor([0.5000, 0.5000], dtype=torch.float64)
        >>> predicted_fixed_point(rewards, modes, 2.0, 2, per_noise=False)["mode_mass"]
        tensor([0.1192, 0.8808], dtype=torch.float64)
    """
    if not isinstance(per_noise, bool):
        raise TypeError(f"per_noise must be a bool, got {per_noise!r}.")
    weights = per_noise_tilt_weights(rewards, beta) if per_noise else marginal_tilt_weights(rewards, beta)
    if isinstance(modes, torch.Tensor) and modes.shape != rewards.shape:
        raise ValueError(f"rewards {tuple(rewards.shape)} and modes {tuple(modes.shape)} must have the same shape "
                         "[N, M].")
    rewards, beta = rewards.to(torch.float64), float(beta)
    return {
        "mode_mass": tilted_mode_mass(weights, modes, num_modes),
        "reward": (weights * rewards).sum(),
        "kl_to_reference": torch.xlogy(weights, weights * weights.numel()).sum(),
        "effective_sample_size": 1.0 / weights.square().sum(),
        "effective_completions_per_noise": (1.0 / torch.softmax(beta * rewards, dim=1).square().sum(1)).mean(),
    }
