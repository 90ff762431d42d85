"""``--logger {csv, tensorboard, wandb, mlflow}``: the TorchRL logger an example writes its curves to.

Every example script takes ``--logger`` (:func:`add_logger_argument`) and builds its logger with
:func:`make_logger`, through TorchRL's own factory ``torchrl.record.loggers.get_logger``. The
example logs the same scalars under the same names whichever logger it is given (``"<run>/<key>"``,
e.g. ``"tmpo/seed0/reward"``, at the update's step), and each logger writes under ``--out``, offline:

* ``csv`` (the default; no extra package): ``<out>/<experiment>/scalars/<name>.csv``, one
  ``step,value`` row per logged value;
* ``tensorboard`` (package ``tensorboard``): event files in ``<out>/tensorboard/<experiment>/``;
* ``wandb`` (package ``wandb``): an offline run (``offline=True``, ``mode="offline"``) in
  ``<out>/wandb/``, project ``torchrl_tmpo``, named ``<experiment>`` (``wandb sync`` uploads it later);
* ``mlflow`` (package ``mlflow``): a local ``file:`` tracking store ``<out>/mlruns``, experiment
  ``<experiment>``. MLflow accepts only letters, digits and ``_ - . / : `` and spaces in a metric
  name: any other character (e.g. the ``@`` of ``five_modes_flow.py``'s ``method@kernel`` runs) is
  logged as ``_``.

A logger whose package is not installed is refused when the command line is parsed (the message
names the package), before any work.

What ``--resume`` does to each (the :class:`~torchrl_tmpo.experiments.ExperimentCheckpoint` saves
the logger's ``state_dict`` with every checkpoint):

* ``csv``: exact. The checkpoint restores the logger's rows and cuts its files back to them, so a
  killed and resumed run ends with the files of an uninterrupted one (``tests/test_example_resume.py``);
* ``tensorboard``: the resumed run appends a new event file to the same folder. The steps logged
  between the last checkpoint and the kill are logged again (TensorBoard shows the later value
  of a step logged twice);
* ``wandb``: the same offline run continues (TorchRL's ``get_logger(state_dict=...)``: the run id
  saved in ``<out>/checkpoint.pt``, ``resume="must"``); the steps after the last checkpoint are
  logged again;
* ``mlflow``: TorchRL does not resume MLflow runs: the resumed run is a new MLflow run of the
  same experiment, holding the steps from the last checkpoint on.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import os
import re
from pathlib import Path
from typing import Any

from torchrl.record.loggers import Logger, get_logger

from torchrl_tmpo.experiments.experiment_checkpoint import ExperimentCheckpoint

__all__ = ["LOGGER_KINDS", "add_logger_argument", "check_logger_kind", "make_logger"]

LOGGER_KINDS = ("csv", "tensorboard", "wandb", "mlflow")
"""The ``--logger`` choices, in the order ``--help`` lists them (``csv``: the default)."""
# The package each logger needs (None: TorchRL's CSV logger needs nothing more).
_PACKAGES = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
WANDB_PROJECT = "torchrl_tmpo"
_MLFLOW_BAD_CHARACTERS = re.compile(r"[^\w/.\- :]")


def check_logger_kind(kind: str) -> str:
    """``kind`` if it names a logger whose package is installed.

    Raises:
        ValueError: ``kind`` is not one of :data:`LOGGER_KINDS`.
        ImportError: the logger's package is not installed (the message names it).

    Examples:
        >>> check_logger_kind("csv")
        'csv'
        >>> check_logger_kind("neptune")
        Traceback (most recent call last):
        ...
        ValueError: --logger 'neptune': choose one of ['csv', 'tensorboard', 'wandb', 'mlflow'].
    """
    if kind not in _PACKAGES:
        raise ValueError(f"--logger {kind!r}: choose one of {list(LOGGER_KINDS)}.")
    package = _PACKAGES[kind]
    if package is not None and importlib.util.find_spec(package) is None:
        raise ImportError(f"--logger {kind} needs the {package!r} package, which is not installed "
                          f"(pip install {package}); --logger csv needs nothing.")
    return kind


def _logger_argument(value: str) -> str:
    """argparse's ``type`` of ``--logger``: a missing package is a usage error; an unknown name goes to ``choices``."""
    if value not in _PACKAGES:
        return value  # argparse's own "invalid choice" message, with the choices
    try:
        return check_logger_kind(value)
    except ImportError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_logger_argument(parser: argparse.ArgumentParser, *, default: str = "csv") -> None:
    """Adds ``--logger {csv, tensorboard, wandb, mlflow}`` (default ``csv``) to a script's parser.

    A logger whose package is not installed is refused as the command line is parsed (argparse's
    usage error, exit code 2), naming the package.

    Args:
        parser: the script's parser.

    Keyword Args:
        default: the logger without ``--logger``.

    Examples:
        >>> parser = argparse.ArgumentParser()
        >>> add_logger_argument(parser)
        >>> parser.parse_args([]).logger, parser.parse_args(["--logger", "csv"]).logger
        ('csv', 'csv')
    """
    parser.add_argument("--logger", type=_logger_argument, choices=LOGGER_KINDS, default=default,
                        help="where the training curves are logged, offline, under --out (TorchRL's loggers: csv "
                             "needs nothing; tensorboard, wandb and mlflow need their package)")


