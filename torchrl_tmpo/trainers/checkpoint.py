"""Checkpoints that resume exactly: atomic writes, weights-only loads, random states, runs.

A checkpoint holds tensors and plain Python data only (dicts, lists, tuples, numbers,
strings, None), so :func:`load_checkpoint` reads it with ``torch.load(weights_only=True)``:
resuming never unpickles arbitrary objects. :func:`save_checkpoint` writes a temporary
file beside the target and renames it over the target, so a run killed mid-save leaves
the previous checkpoint intact.

The experiment harness built on these primitives (named runs, resume, merge) is
:class:`torchrl_tmpo.experiments.ExperimentCheckpoint`.
"""

from __future__ import annotations

import os
import pickle
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_tmpo.checks import atomic_file

__all__ = [
    "CheckpointError",
    "atomic_file",
    "load_checkpoint",
    "random_state",
    "save_checkpoint",
    "set_random_state",
]

class CheckpointError(RuntimeError):
    """A checkpoint file cannot be read back as tensors and plain data."""


def save_checkpoint(state: Mapping[str, Any], path: str | os.PathLike) -> None:
    """Writes ``state`` to ``path`` atomically (:func:`atomic_file`: temporary file, then rename).

    Args:
        state: tensors and plain Python data only.
        path: the checkpoint file; its folder is created if needed.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "run.pt"
        >>> save_checkpoint({"iteration": 3, "weight": torch.ones(2)}, path)
        >>> load_checkpoint(path)["iteration"]
        3
    """
    with atomic_file(path, "wb") as file:
        torch.save(dict(state), file)


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Reads a checkpoint written by :func:`save_checkpoint` with ``weights_only=True``.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        CheckpointError: if the file is truncated, or holds objects other than tensors
            and plain data (it is then never unpickled).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "bad.pt"
        >>> _ = path.write_bytes(b"not a checkpoint")
        >>> load_checkpoint(path)
        Traceback (most recent call last):
        ...
        torchrl_tmpo.trainers.checkpoint.CheckpointError: ...bad.pt cannot be loaded as a weights-only checkpoint...
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}.")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as error:
        raise CheckpointError(
            f"{path} cannot be loaded as a weights-only checkpoint (tensors and plain data): "
            f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"
        ) from error


def random_state() -> dict[str, Any]:
    """The global random states of torch (CPU and CUDA), Python's ``random`` and NumPy, as plain data.

    Examples:
        >>> state = random_state()
        >>> first = torch.rand(3)
        >>> set_random_state(state)
        >>> torch.equal(torch.rand(3), first)
        True
    """
    numpy_kind, numpy_keys, numpy_position, numpy_has_gauss, numpy_gauss = np.random.get_state()
    version, python_state, gauss_next = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "python": [version, list(python_state), gauss_next],
        "numpy": [numpy_kind, torch.from_numpy(numpy_keys.astype(np.int64)), int(numpy_position),
                  int(numpy_has_gauss), float(numpy_gauss)],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_random_state(state: Mapping[str, Any]) -> None:
    """Restores the global random states saved by :func:`random_state`."""
    torch.set_rng_state(state["torch"])
    version, python_state, gauss_next = state["python"]
    random.setstate((version, tuple(python_state), gauss_next))
    kind, keys, position, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), position, has_gauss, gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
