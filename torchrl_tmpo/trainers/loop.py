"""One optimization step on a collected batch, for any loss of this library (or TorchRL's)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_tmpo.trainers.distributed import unwrap_loss

__all__ = ["total_loss", "train_step"]


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """The sum of every ``loss_*`` entry of a loss module's output (TorchRL's convention).

    Summing all of them keeps terms such as ``loss_kl_to_ref`` in the objective; picking
    one key by hand silently drops them.

    Raises:
        KeyError: if the output has no ``loss_*`` entry.

    Examples:
        >>> total_loss(TensorDict({"loss_tm": torch.tensor(1.0), "loss_kl_to_ref": torch.tensor(0.5),
        ...                        "kl": torch.tensor(9.0)}, []))
        tensor(1.5000)
    """
    terms = [value for key, value in losses.items() if isinstance(key, str) and key.startswith("loss_")]
    if not terms:
        raise KeyError(f"the loss output has no 'loss_*' entry; its entries are {sorted(losses.keys())}.")
    return torch.stack([term.float() if term.dtype in (torch.float16, torch.bfloat16) else term
                        for term in terms]).sum()


def train_step(
    loss_module: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: TensorDictBase,
    *,
    num_epochs: int = 1,
    max_grad_norm: float | None = None,
) -> TensorDict:
    """``num_epochs`` gradient steps on one collected batch, on the sum of its ``loss_*`` terms.

    With ``num_epochs > 1`` the batch is reused PPO-style: the losses compare the current
    policy with the log-densities recorded at collection (and, with a ``trust_region``, with
    the behaviour moments that the first forward caches in the batch, before any update).
    After the epochs, the loss's ``after_batch()`` hook runs once when it has one (the
    per-batch controllers of this library's losses, e.g. ``FlowGRPOLoss(kl_target=...)``);
    any other loss module (TorchRL's included) is trained the same way without it. A loss wrapped in
    ``DistributedDataParallel`` (:func:`~torchrl_tmpo.trainers.distributed_loss`) steps on the
    gradient averaged over the ranks, and its inner loss's ``after_batch()`` runs.

    Args:
        loss_module: e.g. :class:`~torchrl_tmpo.objectives.TrajectoryMatchingLoss`.
        optimizer: over ``loss_module.parameters()``.
        batch: a trajectory-group TensorDict.
        num_epochs: optimizer steps on this batch (>= 1).
        max_grad_norm: clip the gradient norm to this value (None: no clipping).

    Returns:
        The detached loss output of the last epoch, with ``"loss"`` (the summed objective)
        and ``"grad_norm"`` (before clipping) added.

    Examples:
        >>> from torchrl_tmpo.objectives import TrajectoryMatchingLoss
        >>> from torchrl_tmpo.collectors import IndependentGroupCollector
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> actor = GaussianStepActor(event_dim=2)
        >>> loss = TrajectoryMatchingLoss(actor)
        >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=2, group_size=4,
        ...                                       contexts=torch.zeros(2, 2), sample_kwargs={"num_steps": 3})
        >>> batch = next(iter(collector))
        >>> out = train_step(loss, torch.optim.Adam(loss.parameters()), batch, num_epochs=2)
        >>> sorted(out.keys())[:3]
        ['frac_informative', 'grad_norm', 'kl']
    """
    if isinstance(num_epochs, bool) or not isinstance(num_epochs, int) or num_epochs < 1:
        raise ValueError(f"num_epochs must be an int >= 1, got {num_epochs!r}.")
    if max_grad_norm is not None and not max_grad_norm > 0:
        raise ValueError(f"max_grad_norm must be > 0 or None, got {max_grad_norm!r}.")
    parameters = [p for group in optimizer.param_groups for p in group["params"]]
    for _ in range(num_epochs):
        losses = loss_module(batch)
        objective = total_loss(losses)
        optimizer.zero_grad()
        objective.backward()
        # clip_grad_norm_ returns the norm before clipping: one norm computation either way.
        if max_grad_norm is not None:
            grad_norm = torch.nn.utils.clip_grad_norm_(parameters, max_grad_norm)
        else:
            grad_norm = torch.nn.utils.get_total_norm([p.grad for p in parameters if p.grad is not None])
        optimizer.step()
    # Under DistributedDataParallel the hook lives on the wrapped loss.
    after_batch = getattr(unwrap_loss(loss_module), "after_batch", None)
    if callable(after_batch):
        after_batch()
    out = losses.detach()
    out.set("loss", objective.detach())
    out.set("grad_norm", grad_norm.detach())
    return out
