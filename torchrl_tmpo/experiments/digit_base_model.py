"""The T2I digits task's base model: flow matching on scikit-learn's digits at first use, then cached.

What ``examples/t2i_digits.py`` and ``examples/t2i_digits_torchrun.py`` post-train from. The cache file
names the model, the updates and the batch size, so runs that share ``--cache`` share one base.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn

from torchrl_tmpo.checks import atomic_file
from torchrl_tmpo.experiments.t2i_digits import digit_velocity
from torchrl_tmpo.objectives import fit_flow_matching
from torchrl_tmpo.rewards import load_digits_images

__all__ = ["digit_base_model_path", "pretrained_digit_velocity"]


def digit_base_model_path(cache: str | os.PathLike, model: str, updates: int, batch_size: int) -> Path:
    """Where :func:`pretrained_digit_velocity` caches a base model (a weights-only state dict).

    Examples:
        >>> digit_base_model_path("cache", "flux-tiny", 400, 128).name
        't2i_digits_flux-tiny_updates400_batch128_v1.pt'
    """
    return Path(cache) / f"t2i_digits_{model}_updates{updates}_batch{batch_size}_v1.pt"


def pretrained_digit_velocity(cache: str | os.PathLike, model: str = "flux-tiny", *, updates: int = 400,
                              batch_size: int = 128, progress: bool = True) -> nn.Module:
    """The digits' class-conditional velocity network after ``updates`` flow-matching steps (label -> image).

    Trained at first use from seed 0 (the caller's random state is left as it was) and saved
    atomically under ``cache``; later calls load it with ``torch.load(weights_only=True)``.

    Args:
        cache: the folder of the cached base models.
        model: one of :data:`~torchrl_tmpo.experiments.t2i_digits.DIGIT_VELOCITY_MODELS`.
        updates: flow-matching steps (Adam, lr 2e-3).
        batch_size: digits per step.
        progress: show a progress bar while training.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as cache:
        ...     first = pretrained_digit_velocity(cache, "mlp", updates=2, batch_size=8, progress=False)
        ...     again = pretrained_digit_velocity(cache, "mlp", updates=2, batch_size=8, progress=False)
        >>> all(torch.equal(a, b) for a, b in zip(first.state_dict().values(), again.state_dict().values()))
        True
    """
    path = digit_base_model_path(cache, model, updates, batch_size)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        velocity = digit_velocity(model)  # a fresh network, initialized from the seeded global RNG
        if path.exists():
            velocity.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
            return velocity
        data = load_digits_images()
        generator = torch.Generator().manual_seed(0)

        def batch(size: int) -> TensorDict:
            index = torch.randint(len(data.labels), (size,), generator=generator)
            return TensorDict({"x": data.images[index], "cond": data.labels[index]}, [size])

        fit_flow_matching(velocity, batch, updates=updates, batch_size=batch_size, lr=2e-3, progress=progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as file:
        torch.save(velocity.state_dict(), file)
    return velocity
