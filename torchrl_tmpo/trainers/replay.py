"""Off-policy training from a TorchRL ``ReplayBuffer`` of past trajectory groups.

One item of the buffer is one group: the leading ``[G]`` dimension of a grouped
trajectory-group batch (its ``transitions`` ``[G, U]``, rewards ``[G, K]``, paths
``[G, K, L]``, ...). A loss whose fixed point does not depend on the sampling policy, such as
:class:`~torchrl_tmpo.objectives.TrajectoryBalanceLoss`, trains on the fresh groups and on
groups that older policies sampled alike, with no importance weight.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer

from torchrl_tmpo.checks import check_integer
from torchrl_tmpo.trainers.loop import train_step

__all__ = ["group_replay_buffer", "replay_train_step"]


def group_replay_buffer(
    capacity: int,
    groups_per_sample: int,
    *,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> ReplayBuffer:
    """A TorchRL ``ReplayBuffer`` of trajectory groups, sampled reproducibly.

    A ``LazyTensorStorage`` of ``capacity`` groups (the oldest are overwritten first) and
    TorchRL's ``RandomSampler`` (uniform, with replacement), drawing ``groups_per_sample``
    groups per ``sample()``. Its draws come from a ``torch.Generator`` of its own, so they
    depend on the seed alone, not on torch's global random state. ``buffer.state_dict()``
    holds the stored groups, the write cursor and that generator's state as tensors and plain
    data (a checkpoint of :func:`~torchrl_tmpo.trainers.save_checkpoint` loads it with
    ``weights_only=True``); ``load_state_dict`` on a fresh buffer of the same capacity resumes
    the same draws.

    Args:
        capacity: how many groups the buffer keeps (>= 1).
        groups_per_sample: groups per ``sample()`` (>= 1).

    Keyword Args:
        seed: seeds the buffer's own generator. Give ``seed`` or ``generator``; with neither,
            the generator is seeded from torch's global random state.
        generator: a CPU ``torch.Generator`` the buffer uses (and advances).
        device: where the groups are stored (default the CPU).

    Returns:
        The ``torchrl.data.ReplayBuffer``.

    Raises:
        TypeError: if a size is not an integer, or ``generator`` is not a ``torch.Generator``.
        ValueError: if a size is < 1, or both ``seed`` and ``generator`` are given.

    Examples:
        >>> from torchrl_tmpo.trainers import load_checkpoint, save_checkpoint
        >>> import tempfile, pathlib
        >>> buffer = group_replay_buffer(capacity=8, groups_per_sample=3, seed=0)
        >>> _ = buffer.extend(TensorDict({"reward": torch.arange(5.0).unsqueeze(-1).expand(5, 4)}, [5]))
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "replay.pt"
        >>> save_checkpoint({"replay": buffer.state_dict()}, path)
        >>> first = buffer.sample()["reward"][:, 0]
        >>> resumed = group_replay_buffer(capacity=8, groups_per_sample=3, seed=123)
        >>> resumed.load_state_dict(load_checkpoint(path)["replay"])
        >>> len(resumed), torch.equal(resumed.sample()["reward"][:, 0], first)
        (5, True)
    """
    capacity = check_integer("capacity", capacity, minimum=1)
    groups_per_sample = check_integer("groups_per_sample", groups_per_sample, minimum=1)
    if seed is not None and generator is not None:
        raise ValueError("give seed or generator, not both.")
    if generator is None:
        seed = check_integer("seed", seed) if seed is not None else int(torch.randint(2**62, ()).item())
        generator = torch.Generator().manual_seed(seed)
    elif not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}.")
    return ReplayBuffer(
        storage=LazyTensorStorage(capacity, device=device),
        sampler=RandomSampler(),
        batch_size=groups_per_sample,
        generator=generator,
    )


def _leaf_layout(td: TensorDictBase) -> dict:
    """``{key: (per-group shape, dtype)}`` of every leaf of a TensorDict whose first dim is the groups."""
    return {key: (tuple(value.shape[1:]), value.dtype)
            for key, value in td.items(include_nested=True, leaves_only=True)}


def _check_fits(batch: TensorDictBase, replay_buffer: ReplayBuffer) -> None:
    """The batch's groups must hold the entries, per-group shapes and dtypes of the stored ones."""
    if len(replay_buffer) == 0:
        return
    stored = _leaf_layout(replay_buffer.storage[0:1])
    fresh = _leaf_layout(batch)
    if stored.keys() != fresh.keys():
        missing, extra = sorted(map(str, stored.keys() - fresh.keys())), sorted(map(str, fresh.keys() - stored.keys()))
        raise ValueError(
            f"the batch's groups do not hold the entries the replay buffer stores: missing {missing}, extra {extra}. "
            "Every batch extending one buffer needs the same entries (a loss reading reference log-densities "
            "caches them on every batch here)."
        )
    for key, (shape, dtype) in fresh.items():
        if (shape, dtype) != stored[key]:
            stored_shape, stored_dtype = stored[key]
            raise ValueError(
                f"the batch's groups hold {key!r} of per-group shape {shape} ({dtype}), but the replay buffer stores "
                f"{stored_shape} ({stored_dtype}): every group of one buffer needs the same U, K, L and event shape. "
                "Pad the batches to one layout, or use one buffer per layout."
            )


