"""One grouping of recorded steps for every actor that rescores the same transitions in one block.

:meth:`~torchrl_tmpo.modules.FlowSampler.log_prob` rescores recorded transitions one sampler step at
a time: it reads a summary of the steps and times back to the host (one sync), sorts the rows by
step and gathers each step's rows. That grouping depends on the transitions only, not on the
network, so when a loss scores the same transitions under the actor and under a reference (the
anchored target, a KL anchor, the trust region's behaviour moments), the second scoring can reuse
the first one's grouping: one host sync and one gather per forward instead of two. Inside
:func:`shared_step_grouping` it does; outside, every call groups its own rows, as before. A batch
the losses record for later epochs keeps its grouping (:func:`keep_step_grouping`): those epochs
rescore it with no host read at all.

The reuse is exact: the second scoring reads the very tensors the first one gathered, so its
log-densities are the ones it would compute by itself, bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from typing import TypeVar

import torch
from tensordict import TensorDictBase

__all__ = ["keep_step_grouping", "memoized_step_grouping", "shared_step_grouping"]

_Grouping = TypeVar("_Grouping")

# The block's memo: None outside a block, else a list holding at most the last grouping (bounded
# memory: a micro-batched or subset scoring gathers new rows on every call and never hits).
_MEMO: ContextVar[list | None] = ContextVar("torchrl_tmpo_step_grouping", default=None)
_STORE_KEY = "shared_step_grouping"


@contextmanager
def shared_step_grouping() -> Iterator[None]:
    """Within the block, scorings of the same transition tensors share one step grouping.

    The losses enter it around each one-pass forward. Nested blocks share the outermost one's memo.

    Examples:
        >>> import torch
        >>> from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> actor = FlowSampler(MLPVelocity(3, hidden=8), FlowSDE(0.5), event_shape=(3,), num_steps=4)
        >>> reference = FlowSampler(MLPVelocity(3, hidden=8), FlowSDE(0.5), event_shape=(3,), num_steps=4)
        >>> _, transitions = actor.sample(batch_size=5)
        >>> with shared_step_grouping():  # the second call reuses the first one's grouping
        ...     shared = actor.log_prob(transitions), reference.log_prob(transitions)
        >>> alone = actor.log_prob(transitions), reference.log_prob(transitions)
        >>> all(torch.equal(a, b) for a, b in zip(shared, alone))
        True
    """
    if _MEMO.get() is not None:
        yield
        return
    token = _MEMO.set([])
    try:
        yield
    finally:
        _MEMO.reset(token)


def keep_step_grouping(store: dict) -> None:
    """Inside a block: from now on the block's grouping is kept in ``store`` (a batch's memo) and read from it.

    The losses' fast path records each batch once (``validate`` other than ``"always"``); keeping
    its grouping there lets every later forward on the batch rescore it without a host read. It
    costs one gathered copy of the transitions' rows (sorted by step) for as long as the record
    lives. Outside a block it does nothing.

    Examples:
        >>> step, calls, store = torch.tensor([0, 1, 0]), [], {}
        >>> for epoch in range(3):
        ...     with shared_step_grouping():
        ...         keep_step_grouping(store)
        ...         _ = memoized_step_grouping([step], lambda: calls.append(1), 2)
        >>> len(calls)  # grouped on the first epoch only
        1
    """
    active = _MEMO.get()
    if active is None:
        return
    kept = store.setdefault(_STORE_KEY, active)
    if kept is not active:
        _MEMO.set(kept)  # the block's exit still restores what was there before the block


def _leaves(inputs: Sequence[torch.Tensor | TensorDictBase | None]) -> list[torch.Tensor | None]:
    leaves: list[torch.Tensor | None] = []
    for value in inputs:
        if isinstance(value, TensorDictBase):
            leaves.extend(value.values(True, True))
        else:
            leaves.append(value)
    return leaves


def _identity(leaves: list[torch.Tensor | None]) -> tuple | None:
    """What makes two inputs the same: each leaf's memory (address, shape, strides, dtype, device) and
    version counter (None: some leaf cannot be memoized).

    Not the tensor objects: a sampler reshapes its transitions on every call, and a view is a new
    object on the same memory, with its base's version counter.
    """
    identity = []
    for leaf in leaves:
        if leaf is None:
            identity.append(None)
            continue
        if not isinstance(leaf, torch.Tensor) or leaf.requires_grad:  # a gathered copy would cut its graph
            return None
        try:
            version = leaf._version
        except RuntimeError:  # an inference tensor has no version counter
            return None
        identity.append((leaf.data_ptr(), tuple(leaf.shape), leaf.stride(), leaf.dtype, leaf.device, version))
    return tuple(identity)


def memoized_step_grouping(
    inputs: Sequence[torch.Tensor | TensorDictBase | None], compute: Callable[[], _Grouping], *settings: object
) -> _Grouping:
    """``compute()``, or inside :func:`shared_step_grouping` the value computed for the same inputs.

    Inputs are the same when they are the same memory (a TensorDict: its leaves; views of the same
    memory with the same shape and strides count as the same) at the same version counters, with
    equal ``settings`` (plain values, e.g. the number of steps). Inputs that require a gradient, and
    inference tensors, are never memoized.

    Args:
        inputs: the tensors (or TensorDicts, or None) the grouping reads.
        compute: computes the grouping from them (no argument).
        *settings: what else the grouping depends on, compared with ``==``.

    Returns:
        The grouping.

    Examples:
        >>> import torch
        >>> step, calls = torch.tensor([0, 1, 0]), []
        >>> def group():
        ...     calls.append(1)
        ...     return torch.argsort(step, stable=True)
        >>> with shared_step_grouping():
        ...     _ = memoized_step_grouping([step], group, 2), memoized_step_grouping([step], group, 2)
        >>> len(calls)  # grouped once
        1
        >>> _ = memoized_step_grouping([step], group, 2)  # outside a block: every call groups
        >>> len(calls)
        2
    """
    memo = _MEMO.get()
    if memo is None:
        return compute()
    leaves = _leaves(inputs)
    identity = _identity(leaves)
    if identity is None:
        return compute()
    for recorded_identity, recorded_settings, _, value in memo:
        if recorded_identity == identity and recorded_settings == settings:
            return value
    value = compute()
    # The leaves are held until the block ends: their memory cannot be reused by another tensor meanwhile.
    memo[:] = [(identity, settings, leaves, value)]
    return value
