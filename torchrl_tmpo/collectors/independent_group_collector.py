"""IndependentGroupCollector: K independent samples per context form a group."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDict

from torchrl_tmpo.checks import check_integer
from torchrl_tmpo.collectors.group_collector_base import (
    GroupCollectorBase,
    RewardFn,
    call_reward,
    module_device,
    renamed_argument,
)
from torchrl_tmpo.data.keys import CollectorKeys
from torchrl_tmpo.data.trajectory_groups import independent_groups

__all__ = ["IndependentGroupCollector"]


class IndependentGroupCollector(GroupCollectorBase):
    """Groups of K trajectories that share nothing but their context, one batch per iteration.

    Each iteration takes G contexts (all of them, or a random subset of ``groups_per_batch`` when
    there are more), repeats each one K times, and draws the ``G * K`` trajectories in one
    ``policy.sample`` call; the rewards of the final samples and the sampler transitions form
    the trajectory-group layout (:mod:`torchrl_tmpo.data`, identity paths). The policy only
    samples and scores; grouping is done here.

    Policy protocol: ``policy.sample(cond, *, batch_size, generator) -> (final [B, *event],
    transitions [B, n])``, e.g. a
    :class:`~torchrl_tmpo.modules.FlowSampler`, an
    :class:`~torchrl_tmpo.modules.OutcomeDensityFlow` or the toys of :mod:`torchrl_tmpo.toys`.
    The transitions are written as the policy records them (its own ``keys``).

    Each batch (batch ``[G]``) holds, under ``keys`` (:class:`~torchrl_tmpo.data.CollectorKeys`):
    ``transitions`` ``[G, K * n]``, ``episode_reward`` ``[G, K]``, ``path_index`` and
    ``path_weight`` ``[G, K, n]``, ``sample`` ``[G, K, *event]`` (the final samples) and, with
    contexts, ``context`` ``[G, ...]``.

    Counting (``groups_per_batch``, ``total_groups``, ``len()``, ``iteration``, ``frames``),
    ``state_dict`` / ``load_state_dict`` (``{"iteration", "generator"}``), ``set_seed`` (returns
    the next free seed) and ``shutdown``: the API all group collectors share, see
    :class:`~torchrl_tmpo.collectors.group_collector_base.GroupCollectorBase`.
    All randomness of a batch (the context subset and the policy's noise) comes from
    ``generator``, which must live on the device the policy draws its noise on; the own
    generator (``seed=`` or neither) is created on the policy's device.

    Args:
        policy: see the protocol above.
        reward_fn: final samples ``[G, K, *event]`` -> ``[G, K]``, or a TensorDictModule reading
            the samples at its first in_key and writing its first out_key; a module that also
            lists ``keys.reward_context`` (default ``"context"``) among its in_keys reads there
            the group's context expanded to ``[G, K, ...]`` (a prompt-dependent reward; see
            :func:`~torchrl_tmpo.collectors.group_collector_base.call_reward`).
        groups_per_batch: G, the groups per batch (default: all contexts; required without contexts).
        group_size: K, an integer >= 2 (required).

    Keyword Args:
        contexts: ``[N, ...]`` tensor or TensorDict of contexts, or None (unconditional).
        total_groups: groups to produce in all, a positive multiple of G (default: one batch):
            ``len(collector) == total_groups // groups_per_batch`` batches.
        generator: a ``torch.Generator`` the collector uses (and advances). Give either
            ``generator`` or ``seed``.
        seed: seeds the collector's own generator; with neither, it is seeded from torch's
            global RNG.
        keys: where the batches are written (default :class:`~torchrl_tmpo.data.CollectorKeys`);
            :meth:`set_keys` renames some.
        sample_kwargs: extra keyword arguments of every ``policy.sample`` call (e.g. a toy's
            ``num_steps`` or ``reduction``).
        num_groups: deprecated name of ``groups_per_batch``.
        total_iterations: deprecated: batches to produce; use ``total_groups = total_iterations * G``.

    Raises:
        TypeError: if a size or ``seed`` is not an integer, ``generator`` is not a
            ``torch.Generator``, or an argument is passed by both its name and its deprecated name.
        ValueError: if a size is out of range, ``groups_per_batch`` exceeds the number of
            contexts or is missing without contexts, or ``total_groups`` is not a multiple of it.

    Examples:
        >>> from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity
        >>> sampler = FlowSampler(MLPVelocity(2, hidden=8), FlowSDE(0.7), event_shape=(2,), num_steps=3)
        >>> collector = IndependentGroupCollector(sampler, lambda x: x[..., 0], groups_per_batch=2, group_size=4,
        ...                                       total_groups=6, seed=0)
        >>> td = next(iter(collector))
        >>> td["trajectories", "sample"].shape, td["transitions"].batch_size, td["trajectories", "path_index"].shape
        (torch.Size([2, 4, 2]), torch.Size([2, 12]), torch.Size([2, 4, 3]))
        >>> state = collector.state_dict()  # after one batch: resume from iteration 1
        >>> state["iteration"], len(collector), len(list(collector)), collector.iteration, collector.frames
        (1, 3, 2, 3, 6)
    """

    def __init__(
        self,
        policy,
        reward_fn: RewardFn,
        groups_per_batch: int | None = None,
        group_size: int | None = None,
        *,
        contexts=None,
        total_groups: int | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        keys: CollectorKeys | None = None,
        sample_kwargs: Mapping[str, Any] | None = None,
        num_groups: int | None = None,
        total_iterations: int | None = None,
    ) -> None:
        groups_per_batch, name = renamed_argument(type(self).__name__, "groups_per_batch", groups_per_batch,
                                                  "num_groups", num_groups)
        check_integer(name, groups_per_batch, minimum=1, allow_none=True)
        if group_size is None:
            raise TypeError("IndependentGroupCollector needs group_size (K, the trajectories per group).")
        self.group_size = check_integer("group_size", group_size, minimum=2)
        super().__init__(policy, reward_fn, contexts=contexts, groups_per_batch=groups_per_batch,
                         total_groups=total_groups, generator=generator, seed=seed,
                         generator_device=module_device(policy), keys=keys, total_iterations=total_iterations)
        self.sample_kwargs = dict(sample_kwargs or {})

    @property
    def num_groups(self) -> int:
        """Deprecated name of ``groups_per_batch``."""
        warnings.warn("IndependentGroupCollector.num_groups is deprecated: use groups_per_batch; the old name will "
                      "be removed in the next release.", DeprecationWarning, stacklevel=2)
        return self.groups_per_batch

    @torch.no_grad()
    def _collect(self, iteration: int, progress: float) -> TensorDict:
        cond = self._context_batch()
        num_groups, group_size = self.groups_per_batch, self.group_size
        repeated = None
        if cond is not None:
            repeated = cond.unsqueeze(1).expand(num_groups, group_size, *cond.shape[1:])
            repeated = repeated.reshape(num_groups * group_size, *cond.shape[1:])
        final, transitions = self.policy.sample(repeated, batch_size=num_groups * group_size,
                                                generator=self.generator, **self.sample_kwargs)
        final = final.reshape(num_groups, group_size, *final.shape[1:])
        transitions = transitions.reshape(num_groups, group_size, -1)
        keys = self.keys
        td = independent_groups(transitions, call_reward(self.reward_fn, final, cond, context_key=keys.reward_context), keys=keys)
        td.set(keys.sample, final)
        if cond is not None:
            td.set(keys.context, cond)
        return td