def replay_train_step(
    loss_module: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: TensorDictBase,
    replay_buffer: ReplayBuffer,
    *,
    num_epochs: int = 1,
    max_grad_norm: float | None = None,
) -> TensorDict:
    """:func:`~torchrl_tmpo.trainers.train_step` on a fresh batch and groups replayed from older ones.

    1. When the loss reads reference log-densities, they are cached on the fresh batch
       (``loss_module.cache_reference_log_prob(batch)``, in place), so the stored groups carry
       them and are never rescored by the reference.
    2. ``replay_buffer.sample()`` draws past groups, from what the buffer held *before* this
       batch (none on the first call): a fresh group is never counted twice.
    3. The buffer is extended with the fresh groups (the oldest are overwritten when full).
    4. ``train_step`` runs on the fresh groups followed by the replayed ones
       (``torch.cat`` along the groups).

    The loss is duck-typed (any module with this library's loss interface, TorchRL's
    ``LossModule`` included): a loss whose fixed point depends on the sampling policy (e.g. the
    trajectory-matching loss's ``"anchored"`` target, which reweights by the recorded
    log-densities) sees the replayed groups' own recorded log-densities.

    Args:
        loss_module: e.g. :class:`~torchrl_tmpo.objectives.TrajectoryBalanceLoss`.
        optimizer: over ``loss_module.parameters()``.
        batch: a grouped trajectory-group TensorDict of batch ``[G]`` (not the flat layout).
        replay_buffer: e.g. from :func:`group_replay_buffer`; one item per group.
        num_epochs: optimizer steps on the combined batch (>= 1).
        max_grad_norm: clip the gradient norm to this value (None: no clipping).

    Returns:
        ``train_step``'s output (the detached losses of the last epoch, ``"loss"`` and
        ``"grad_norm"``), with ``"replayed_groups"``, how many replayed groups it trained on.

    Raises:
        ValueError: if the batch is not ``[G]``, is a flat layout, or its groups hold other
            entries, per-group shapes or dtypes than the stored ones (naming the entry and both
            shapes).

    Examples:
        >>> import copy
        >>> from torchrl_tmpo.collectors import IndependentGroupCollector
        >>> from torchrl_tmpo.objectives import TrajectoryBalanceLoss
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> actor = GaussianStepActor(event_dim=2)
        >>> loss = TrajectoryBalanceLoss(actor, copy.deepcopy(actor), beta=1.0)
        >>> optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
        >>> buffer = group_replay_buffer(capacity=16, groups_per_sample=4, seed=0)
        >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=2, group_size=4,
        ...                                       contexts=torch.zeros(2, 2), total_groups=6, seed=0,
        ...                                       sample_kwargs={"num_steps": 3})
        >>> [int(replay_train_step(loss, optimizer, batch, buffer)["replayed_groups"]) for batch in collector]
        [0, 4, 4]
        >>> len(buffer), "reference_log_prob" in buffer.storage[0]["transitions"].keys()
        (6, True)
    """
    if batch.batch_dims != 1:
        raise ValueError(
            f"replay_train_step needs a grouped batch of batch [G] (one buffer item per group), got batch "
            f"{tuple(batch.batch_size)}."
        )
    keys = getattr(loss_module, "tensor_keys", None)
    group_id = getattr(keys, "group_id", None)
    if group_id is not None and group_id in batch.keys(True):
        raise ValueError(
            f"replay_train_step stores groups, but the batch is a flat layout (one row per trajectory, with "
            f"{group_id!r}): regroup it once with torchrl_tmpo.data.group_by_id."
        )
    # Duck-typed: this library's losses say whether they read the reference (objectives is not imported here).
    if getattr(loss_module, "reads_reference_log_prob", False):
        loss_module.cache_reference_log_prob(batch)
    _check_fits(batch, replay_buffer)
    replayed = replay_buffer.sample() if len(replay_buffer) > 0 else None
    replay_buffer.extend(batch)
    if replayed is not None:
        if batch.device is not None:
            replayed = replayed.to(batch.device)
        batch = torch.cat([batch, replayed], 0)
    out = train_step(loss_module, optimizer, batch, num_epochs=num_epochs, max_grad_norm=max_grad_norm)
    out.set("replayed_groups", torch.tensor(0 if replayed is None else replayed.batch_size[0]))
    return out
