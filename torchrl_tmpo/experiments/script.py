"""What every example script writes: its configuration and its metrics, atomically."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from collections.abc import Sequence
from typing import Any

import torch

from torchrl_tmpo.checks import atomic_file
from torchrl_tmpo.experiments.experiment_checkpoint import CHECKPOINT_ARGUMENTS

__all__ = ["add_script_arguments", "new_figure", "save_figure", "script_config", "seed_statistics", "write_json"]

# What script_config leaves out: how a run is executed and where it logs, not what it computes.
EXECUTION_ARGUMENTS = (*CHECKPOINT_ARGUMENTS, "logger")


def add_script_arguments(parser: argparse.ArgumentParser, **arguments: Any) -> None:
    """Adds ``--<name>`` for each keyword, in order; the type is the default's.

    A value is the default (``int``, ``float``, ``str`` or ``Path``), or ``(default, help)``, or
    ``(default, help, type)`` where the default alone does not tell the type (``None``).
    Underscores become dashes (``group_size`` is ``--group-size``).

    Examples:
        >>> parser = argparse.ArgumentParser()
        >>> add_script_arguments(parser, out=Path("runs/x"), groups=(8, "G, groups per batch"),
        ...                      lr=3e-4, seeds=(None, "how many seeds", int))
        >>> args = parser.parse_args(["--groups", "4", "--seeds", "2"])
        >>> args.out, args.groups, args.lr, args.seeds
        (PosixPath('runs/x'), 4, 0.0003, 2)
    """
    for name, value in arguments.items():
        default, help_text, kind = (*value, None)[:3] if isinstance(value, tuple) else (value, None, None)
        kind = kind or type(default)
        if kind is type(None) or kind is bool:
            raise TypeError(f"{name}: give (default, help, type) for a default of {default!r}.")
        parser.add_argument(f"--{name.replace('_', '-')}", type=Path if issubclass(kind, Path) else kind,
                            default=default, help=help_text)


def script_config(args: argparse.Namespace) -> dict[str, Any]:
    """A script's arguments as JSON-ready data, without the ones that only steer execution.

    Paths and devices (alone or in a list, as ``nargs="+"`` gives them) become strings (``--device`` is recorded: the numbers of a GPU run differ
    from a CPU run's); ``--resume``, the checkpoint cadence and ``--logger`` (where the curves
    are logged) are left out, so that a resumed run, or one logged elsewhere, records the same
    configuration as an uninterrupted one.

    Examples:
        >>> import torch
        >>> script_config(argparse.Namespace(out=Path("runs/x"), seed=0, resume=True, logger="csv"))
        {'out': 'runs/x', 'seed': 0}
        >>> script_config(argparse.Namespace(device=torch.device("cpu"), dtype="float32"))
        {'device': 'cpu', 'dtype': 'float32'}
        >>> script_config(argparse.Namespace(policies=[Path("runs/a"), Path("runs/b")]))
        {'policies': ['runs/a', 'runs/b']}
    """
    def plain(value):
        if isinstance(value, (Path, torch.device)):
            return str(value)
        if isinstance(value, (list, tuple)):
            return [plain(item) for item in value]
        return value

    return {key: plain(value) for key, value in vars(args).items() if key not in EXECUTION_ARGUMENTS}


def write_json(path: str | os.PathLike, data: Any, *, indent: int = 1) -> Path:
    """Writes ``data`` as JSON atomically (:func:`~torchrl_tmpo.checks.atomic_file`).

    Examples:
        >>> import tempfile
        >>> path = write_json(Path(tempfile.mkdtemp()) / "metrics.json", {"reward": 0.5})
        >>> json.loads(path.read_text())
        {'reward': 0.5}
    """
    with atomic_file(path, "w") as file:
        file.write(json.dumps(data, indent=indent))
    return Path(path)


def seed_statistics(values: Sequence[float | None]) -> dict[str, Any]:
    """Mean and spread over seeds, as the examples report them in ``metrics.json``.

    The spread is the population standard deviation (``unbiased=False``: a single seed has
    spread 0, not NaN). ``per_seed`` holds the values as floats. Where any value is None (a
    row without that metric) mean and spread are None too.

    Args:
        values: one value per seed.

    Returns:
        ``{"mean": ..., "std": ..., "per_seed": [...]}``.

    Examples:
        >>> seed_statistics([0.5, 1.0, 1.5])
        {'mean': 1.0, 'std': 0.408248290463863, 'per_seed': [0.5, 1.0, 1.5]}
        >>> seed_statistics([2])["std"], seed_statistics([None, 1.0])["mean"]
        (0.0, None)
    """
    if any(value is None for value in values):
        return {"mean": None, "std": None, "per_seed": list(values)}
    tensor = torch.tensor(values, dtype=torch.float64)
    return {"mean": tensor.mean().item(), "std": tensor.std(unbiased=False).item(), "per_seed": tensor.tolist()}


def new_figure(*grid: int, figsize: tuple[float, float], squeeze: bool = True):
    """A figure and its axes (``Figure.subplots(*grid)``) without pyplot's global state: a library does not
    choose the user's matplotlib backend. Save it with :func:`save_figure`.

    Examples:
        >>> figure, axes = new_figure(1, 2, figsize=(4, 2))
        >>> len(axes), type(figure).__name__
        (2, 'Figure')
    """
    from matplotlib.figure import Figure

    figure = Figure(figsize=figsize)
    return figure, figure.subplots(*grid, squeeze=squeeze)


def save_figure(figure, path: str | os.PathLike, *, dpi: int = 120) -> Path:
    """Lays out a matplotlib figure, writes it atomically (format from the suffix) and closes it.

    Examples:
        >>> import tempfile
        >>> import matplotlib
        >>> matplotlib.use("Agg")
        >>> import matplotlib.pyplot as plt
        >>> figure, axis = plt.subplots()
        >>> _ = axis.plot([0, 1], [1, 0])
        >>> path = save_figure(figure, Path(tempfile.mkdtemp()) / "line.png")
        >>> path.read_bytes()[:4], plt.fignum_exists(figure.number)
        (b'\\x89PNG', False)
    """
    import matplotlib.pyplot as plt

    path = Path(path)
    figure.tight_layout()
    with atomic_file(path, "wb") as file:
        figure.savefig(file, format=path.suffix.lstrip(".") or "png", dpi=dpi)
    plt.close(figure)
    return path