def _saved_logger_state(out_dir: Path) -> dict[str, Any] | None:
    """The logger state of ``out_dir``'s experiment checkpoint, or None (no checkpoint, or none saved)."""
    from torchrl_tmpo.trainers.checkpoint import load_checkpoint

    path = out_dir / ExperimentCheckpoint.filename
    if not path.is_file():
        return None
    return load_checkpoint(path).get("logger")


def _log_mlflow_scalar(log_scalar, name: str, value: float, step: int | None = None) -> None:
    log_scalar(_MLFLOW_BAD_CHARACTERS.sub("_", name), value, step=step)


def make_logger(args_or_kind: argparse.Namespace | str, out_dir: str | os.PathLike, experiment_name: str, *,
                resume: bool | None = None) -> Logger:
    """The TorchRL logger ``--logger`` names, writing offline under ``out_dir`` (see the module docstring).

    Args:
        args_or_kind: the parsed command line (its ``logger``, and its ``resume`` when it has one),
            or a logger kind (one of :data:`LOGGER_KINDS`).
        out_dir: the example's ``--out``.
        experiment_name: the experiment's name (the CSV folder, the TensorBoard run, the W&B run's
            name, the MLflow experiment).

    Keyword Args:
        resume: whether the run resumes from ``out_dir``'s checkpoint (default: ``args.resume``, or
            False for a kind). Only W&B reads it: it continues the run the checkpoint names.

    Returns:
        The logger, for :class:`~torchrl_tmpo.experiments.ExperimentCheckpoint` and ``log_scalar``.

    Raises:
        ValueError: an unknown kind.
        ImportError: the logger's package is not installed (the message names it).

    Examples:
        >>> import tempfile
        >>> parser = argparse.ArgumentParser()
        >>> add_logger_argument(parser)
        >>> out = Path(tempfile.mkdtemp())
        >>> logger = make_logger(parser.parse_args([]), out, "demo")
        >>> logger.log_scalar("tmpo/seed0/reward", 0.5, step=0)
        >>> logger.log_scalar("tmpo/seed0/reward", 0.75, step=1)
        >>> [path.relative_to(out).as_posix() for path in out.glob("**/*.csv")]
        ['demo/scalars/tmpo/seed0/reward.csv']
        >>> (out / "demo" / "scalars" / "tmpo" / "seed0" / "reward.csv").read_text()
        '0,0.5\\n1,0.75\\n'
    """
    if isinstance(args_or_kind, str):
        kind, resume = args_or_kind, bool(resume)
    else:
        kind = getattr(args_or_kind, "logger", "csv")
        resume = bool(getattr(args_or_kind, "resume", False)) if resume is None else resume
    kind = check_logger_kind(kind)
    out_dir = Path(out_dir)
    if kind == "csv":  # what the examples built before --logger: CSVLogger(exp_name, log_dir=out)
        return get_logger("csv", str(out_dir), experiment_name)
    if kind == "tensorboard":
        return get_logger("tensorboard", str(out_dir / "tensorboard"), experiment_name)
    if kind == "wandb":
        saved = _saved_logger_state(out_dir) if resume else None
        if saved is not None and not saved.get("local", {}).get("id"):
            saved = None  # the checkpoint was written with another logger: a new run
        wandb_kwargs = {"offline": True, "mode": "offline", "project": WANDB_PROJECT}
        return get_logger("wandb", str(out_dir), experiment_name, state_dict=saved, wandb_kwargs=wandb_kwargs)
    logger = get_logger("mlflow", str(out_dir / "mlruns"), experiment_name)
    logger.log_scalar = functools.partial(_log_mlflow_scalar, logger.log_scalar)
    return logger
