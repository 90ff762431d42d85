"""One named training run that resumes exactly: an update per collected batch, checkpointed and logged.

The training loop the example scripts share: each batch a collector yields gets
:func:`~torchrl_tmpo.trainers.train_step`, one row of metrics in the run's curve and
in a TorchRL logger, and a progress save in an
:class:`~torchrl_tmpo.experiments.ExperimentCheckpoint`; a killed run, restarted
with the same objects built the same way, continues from its last save and ends as an
uninterrupted one would.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase
from torch import nn
from tqdm import tqdm

from torchrl_tmpo.experiments.device import to_device
from torchrl_tmpo.experiments.experiment_checkpoint import ExperimentCheckpoint
from torchrl_tmpo.trainers.loop import train_step
from torchrl_tmpo.trainers.replay import replay_train_step

__all__ = ["train_with_checkpoints"]


class _ResumableCollector(Protocol):
    """What the loop needs from a collector (this library's and TorchRL's have it)."""

    def __iter__(self) -> Iterator[TensorDictBase]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state_dict: dict) -> None: ...


def train_with_checkpoints(
    run: str,
    loss_module: nn.Module,
    optimizer: torch.optim.Optimizer,
    collector: _ResumableCollector,
    *,
    iterations: int,
    checkpoint: ExperimentCheckpoint,
    batch_metrics: Callable[[TensorDictBase, TensorDictBase], Mapping[str, float]],
    num_epochs: int = 1,
    logger=None,
    description: str | None = None,
    progress_postfix: Callable[[Mapping[str, float], float], Mapping[str, Any]] | None = None,
    replay_buffer=None,
    device: torch.device | str | None = None,
) -> list[dict[str, float]]:
    """Trains ``loss_module`` on every batch of ``collector``, resuming ``run`` from ``checkpoint``.

    If ``checkpoint`` holds progress of ``run`` (a resumed experiment), the loss module's,
    the optimizer's and the collector's states and the curve so far are loaded from it, then
    the global random states (after the caller built its objects, since building draws from
    the global generator). After every update the progress is offered to
    :meth:`~torchrl_tmpo.experiments.ExperimentCheckpoint.save_progress` (which saves
    every ``checkpoint.every`` updates) as ``{"loss", "optimizer", "collector", "curve"}``.

    Each update's row is ``batch_metrics(batch, losses)``, with ``losses`` the output of
    :func:`~torchrl_tmpo.trainers.train_step` (``losses["loss"]``: the summed objective);
    it is appended to the curve and each entry is logged as ``f"{run}/{key}"`` at step
    ``iteration`` (0-based). Rows are plain floats, so the curve checkpoints as plain data.

    Args:
        run: the run's name in the checkpoint and the logger, e.g. ``"tmpo/seed0"``.
        loss_module: the loss, e.g. from :func:`~torchrl_tmpo.experiments.method_loss`.
        optimizer: over ``loss_module.parameters()``.
        collector: yields the run's batches and stops after the last one (e.g. a
            ``GroupedCollector`` with ``total_groups = iterations * groups_per_batch``); it has
            ``state_dict`` / ``load_state_dict``.

    Keyword Args:
        iterations: the run's length in updates, the number of batches the collector yields
            in all (the progress bar's total; the collector decides when the run ends).
        checkpoint: the experiment's checkpoint.
        batch_metrics: ``(batch, losses) -> {name: float}``, the update's row.
        num_epochs: optimizer steps per batch (``train_step``'s ``num_epochs``).
        logger: a TorchRL logger (``log_scalar``), or None.
        description: the progress bar's label (default: ``run``).
        progress_postfix: ``(row, seconds) -> {label: value}`` shown after the progress bar,
            with ``seconds`` the update's wall time (train step and row); None shows nothing.
        replay_buffer: a buffer of past groups (:func:`~torchrl_tmpo.trainers.group_replay_buffer`):
            each update then trains on the fresh groups plus groups replayed from it
            (:func:`~torchrl_tmpo.trainers.replay_train_step`), and the buffer's state (its groups
            and its sampler's generator) is checkpointed with the run. None: on-policy updates.
        device: move each collected batch to this device before the update (the loss module's,
            ``--device``; a collector for a CPU simulator yields CPU batches); ``batch_metrics``
            then reads the moved batch. None, or the batch's own device: the batch as collected.

    Returns:
        The curve: one row per update, those restored from the checkpoint included.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_tmpo.collectors import IndependentGroupCollector
        >>> from torchrl_tmpo.objectives import TrajectoryMatchingLoss
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> actor = GaussianStepActor(event_dim=2)
        >>> loss = TrajectoryMatchingLoss(actor)
        >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=2, group_size=4,
        ...                                       contexts=torch.zeros(2, 2), total_groups=6,
        ...                                       sample_kwargs={"num_steps": 3})
        >>> checkpoint = ExperimentCheckpoint(Path(tempfile.mkdtemp()), every=2)
        >>> curve = train_with_checkpoints("tmpo/seed0", loss, torch.optim.Adam(loss.parameters()), collector,
        ...                                iterations=3, checkpoint=checkpoint,
        ...                                batch_metrics=lambda batch, losses: {"loss": losses["loss"].item()})
        >>> len(curve), list(curve[0]), checkpoint.progress("tmpo/seed0")["iteration"]
        (3, ['loss'], 2)
    """
    curve, start = [], 0
    if (saved := checkpoint.progress(run)) is not None:
        state, start = saved["state"], saved["iteration"]
        loss_module.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        collector.load_state_dict(state["collector"])
        if replay_buffer is not None:
            replay_buffer.load_state_dict(state["replay_buffer"])
        curve = state["curve"]
        checkpoint.restore_random_state(run)
    progress = tqdm(collector, total=iterations, initial=start, desc=description or run, leave=False, disable=None)
    for iteration, batch in enumerate(progress, start):
        update_started = time.perf_counter()
        if device is not None:
            batch = to_device(batch, device)
        if replay_buffer is None:
            losses = train_step(loss_module, optimizer, batch, num_epochs=num_epochs)
        else:
            losses = replay_train_step(loss_module, optimizer, batch, replay_buffer, num_epochs=num_epochs)
        row = dict(batch_metrics(batch, losses))
        curve.append(row)
        if logger is not None:
            for key, value in row.items():
                logger.log_scalar(f"{run}/{key}", value, step=iteration)
        if progress_postfix is not None:
            progress.set_postfix(dict(progress_postfix(row, time.perf_counter() - update_started)))
        checkpoint.save_progress(run, iteration + 1, lambda: {
            "loss": loss_module.state_dict(), "optimizer": optimizer.state_dict(), "collector": collector.state_dict(),
            "curve": curve, **({} if replay_buffer is None else {"replay_buffer": replay_buffer.state_dict()})})
    return curve
