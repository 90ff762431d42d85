"""Training in several processes under ``torchrun``: whole groups per rank, the loss under DDP.

The pattern (``examples/t2i_digits_torchrun.py`` runs it)::

    run = init_distributed()                       # reads torchrun's RANK / WORLD_SIZE / LOCAL_RANK
    prompts = shard_contexts(all_prompts, run)     # this rank's contexts: whole groups never span ranks
    generator = torch.Generator().manual_seed(rank_seed(seed, run.rank))   # its own noise stream
    loss = distributed_loss(TrajectoryMatchingLoss(...), run)             # DDP: gradients averaged
    ...train_step(loss, optimizer, batch)...       # every rank steps on the same averaged gradient
    if run.is_main: ...write metrics, logs and checkpoints...
    close_distributed(run)

Why it is exact: the losses average over the groups of a batch, DDP averages the gradients over
the ranks, and every rank holds the same number of groups (``shard_contexts`` refuses otherwise):
the averaged gradient is the one of a single process whose batch is the union of the ranks'
batches. What differs from that single process is what a loss computes over its whole batch rather
than per group: ``kl_budget_scope="batch"`` solves one temperature per rank (``"group"`` is
rank-invariant), the mean over *informative* groups weighs the ranks equally even when their
informative counts differ, and ``FlowGRPOLoss(kl_target=...)`` adapts its coefficient on each rank's
own KL measurement. Without torchrun every function here is the one-process identity.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

__all__ = ["DistributedRun", "close_distributed", "distributed_loss", "full_state_dict", "gather_objects",
           "init_distributed", "load_full_state_dict", "rank_seed", "shard_contexts", "shard_transformer",
           "unwrap_loss"]


@dataclass(frozen=True)
class DistributedRun:
    """Where this process stands: its rank among ``world_size`` processes, its device, the backend.

    ``backend`` is ``None`` for one process without a process group.
    """

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str | None

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes metrics, logs and checkpoints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.backend is not None


def init_distributed(device: torch.device | str | None = None, *, backend: str | None = None) -> DistributedRun:
    """Joins torchrun's process group when launched by it (``WORLD_SIZE`` > 1); else one process.

    Args:
        device: ``cuda`` (each rank takes ``cuda:LOCAL_RANK``) or ``cpu``; None: cuda when available.
        backend: the process-group backend; None: ``nccl`` on cuda, ``gloo`` on cpu.

    Returns:
        The :class:`DistributedRun` of this process.

    Raises:
        ValueError: torchrun's environment is incomplete, or cuda is asked for a rank without a GPU.

    Examples:
        >>> run = init_distributed("cpu")   # not under torchrun: one process
        >>> run.rank, run.world_size, run.is_main, run.distributed
        (0, 1, True, False)
    """
    device = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistributedRun(0, 1, 0, device, None)
    missing = [name for name in ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT") if name not in os.environ]
    if missing:
        raise ValueError(f"WORLD_SIZE={world_size} but {missing} are not set: launch with torchrun --nproc_per_node N.")
    rank, local_rank = int(os.environ["RANK"]), int(os.environ["LOCAL_RANK"])
    if device.type == "cuda":
        if local_rank >= torch.cuda.device_count():
            raise ValueError(f"LOCAL_RANK={local_rank} but this machine has {torch.cuda.device_count()} GPU(s): "
                             "use --nproc_per_node <= the GPU count, or --device cpu.")
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    backend = backend or ("nccl" if device.type == "cuda" else "gloo")
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return DistributedRun(rank, world_size, local_rank, device, backend)


def close_distributed(run: DistributedRun) -> None:
    """Leaves the process group (after a last barrier); nothing for one process."""
    if run.distributed and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def rank_seed(seed: int, rank: int) -> int:
    """A seed for rank ``rank`` of run seed ``seed``: independent streams for every (seed, rank) pair.

    ``numpy.random.SeedSequence`` mixes the pair, so no two pairs share a stream (``1000 * seed + rank``
    would give seed 0 rank 1000 and seed 1 rank 0 the same one).

    Examples:
        >>> rank_seed(0, 0) != rank_seed(0, 1) and rank_seed(0, 1) != rank_seed(1, 0)
        True
        >>> rank_seed(3, 1) == rank_seed(3, 1)
        True
    """
    return int(np.random.SeedSequence([int(seed), int(rank)]).generate_state(1, dtype=np.uint32)[0])


def shard_contexts(contexts: torch.Tensor | Sequence, run: DistributedRun) -> torch.Tensor | Sequence:
    """This rank's contexts (every ``world_size``-th, from ``rank``): whole groups, the same count per rank.

    Raises:
        ValueError: the contexts do not split evenly over the ranks (DDP's average would then weigh a
            rank's groups more than another's: the result would not be one process's over the union).

    Examples:
        >>> run = DistributedRun(rank=1, world_size=2, local_rank=1, device=torch.device("cpu"), backend="gloo")
        >>> shard_contexts(torch.arange(10), run)
        tensor([1, 3, 5, 7, 9])
    """
    if len(contexts) % run.world_size:
        raise ValueError(f"{len(contexts)} contexts do not split evenly over {run.world_size} ranks: give a multiple "
                         f"of the world size (or change --nproc_per_node).")
    return contexts[run.rank::run.world_size]


def distributed_loss(loss_module: nn.Module, run: DistributedRun) -> nn.Module:
    """The loss under ``DistributedDataParallel`` when distributed (gradients averaged over ranks); else itself.

    DDP broadcasts rank 0's parameters and buffers at construction, so every rank starts from the
    same weights. :func:`~torchrl_tmpo.trainers.train_step` accepts the wrapped loss (it calls the
    inner loss's ``after_batch``); reach the loss itself with :func:`unwrap_loss`.

    Examples:
        >>> from torchrl_tmpo.objectives import TrajectoryMatchingLoss
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> loss = TrajectoryMatchingLoss(GaussianStepActor(event_dim=2))
        >>> distributed_loss(loss, init_distributed("cpu")) is loss   # one process: unchanged
        True
    """
    if not run.distributed:
        return loss_module
    device_ids = [run.device.index] if run.device.type == "cuda" else None
    return DistributedDataParallel(loss_module, device_ids=device_ids)


def unwrap_loss(loss_module: nn.Module) -> nn.Module:
    """The loss inside a ``DistributedDataParallel`` (the module itself otherwise).

    Examples:
        >>> layer = nn.Linear(2, 2)
        >>> unwrap_loss(layer) is layer
        True
    """
    return loss_module.module if isinstance(loss_module, DistributedDataParallel) else loss_module


def gather_objects(value: Any, run: DistributedRun) -> list[Any]:
    """Every rank's ``value``, in rank order, on every rank (``[value]`` for one process).

    For small plain data (a collector's ``state_dict``, per-rank metrics): it goes through
    ``all_gather_object``, between the processes of this run only.

    Examples:
        >>> gather_objects({"iteration": 3}, init_distributed("cpu"))
        [{'iteration': 3}]
    """
    if not run.distributed:
        return [value]
    gathered: list[Any] = [None] * run.world_size
    dist.all_gather_object(gathered, value)
    return gathered


def shard_transformer(network: nn.Module, run: DistributedRun) -> nn.Module:
    """FSDP2 (``fully_shard``): every transformer block, then ``network`` itself, sharded over the ranks.

    The blocks are the elements of the ``nn.ModuleList`` s whose name ends in ``blocks`` (diffusers'
    ``transformer_blocks`` / ``single_transformer_blocks``). Shard the module whose ``forward`` the policy
    calls (a :class:`~torchrl_tmpo.modules.FlowSampler`'s ``velocity_net``): FSDP gathers a root's
    parameters in its ``forward``, which ``log_prob`` and ``sample`` call. Gradients are averaged over the
    ranks (reduce-scatter), as DDP averages them; use no DDP wrapper on top. One process: unchanged.

    Examples:
        >>> network = nn.Sequential(nn.Linear(2, 2))
        >>> shard_transformer(network, init_distributed("cpu")) is network
        True
    """
    if not run.distributed:
        return network
    from torch.distributed.fsdp import fully_shard

    for name, module in network.named_modules():
        if isinstance(module, nn.ModuleList) and name.split(".")[-1].endswith("blocks"):
            for block in module:
                fully_shard(block)
    fully_shard(network)
    return network


def full_state_dict(module: nn.Module, optimizer: torch.optim.Optimizer | None = None) -> dict[str, Any]:
    """The unsharded, CPU state of ``module`` (and ``optimizer``): what rank 0 saves. Every rank must call it.

    For a module without sharded (``DTensor``) parameters, its ``state_dict`` (and the optimizer's).

    Examples:
        >>> layer = nn.Linear(2, 1)
        >>> sorted(full_state_dict(layer)["model"])
        ['bias', 'weight']
    """
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict, get_optimizer_state_dict

    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    state = {"model": get_model_state_dict(module, options=options)}
    if optimizer is not None:
        state["optimizer"] = get_optimizer_state_dict(module, optimizer, options=options)
    return state


def load_full_state_dict(module: nn.Module, state: dict[str, Any], optimizer: torch.optim.Optimizer | None = None
                         ) -> None:
    """Loads :func:`full_state_dict` into a sharded (or plain) ``module`` and ``optimizer``, on every rank."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict, set_optimizer_state_dict

    options = StateDictOptions(full_state_dict=True)
    set_model_state_dict(module, state["model"], options=options)
    if optimizer is not None:
        set_optimizer_state_dict(module, optimizer, state["optimizer"], options=options)
