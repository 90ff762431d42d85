"""What every example script writes: its configuration and its metrics, atomically."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from torchrl_tmpo.trainers.checkpoint import CHECKPOINT_ARGUMENTS, atomic_file

__all__ = ["script_config", "write_json"]


def script_config(args: argparse.Namespace) -> dict[str, Any]:
    """A script's arguments as JSON-ready data, without the ones that only steer execution.

    Paths become strings; ``--resume`` and the checkpoint cadence are left out, so that a
    resumed run records the same configuration as an uninterrupted one.

    Examples:
        >>> script_config(argparse.Namespace(out=Path("runs/x"), seed=0, resume=True))
        {'out': 'runs/x', 'seed': 0}
    """
    return {key: str(value) if isinstance(value, Path) else value
            for key, value in vars(args).items() if key not in CHECKPOINT_ARGUMENTS}


def write_json(path: str | os.PathLike, data: Any, *, indent: int = 1) -> Path:
    """Writes ``data`` as JSON atomically (:func:`~torchrl_tmpo.trainers.checkpoint.atomic_file`).

    Examples:
        >>> import tempfile
        >>> path = write_json(Path(tempfile.mkdtemp()) / "metrics.json", {"reward": 0.5})
        >>> json.loads(path.read_text())
        {'reward': 0.5}
    """
    with atomic_file(path, "w") as file:
        file.write(json.dumps(data, indent=indent))
    return Path(path)
