"""Where an example or a benchmark runs: ``--device`` (cuda when there is one, else cpu) and ``--dtype``.

Every example and benchmark takes ``--device``; the transformer paths (tree sampler, T2I digits) also
take ``--dtype bfloat16``, an autocast for the velocity network only: the loss's group statistics are
computed in float32 whatever the network's dtype (``TrajectoryMatchingLoss`` upcasts the scores).

How the examples place their work: the networks, the samplers, their noise generators
(:func:`seeded_generator`) and the batches the losses read live on ``--device``; the simulators stay
on the CPU, so a policy that acts in a CPU env is called through :func:`act_on_device` (its inputs
move to the device, its outputs come back), and each collected batch is moved with
:func:`to_device` before the loss. On the CPU these return the objects they were given (and
:func:`seeded_generator` the CPU generator the examples built before): a ``--device cpu`` run computes
exactly what it computed before ``--device`` existed.
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator

import torch
from tensordict import TensorDictBase
from torch import nn

__all__ = ["AUTOCAST_DTYPES", "AutocastModule", "act_on_device", "add_device_arguments", "autocast",
           "autocast_dtype", "default_device", "resolve_device", "same_device", "seeded_generator", "to_device"]

# ``--dtype`` names -> the autocast dtype (``float32``: no autocast).
AUTOCAST_DTYPES = {"float32": None, "bfloat16": torch.bfloat16, "float16": torch.float16}


def default_device() -> str:
    """``"cuda"`` when torch sees a GPU, else ``"cpu"``.

    Examples:
        >>> default_device() in ("cpu", "cuda")
        True
    """
    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_device(name: str | torch.device | None) -> torch.device:
    """The device a ``--device`` value names (``None``: :func:`default_device`), checked to exist.

    Raises:
        ValueError: the name is not a device torch knows, or it names a GPU this machine lacks.

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device(None).type in ("cpu", "cuda")
        True
    """
    try:
        device = torch.device(default_device() if name is None else name)
    except RuntimeError as error:
        raise ValueError(f"--device {name!r} is not a torch device ({error}).") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name!r}: torch sees no CUDA device on this machine (use --device cpu).")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"--device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s).")
    return device


def _device_argument(name: str) -> torch.device:
    """argparse's ``type`` of ``--device``: :func:`resolve_device`, its message shown as the usage error.

    (argparse shows the message of an ``ArgumentTypeError`` only: a ``ValueError`` becomes
    "invalid value".)
    """
    try:
        return resolve_device(name)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_device_arguments(parser: argparse.ArgumentParser, *, dtype: bool = False) -> None:
    """Adds ``--device`` (default: cuda when available, else cpu) and, with ``dtype=True``, ``--dtype``.

    A device torch does not know, or a GPU this machine lacks, is a usage error (exit code 2) that
    says which (:func:`resolve_device`'s message).

    Examples:
        >>> parser = argparse.ArgumentParser()
        >>> add_device_arguments(parser, dtype=True)
        >>> args = parser.parse_args(["--device", "cpu", "--dtype", "bfloat16"])
        >>> args.device, args.dtype
        (device(type='cpu'), 'bfloat16')
    """
    # A string default goes through ``type`` like a command-line value: the default is checked too.
    parser.add_argument("--device", type=_device_argument, default=default_device(),
                        help="where the networks run (default: cuda when available, else cpu)")
    if dtype:
        parser.add_argument("--dtype", choices=list(AUTOCAST_DTYPES), default="float32",
                            help="autocast dtype of the velocity network (the loss's group statistics stay float32)")


@contextlib.contextmanager
def autocast(device: torch.device | str, dtype: str | torch.dtype | None) -> Iterator[None]:
    """``torch.autocast`` on ``device`` to ``dtype`` (a ``--dtype`` name or a dtype); float32 / None: nothing.

    Examples:
        >>> layer = torch.nn.Linear(4, 4)
        >>> with autocast("cpu", "bfloat16"):
        ...     out = layer(torch.randn(2, 4))
        >>> out.dtype
        torch.bfloat16
        >>> with autocast("cpu", "float32"):
        ...     layer(torch.randn(2, 4)).dtype
        torch.float32
    """
    dtype = autocast_dtype(dtype)
    if dtype is None:
        yield
        return
    with torch.autocast(device_type=torch.device(device).type, dtype=dtype):
        yield


def autocast_dtype(dtype: str | torch.dtype | None) -> torch.dtype | None:
    """The autocast dtype a ``--dtype`` name (or a dtype) stands for; None for float32 (no autocast).

    Raises:
        ValueError: an unknown ``--dtype`` name.

    Examples:
        >>> autocast_dtype("bfloat16"), autocast_dtype("float32"), autocast_dtype(torch.float16)
        (torch.bfloat16, None, torch.float16)
    """
    if isinstance(dtype, str):
        if dtype not in AUTOCAST_DTYPES:
            raise ValueError(f"--dtype {dtype!r}: choose one of {list(AUTOCAST_DTYPES)}.")
        dtype = AUTOCAST_DTYPES[dtype]
    return None if dtype is None or dtype == torch.float32 else dtype


def same_device(first: torch.device | str, second: torch.device | str) -> bool:
    """Whether two devices are the same place (``"cuda"`` without an index matches any ``"cuda:i"``).

    Examples:
        >>> same_device("cpu", torch.device("cpu")), same_device("cuda", "cuda:0"), same_device("cpu", "cuda")
        (True, True, False)
    """
    first, second = torch.device(first), torch.device(second)
    return first.type == second.type and (first.index is None or second.index is None or first.index == second.index)


def to_device(value, device: torch.device | str):
    """``value`` (a tensor, a TensorDict or a module) on ``device``; the very object when it is there already.

    A module is moved in place (``module.to``); a TensorDict whose every entry is already on
    ``device`` comes back unchanged (even one without a device of its own), so moving a CPU
    batch to the CPU changes nothing.

    Raises:
        TypeError: ``value`` is none of these.

    Examples:
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({"x": torch.zeros(2)}, [2])
        >>> to_device(batch, "cpu") is batch, batch.device is None
        (True, True)
        >>> tensor = torch.ones(3)
        >>> to_device(tensor, torch.device("cpu")) is tensor
        True
    """
    if isinstance(value, nn.Module):
        return value.to(device)
    if isinstance(value, torch.Tensor):
        return value if same_device(value.device, device) else value.to(device)
    if isinstance(value, TensorDictBase):
        if value.device is not None:
            return value if same_device(value.device, device) else value.to(device)
        if all(same_device(leaf.device, device) for leaf in value.values(include_nested=True, leaves_only=True)):
            return value
        return value.to(device)
    raise TypeError(f"to_device moves tensors, TensorDicts and modules, got {type(value).__name__}.")


def seeded_generator(seed: int, device: torch.device | str = "cpu") -> torch.Generator:
    """A ``torch.Generator`` on ``device`` seeded with ``seed`` (on the CPU: ``torch.Generator().manual_seed(seed)``).

    A sampler draws its noise on its own device, from a generator that lives there.

    Examples:
        >>> first, second = seeded_generator(3), torch.Generator().manual_seed(3)
        >>> torch.equal(torch.randn(4, generator=first), torch.randn(4, generator=second))
        True
    """
    return torch.Generator(device=device).manual_seed(seed)


class _InputsTo:
    """A forward pre-hook: the first argument (a TensorDict) moved to ``device`` (picklable, unlike a closure)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device

    def __call__(self, module: nn.Module, args: tuple):
        return (to_device(args[0], self.device), *args[1:])


class _OutputTo:
    """A forward hook: the output (a TensorDict or tensor) moved to ``device``."""

    def __init__(self, device: torch.device) -> None:
        self.device = device

    def __call__(self, module: nn.Module, args: tuple, output):
        return to_device(output, self.device)


def act_on_device(policy: nn.Module, device: torch.device | str, *, env_device: torch.device | str = "cpu"
                  ) -> nn.Module:
    """``policy`` moved to ``device`` and made to act on ``env_device`` data: a policy for a CPU simulator.

    The policy (its parameters, buffers and noise) lives on ``device``; each ``policy(td)`` call
    moves ``td`` there first and returns the output on ``env_device``, so a collector that feeds it
    the simulator's CPU TensorDicts gets CPU actions and records back. On ``env_device`` itself
    nothing is added: the policy is returned unchanged.

    Args:
        policy: a TensorDict module (``policy(td) -> td``), e.g. an
            :class:`~torchrl_tmpo.modules.ActionChunkPolicy` or a
            :class:`~torchrl_tmpo.modules.DistributionActor`.
        device: where the policy computes (``--device``).

    Keyword Args:
        env_device: where the simulator's data lives.

    Returns:
        ``policy`` itself, moved (and hooked when the devices differ).

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> policy = TensorDictModule(nn.Linear(2, 2), in_keys=["observation"], out_keys=["action"])
        >>> act_on_device(policy, "cpu") is policy  # the CPU: unchanged, no hooks
        True
        >>> policy(TensorDict({"observation": torch.zeros(3, 2)}, [3]))["action"].device
        device(type='cpu')
    """
    device, env_device = torch.device(device), torch.device(env_device)
    policy.to(device)
    if same_device(device, env_device) or getattr(policy, "_acts_on_device", None) is not None:
        return policy
    policy.register_forward_pre_hook(_InputsTo(device))
    policy.register_forward_hook(_OutputTo(env_device))
    policy._acts_on_device = device
    return policy


class AutocastModule(nn.Module):
    """Runs ``module`` under ``torch.autocast(dtype)`` on its input's device; outputs in the input's dtype.

    The autocast of ``--dtype`` for a velocity network that has none of its own (e.g. the
    :class:`~torchrl_tmpo.modules.MLPVelocity` of the tree toy): the sampler around it keeps its
    float32 state, log-densities and scores, only the network computes in ``dtype`` (its output is cast
    back to the dtype of the first floating-point tensor argument, float32 for a float32 sampler). The wrapped
    module is a submodule (``.module``): its parameters are this module's, its state-dict keys get
    the ``module.`` prefix.

    Args:
        module: the network, called as ``module(*args, **kwargs)``; its output is a tensor.
        dtype: a ``--dtype`` name or an autocast dtype; float32 / None: no autocast.

    Examples:
        >>> net = AutocastModule(nn.Linear(4, 4), "bfloat16")
        >>> out = net(torch.randn(2, 4))
        >>> out.dtype
        torch.float32
    """

    def __init__(self, module: nn.Module, dtype: str | torch.dtype | None) -> None:
        super().__init__()
        self.module = module
        self.dtype = autocast_dtype(dtype)

    def forward(self, *args, **kwargs) -> torch.Tensor:
        if self.dtype is None:
            return self.module(*args, **kwargs)
        first = next((arg for arg in args if isinstance(arg, torch.Tensor) and arg.is_floating_point()), None)
        device = first.device if first is not None else torch.device("cpu")
        with torch.autocast(device_type=device.type, dtype=self.dtype):
            out = self.module(*args, **kwargs)
        return out.to(first.dtype if first is not None else torch.float32)
