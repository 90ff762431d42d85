"""A trained policy saved the way a user keeps it: weights in safetensors, the constructor in JSON.

A saved policy is a folder with two files:

* ``model.safetensors``: the policy's ``state_dict`` (tensors only, read without unpickling);
* ``policy.json``: plain data, the dotted name of the library function that builds the policy
  (``"torchrl_tmpo.<module>:<function>"``), the keyword arguments it takes, and free-form metadata
  (the method, the seed, the metrics).

:func:`load_policy` imports that function (only from ``torchrl_tmpo``: a saved file cannot name
arbitrary code), calls it with the saved arguments and loads the weights strictly, so a saved policy
is one line away from sampling::

    policy = load_policy("runs/benchmark/wall_detour/policies/matching_kl_budget_seed0")

Both files are written atomically (temporary file, then rename), the weights first, so a folder
with a ``policy.json`` always has the weights it describes.
"""

from __future__ import annotations

import importlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save
from torch import nn

from torchrl_tmpo.checks import atomic_file

__all__ = ["POLICY_FILE", "WEIGHTS_FILE", "load_policy", "save_policy"]

WEIGHTS_FILE = "model.safetensors"
POLICY_FILE = "policy.json"
_ALLOWED_PREFIX = "torchrl_tmpo."


def _builder(name: str):
    module_name, separator, function_name = name.partition(":")
    if not separator or not module_name.startswith(_ALLOWED_PREFIX) or not function_name.isidentifier():
        raise ValueError(f"builder must be 'torchrl_tmpo.<module>:<function>', got {name!r}: a saved policy may only "
                         "name a constructor of this library.")
    function = getattr(importlib.import_module(module_name), function_name, None)
    if not callable(function):
        raise ValueError(f"builder {name!r}: {module_name} has no function {function_name!r}.")
    return function


def save_policy(
    directory: str | os.PathLike,
    policy: nn.Module,
    *,
    builder: str,
    config: Mapping[str, Any],
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Saves ``policy``'s weights and how to rebuild it, to be read back by :func:`load_policy`.

    Args:
        directory: the folder to write (created if needed; existing files are replaced).
        policy: the trained module.
        builder: ``"torchrl_tmpo.<module>:<function>"``, a library function that returns a module
            with ``policy``'s architecture when called with ``**config``.
        config: the builder's keyword arguments, plain JSON data.
        metadata: anything else worth keeping beside the weights (method, seed, metrics), JSON data.

    Returns:
        The folder.

    Raises:
        ValueError: ``builder`` is not a function of this library, or ``config`` / ``metadata`` is
            not JSON data (checked before anything is written).

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp()) / "toy"
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> policy = GaussianStepActor(event_dim=2)
        >>> _ = save_policy(folder, policy, builder="torchrl_tmpo.toys:GaussianStepActor",
        ...                 config={"event_dim": 2}, metadata={"seed": 0})
        >>> sorted(p.name for p in folder.iterdir())
        ['model.safetensors', 'policy.json']
    """
    _builder(builder)  # refuse an unloadable file before writing it
    try:
        document = json.dumps({"builder": builder, "config": dict(config), "metadata": dict(metadata or {})},
                              indent=1, allow_nan=True)
    except TypeError as error:
        raise ValueError(f"config and metadata must be JSON data (numbers, strings, lists, dicts): {error}") from None
    directory = Path(directory)
    # safetensors refuses shared or non-contiguous storage: save independent contiguous copies.
    weights = {name: tensor.detach().cpu().contiguous().clone() for name, tensor in policy.state_dict().items()}
    with atomic_file(directory / WEIGHTS_FILE, "wb") as file:
        file.write(save(weights))
    with atomic_file(directory / POLICY_FILE, "w") as file:
        file.write(document)
    return directory


def load_policy(directory: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> nn.Module:
    """The policy saved in ``directory`` by :func:`save_policy`, rebuilt and with its weights loaded.

    Args:
        directory: a folder holding ``policy.json`` and ``model.safetensors``.
        map_location: the device the weights are loaded to.

    Returns:
        The module, in eval mode; its ``policy.json`` metadata is at ``module.saved_metadata``.

    Raises:
        FileNotFoundError: a file is missing (the message names it).
        ValueError: ``policy.json`` names a builder outside this library.
        RuntimeError: the weights do not fit the rebuilt module (``load_state_dict(strict=True)``).

    Examples:
        >>> import tempfile
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> policy = GaussianStepActor(event_dim=2)
        >>> folder = save_policy(Path(tempfile.mkdtemp()) / "toy", policy,
        ...                      builder="torchrl_tmpo.toys:GaussianStepActor", config={"event_dim": 2})
        >>> loaded = load_policy(folder)
        >>> all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(), loaded.state_dict().values()))
        True
    """
    directory = Path(directory)
    for name in (POLICY_FILE, WEIGHTS_FILE):
        if not (directory / name).is_file():
            raise FileNotFoundError(f"{directory / name} does not exist: not a folder written by save_policy.")
    document = json.loads((directory / POLICY_FILE).read_text())
    module = _builder(document["builder"])(**document["config"])
    module.load_state_dict(load_file(directory / WEIGHTS_FILE, device=str(map_location)), strict=True)
    module.saved_metadata = document.get("metadata", {})
    return module.eval()

